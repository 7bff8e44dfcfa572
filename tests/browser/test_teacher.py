"""The teacher page in Chromium: live traces, the force–position loop of each stroke, strike
velocity per note, timing against the metronome, and the review of a recording with the same
views; and web/js/strokes.js on synthetic frames."""

from __future__ import annotations

import uuid
from typing import Any

import pytest
from playwright.sync_api import Page, expect

from server.tools.serve_process import ServeProcess
from tests.browser.conftest import OpenPage
from tests.server.wsclient import Peer


def teacher(open_page: OpenPage) -> Page:
    page = open_page("teacher")
    page.wait_for_function("window.carillon && window.carillon.ready && window.carillon.frames > 0")
    return page


def stroke(
    performer: Peer, bell: int, peak_n: float = 40.0, press_s: float = 0.15
) -> dict[str, Any]:
    """A stroke of a bell by the performer; the first strike it makes (not a rebound)."""
    after = max([m["seq"] for m in performer.of("strike")], default=0)
    performer.send({"type": "stroke", "bell": bell, "peak_n": peak_n, "press_s": press_s})
    return performer.wait_for("strike", lambda m: m["bell"] == bell and m["seq"] > after)


def strokes_of(page: Page, bell: int) -> int:
    return int(page.evaluate(f"window.carillon.strokes[{bell}] ?? 0"))


def wait_stroke_drawn(page: Page, bell: int, count: int) -> dict[str, Any]:
    """The loop chart shows the bell's `count`-th stroke (struck) as its newest; its data."""
    page.wait_for_function(
        "([bell, count]) => { const l = window.carillon.loops; return l.bell === bell && "
        "l.drawn >= 1 && l.strokes[0].number === count && l.strokes[0].strikes >= 1; }",
        arg=[bell, count],
    )
    return page.evaluate("window.carillon.loops")  # type: ignore[no-any-return]


def assert_goes_down_and_back(loop: dict[str, Any], min_depth_m: float, min_force_n: float) -> None:
    down, up = loop["down"], loop["up"]
    assert down["tip_m"][0] < 0.002, "a stroke starts at rest"
    assert max(down["tip_m"]) == pytest.approx(loop["max_tip_m"])
    assert loop["max_tip_m"] > min_depth_m
    assert down["tip_m"][-1] == up["tip_m"][0] == loop["max_tip_m"], "down then up, at the deepest"
    assert up["tip_m"][-1] < 0.002, "and it comes back to rest"
    assert len(down["tip_m"]) >= 2 and len(up["tip_m"]) >= 2
    assert max(f for f in down["force_n"] if f is not None) > min_force_n


def test_the_page_loads_with_every_bell_and_its_lights(
    open_page: OpenPage, served: ServeProcess
) -> None:
    page = teacher(open_page)
    expect(page.locator("#status")).to_contain_text("teacher in room main")
    bells = page.evaluate("window.carillon.strokes")
    assert len(bells) == 55  # Canberra
    expect(page.locator("#strip .bell")).to_have_count(55)
    expect(page.locator("#strip .bell.sharp")).to_have_count(22)
    expect(page.locator("#light-engine")).to_have_class("light ok")
    # measured once four pings have counted (a ping the page was too busy to answer at once is
    # not): seconds on a quiet machine, longer with the cores busy, so a generous bound
    expect(page.locator("#light-net")).to_contain_text("ms", timeout=60_000)
    assert page.evaluate("window.carillon.mode") == "live"
    # the 3D view is embedded when its panel is opened
    expect(page.locator("#view3d iframe")).to_have_count(0)
    page.click("#view-panel summary")
    expect(page.locator("#view3d iframe.view3d")).to_have_attribute(
        "src", f"/view/main/?token={served.token('teacher')}"
    )


def test_a_stroke_draws_its_traces_loop_and_velocity(open_page: OpenPage, performer: Peer) -> None:
    page = teacher(open_page)
    bell = 40
    before = strokes_of(page, bell)
    strike = stroke(performer, bell, peak_n=40.0)
    # the page follows the latest struck bell by default
    loops = wait_stroke_drawn(page, bell, before + 1)
    assert page.evaluate("window.carillon.selected") == [bell]
    newest = loops["strokes"][0]
    # as deep as the frames caught it: ~4 cm at 60 Hz, 2.7 cm seen with the cores busy
    # (its 40 N peak as the frames caught it: 15.5 N seen with the cores busy)
    assert_goes_down_and_back(newest, min_depth_m=0.015, min_force_n=8.0)
    assert newest["velocity_m_s"] == pytest.approx(strike["velocity_m_s"], rel=1e-9)
    # the 40 N peak as the ~60 Hz state frames caught it (a busy machine drops frames: newest
    # wins, so the sampled peak may fall short of the command, never exceed it)
    assert 20.0 < newest["peak_force_n"] <= 40.0 * 1.02
    # the trace: force rose above 20 N and the tip went down and came back, within the window
    trace = page.evaluate("window.carillon.trace")
    series = trace["series"][0]
    # (every frame the stroke's loop was made of is in it: how many depends on the frame rate,
    # ~60 Hz, fewer on a busy machine)
    assert series["bell"] == bell and len(series["t"]) == trace["points"]
    assert trace["points"] >= len(newest["down"]["tip_m"]) + len(newest["up"]["tip_m"]) - 1
    assert max(series["force_n"]) > 20.0
    assert max(series["tip_m"]) > 0.03 and min(series["tip_m"][-5:]) < 0.002
    # velocity per note and the list of strikes
    assert page.evaluate(f"window.carillon.velocities[{bell}]") == pytest.approx(
        strike["velocity_m_s"], rel=1e-9
    )
    row = page.locator(f"#strikes-table tr[data-seq='{strike['seq']}'] td")
    expect(row.nth(1)).to_have_text(str(bell))
    expect(row.nth(2)).to_have_text("A#6")
    expect(row.nth(3)).to_have_text(f"{strike['velocity_m_s']:.3f}")
    # Shift-click adds a second bell to the traces
    page.locator("#strip .bell[data-bell='41']").click(modifiers=["Shift"])
    page.wait_for_function("window.carillon.trace.series.length === 2")
    assert page.evaluate("window.carillon.selected") == [40, 41]
    expect(page.locator("#follow")).not_to_be_checked()


def test_the_metronome_from_the_page_times_a_strike(open_page: OpenPage, performer: Peer) -> None:
    page = teacher(open_page)
    page.locator("#strip .bell[data-bell='35']").click()
    page.fill("#bpm", "240")
    page.click("#cue-metronome")
    expect(page.locator("#metronome-state")).to_contain_text("metronome at 240 bpm")
    page.wait_for_function("window.carillon.beats >= 2")
    try:
        strike = stroke(performer, 35, peak_n=60.0)
        page.wait_for_function(
            "(seq) => window.carillon.timing.offsets.some((o) => o.seq === seq)", arg=strike["seq"]
        )
        # the beats the performer was sent, one past the strike: the nearest beat, by hand
        performer.wait(lambda: any(m["t"] > strike["t"] for m in beats(performer)))
    finally:
        page.click("#cue-stop")
    expect(page.locator("#metronome-state")).to_contain_text("metronome stopped")
    nearest = min((m["t"] for m in beats(performer)), key=lambda b: abs(strike["t"] - b))
    timing = page.evaluate("window.carillon.timing")
    offset = next(o for o in timing["offsets"] if o["seq"] == strike["seq"])["offset_ms"]
    assert abs(offset) <= 125.0 + 1e-6  # half a beat at 240 bpm
    assert offset == pytest.approx((strike["t"] - nearest) * 1000, abs=1.5)  # 1 ms engine ticks
    row = page.locator(f"#strikes-table tr[data-seq='{strike['seq']}'] td")
    expect(row.nth(6)).to_have_text(f"{offset:.1f}")
    expect(page.locator("#timing-stats")).to_contain_text("mean")
    assert timing["n"] >= 1


def beats(p: Peer) -> list[dict[str, Any]]:
    return [m for m in p.of("cue") if not m.get("announce")]


def test_a_recording_is_listed_and_reviewed_with_the_same_views(
    open_page: OpenPage, performer: Peer
) -> None:
    page = teacher(open_page)
    bell = 45
    title = f"teacher test {uuid.uuid4().hex[:8]}"
    page.fill("#rec-title", title)
    page.click("#rec-start")
    page.wait_for_function("window.carillon.recording?.state === 'recording'")
    before = strokes_of(page, bell)
    strike = stroke(performer, bell, peak_n=30.0, press_s=0.2)
    wait_stroke_drawn(page, bell, before + 1)  # the stroke is over (back at rest) live
    page.click("#rec-stop")
    row = page.locator("#recordings-table tbody tr", has_text=title)
    expect(row.locator("td").nth(3)).to_have_text("stopped")
    rec_id = int(row.get_attribute("data-id") or 0)
    row.locator("button.load").click()
    page.wait_for_function(
        "(id) => window.carillon.review && window.carillon.review.id === id", arg=rec_id
    )
    assert page.evaluate("window.carillon.mode") == "review"
    expect(page.locator("#mode")).to_have_text(f"review #{rec_id}")
    loops = wait_stroke_drawn(page, bell, 1)  # the recording's own first stroke of the bell
    review = page.evaluate("window.carillon.review")
    assert review["strikes"] >= 1 and review["frames"] > 10 and review["force"] == "recorded"
    stroke_seen = loops["strokes"][0]
    # the tip force the recording kept: the stroke's half-sine toward 30 N, sampled by the
    # trace, until the bell sounds (the press ends there, the hand following the baton up)
    assert_goes_down_and_back(stroke_seen, min_depth_m=0.015, min_force_n=3.0)  # frames ~60 Hz
    assert stroke_seen["velocity_m_s"] == pytest.approx(strike["velocity_m_s"], rel=1e-9)
    assert page.evaluate(f"window.carillon.velocities[{bell}]") == pytest.approx(
        strike["velocity_m_s"], rel=1e-9
    )
    trace = page.evaluate("window.carillon.trace")
    assert trace["series"][0]["bell"] == bell and max(trace["series"][0]["tip_m"]) > 0.03
    expect(page.locator(f"#strikes-table tr[data-seq='{strike['seq']}']")).to_have_count(1)
    # the time slider: at the start of the recording, no stroke is over yet
    page.locator("#review-time").fill("0")
    page.wait_for_function(
        "window.carillon.loops.drawn === 0 && window.carillon.strikes.length === 0"
    )
    page.click("#review-live")
    page.wait_for_function("window.carillon.mode === 'live'")


STROKES_UNIT = """async () => {
  const S = await import("/static/js/strokes.js");
  const out = {};
  const cut = new S.StrokeCutter({ bells: [1, 2], tipArmM: [0.3, 0.25] });
  const frame = (t, b2, f2) => cut.addFrame({ t, baton: [0, b2], force: [0, f2] });
  let t = 0;
  const step = 1 / 60;
  const ended = [];
  const run = (batons, forces) => batons.forEach((b, k) => {
    t += step;
    ended.push(...frame(t, b, forces[k]).ended.map((s) => s.number));
  });
  run([0, 0, 0], [0, 0, 0]);  // frames 1-3 at rest
  // a strike that comes before its stroke's frames
  cut.addStrike({ bell: 2, t: t + 0.01, velocity_m_s: 0.4, still_moving: false });
  // frames 4-15: a press (0.2 N is under the threshold), down, up, a 5 mm bounce at 12, rest
  run([0, 0.05, 0.15, 0.2, 0.2, 0.12, 0.04, 0, 0.02, 0, 0, 0],
      [0.2, 8, 20, 25, 10, 0, 0, 0, 0, 0, 0, 0]);
  out.open = cut.current(2) !== null;
  out.counts1 = cut.counts();
  run([0, 0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0, 0]);  // 16-23: settled at 21
  out.counts2 = cut.counts();
  out.ended = ended;
  const first = cut.strokes(2)[0];
  out.first = { start_t: first.start_t, end_t: first.end_t, tip: first.tip_m, force: first.force_n,
                v: first.velocity_m_s, strikes: first.strikes.length, peak: first.peak_force_n,
                max: first.max_tip_m };
  out.loop = S.loopOf(first);
  cut.addStrike({ bell: 2, t: first.start_t + 0.05, velocity_m_s: 0.1, still_moving: true });
  out.strikesAfter = cut.strokes(2)[0].strikes.length;
  const errors = [];
  for (const f of [() => cut.addFrame({ t: t + 1, baton: [0], force: [0, 0] }),
                   () => new S.StrokeCutter({ bells: [1], tipArmM: [0.3], settle: 1 }),
                   () => S.tipArms({ bells: [{ bell: 3 }] })]) {
    try { f(); errors.push(null); } catch (e) { errors.push(e.message); }
  }
  out.errors = errors;
  out.arms = S.tipArms({ defaults: { baton: { tip_arm_m: 0.3 } },
                         bells: [{ bell: 1 }, { bell: 2, baton: { tip_arm_m: 0.25 } }] });
  const beats = [0, 0.5, 1.0];
  out.offsets = [S.beatOffset(1.24, beats, 0.5), S.beatOffset(1.26, beats, 0.5),
                 S.beatOffset(1.26, beats), S.beatOffset(0.45, beats), S.beatOffset(-0.1, beats),
                 S.beatOffset(0.2, [])];
  const m = new S.Metronome();
  [0, 0.25, 0.5].forEach((b) => m.beat(b));
  out.inferred = m.offset(0.74);
  m.announce({ kind: "metronome", bpm: 120 });
  out.announced = m.offset(0.74);
  out.stats = S.meanSd([1, 2, 3]);
  out.beatsFromInputs = S.beatsFromInputs([
    { t: 0, kind: "cue", msg: { kind: "metronome", bpm: 120 } },
    { t: 1.6, kind: "cue", msg: { kind: "stop", bpm: 120 } },
    { t: 2.0, kind: "cue", msg: { kind: "tick", bpm: 120 } },
    { t: 0.3, kind: "stroke", msg: { bell: 1, peak_n: 3, press_s: 0.1 } }], 5);
  const forces = S.commandedForce([
    { t: 1, kind: "stroke", msg: { bell: 2, peak_n: 10, press_s: 0.2 } },
    { t: 2, kind: "force", msg: { bell: 1, action: "press", force_n: 5 } },
    { t: 3, kind: "force", msg: { bell: 1, action: "release" } },
    { t: 4, kind: "note", msg: { key: 60, velocity: 100 } }],
    [1, 2], [1.1, 1.3, 2.0025, 2.1, 3.1, 4.1, 4.3], new Map([[60, 2]]));
  out.forces = forces.map((f) => Array.from(f, (x) => (Number.isNaN(x) ? "NaN" : x)));
  out.rebound = [S.isRebound({ t: 1.05, still_moving: true }, { t: 1.0 }),
                 S.isRebound({ t: 1.05, still_moving: false }, { t: 1.0 }),
                 S.isRebound({ t: 1.5, still_moving: true }, { t: 1.0 })];
  const frames = S.framesFromTrace({ t: [0, 0.02], baton_rad: [[0, 0.1], [0, 0.2]] }, null);
  out.frames = frames.map((f) => ({ t: f.t, baton: Array.from(f.baton),
                                    force: Array.from(f.force) }));
  return out;
}"""


def test_strokes_js_cuts_synthetic_frames_into_strokes(open_page: OpenPage) -> None:
    page = open_page("teacher")
    r = page.evaluate(STROKES_UNIT)
    step = 1 / 60
    assert r["open"] and r["counts1"] == {"1": 0, "2": 0}  # back at rest, not settled yet
    assert r["counts2"] == {"1": 0, "2": 1} and r["ended"] == [1]  # the bounce is part of it
    first = r["first"]
    assert first["start_t"] == pytest.approx(5 * step)  # the baton left rest, the force rose
    assert first["end_t"] == pytest.approx(13 * step)  # back at rest after the bounce
    assert first["tip"][0] == 0 and first["tip"][-1] == 0  # from the rest frame to rest
    assert max(first["tip"]) == pytest.approx(0.2 * 0.25, rel=1e-6) == first["max"]
    assert first["peak"] == 25 and first["v"] == 0.4 and first["strikes"] == 1
    assert r["strikesAfter"] == 2  # a strike arriving after its stroke ended still joins it
    loop = r["loop"]
    assert loop["down"]["tip_m"][-1] == loop["up"]["tip_m"][0] == first["max"]
    assert loop["down"]["force_n"] == pytest.approx([0.2, 8, 20, 25])
    assert loop["up"]["tip_m"][-1] == 0
    assert r["errors"][0] == "strokes: a frame's baton needs 2 values, got 1"
    assert r["errors"][1] == "strokes: unknown option settle"
    assert r["errors"][2] == "strokes: bell 3 has no baton tip_arm_m"
    assert r["arms"] == [{"bell": 1, "tipArmM": 0.3}, {"bell": 2, "tipArmM": 0.25}]
    o = r["offsets"]
    assert o[0] == pytest.approx(0.24) and o[1] == pytest.approx(-0.24)  # the grid ahead
    assert o[2] is None  # no metronome running: the last beat is 0.26 s away, over half a gap
    assert o[3] == pytest.approx(-0.05) and o[4] == pytest.approx(-0.1) and o[5] is None
    assert r["inferred"] == pytest.approx(-0.01) and r["announced"] == pytest.approx(0.24)
    assert r["stats"] == {"n": 3, "mean": 2, "sd": 1}
    assert r["beatsFromInputs"] == pytest.approx([0, 0.5, 1.0, 1.5, 2.0])
    f = r["forces"]
    assert f[0] == pytest.approx([0, 10], abs=1e-5) and f[1] == pytest.approx([0, 0], abs=1e-5)
    assert f[2][0] == pytest.approx(2.5, abs=1e-5) and f[3][0] == pytest.approx(5)
    assert f[4] == [0, 0] and f[5] == [0, "NaN"] and f[6] == [0, 0]
    assert r["rebound"] == [True, False, False]
    assert r["frames"] == [
        {"t": 0, "baton": [0, pytest.approx(0.1)], "force": [0, 0]},
        {"t": 0.02, "baton": [0, pytest.approx(0.2)], "force": [0, 0]},
    ]
