"""The listener page in headless Chromium against a real ``carillon serve``: it opens, hears a
performer's strikes (scheduled on the engine clock, drawn, non-silent), its jitter buffer keeps
the engine's intervals, it reconnects and resyncs by seq, and the square delays by distance."""

from __future__ import annotations

import re
from typing import Any

import pytest
from playwright.sync_api import Page, WebSocketRoute

from tests.browser.conftest import OpenPage
from tests.server.serving import play
from tests.server.wsclient import Peer


def listening(open_page: OpenPage) -> Page:
    """A listener page, connected, after its Listen click has loaded the bells."""
    page = open_page("listener")
    page.wait_for_function("window.carillon && window.carillon.connected")
    page.click("#listen")
    page.wait_for_function("window.carillon.listening || window.carillon.error !== null")
    assert page.evaluate("window.carillon.error") is None
    return page


def strike_of(p: Peer, bell: int, after_seq: int) -> dict[str, Any]:
    return p.wait_for("strike", lambda m: m["bell"] == bell and m["seq"] > after_seq)


def last_seq(p: Peer) -> int:
    strikes = p.of("strike")
    return max([s["seq"] for s in strikes], default=int(p.of("welcome")[0]["last_seq"]))


def test_opens_and_shows_the_instrument(open_page: OpenPage) -> None:
    page = open_page("listener")
    page.wait_for_function("window.carillon && window.carillon.connected")
    assert page.text_content("#instrument") == "National Carillon, Canberra"
    assert "Aspen Island" in (page.text_content("#place") or "")
    assert "55 bells" in (page.text_content("#place") or "")
    assert page.text_content("#status") == "connected to room main"
    # the engine is connected: the instrument is ready (or being played)
    page.wait_for_function(
        "document.getElementById('engine-light').classList.contains('ok') || "
        "document.getElementById('engine-light').classList.contains('warn')"
    )
    assert page.is_enabled("#listen") and page.text_content("#listen") == "Listen"
    state = page.evaluate(
        "({l: carillon.listening, p: carillon.peak, s: carillon.scheduled,"
        " b: carillon.bufferMs, rows: carillon.roll.rows.length})"
    )
    assert state == {"l": False, "p": 0, "s": 0, "b": 120, "rows": 55}
    assert page.is_hidden("#recording-light")


def test_a_performers_strikes_are_scheduled_drawn_and_heard(
    open_page: OpenPage, performer: Peer
) -> None:
    page = open_page("listener")
    page.wait_for_function("window.carillon && window.carillon.connected")
    # before the Listen click a strike is drawn (hollow) but not played
    before = last_seq(performer)
    play(performer, 8)
    silent = strike_of(performer, 8, before)["seq"]
    page.wait_for_function(f"carillon.drawn.some(d => d.seq === {silent})")
    assert page.evaluate(f"carillon.drawn.find(d => d.seq === {silent}).played") is False
    assert page.evaluate("carillon.scheduled") == 0

    page.click("#listen")
    page.wait_for_function("window.carillon.listening || window.carillon.error !== null")
    assert page.evaluate("carillon.error") is None
    assert page.text_content("#listen") == "Listening"
    # the engine clock known to within 100 ms (half the best round trip): strikes are then
    # scheduled on it, not on their arrival
    page.wait_for_function("carillon.clockTrusted")
    # a chord of four bells: their strikes land some ms apart (heavier bells later). On the
    # engine clock, the strikes' audio times keep their engine intervals, unless the buffer
    # re-anchored, one came late, the page's mapping to the audio clock was taken afresh (the
    # audio clock drifted > 20 ms from the page's) or one's time had passed in the audio clock.
    # Those are logged; a chord in which every interval is so disturbed (a loaded machine) is
    # played again, at most three times.
    after, kept = silent, []
    for _ in range(3):
        for bell in (5, 15, 30, 45):
            play(performer, bell)
        seqs = [strike_of(performer, b, after)["seq"] for b in (5, 15, 30, 45)]
        after = max(seqs)
        page.wait_for_function(f"{seqs}.every(s => carillon.seqs.includes(s))")
        log = page.evaluate(f"carillon.log.filter(e => {seqs}.includes(e.seq))")
        assert all(e["played"] and e["when"] > 0 and not e["backlog"] for e in log)
        log.sort(key=lambda e: e["t"])
        kept = [
            (a, b)
            for a, b in zip(log, log[1:], strict=False)
            if not (
                b["late"]
                or b["reanchored"]
                or b["restamped"]
                or b["atOnce"]
                or a["late"]
                or a["atOnce"]
            )
        ]
        for a, b in kept:
            assert abs((b["when"] - a["when"]) - (b["t"] - a["t"])) < 1e-3, (a, b)
        if kept:
            break
    assert kept, log
    assert page.evaluate("carillon.scheduled") >= 3

    # drawn in the piano roll, each in its bell's row, in its velocity's colour
    page.wait_for_function(f"{seqs}.every(s => carillon.drawn.some(d => d.seq === s && d.played))")
    pixels = page.evaluate(
        """(seqs) => {
        const c = document.getElementById('roll'), g = c.getContext('2d');
        const dpr = window.devicePixelRatio || 1;
        return seqs.map((s) => {
          const d = carillon.drawn.find((x) => x.seq === s);
          const strike = carillon.log.find((x) => x.seq === s);
          const px = g.getImageData(Math.round(d.x * dpr), Math.round(d.y * dpr), 1, 1).data;
          return {px: [px[0], px[1], px[2]], want: carillon.roll.colour(strike.velocity_m_s),
                  row: carillon.roll.rowOf.get(d.bell), y: d.y};
        });
    }""",
        seqs,
    )
    for p in pixels:
        want = [int(x) for x in re.findall(r"\d+", p["want"])]
        assert all(abs(a - b) <= 6 for a, b in zip(p["px"], want, strict=True)), p
    # bells by pitch up: bell 30 (higher) above bell 15 above bell 5
    ys = {b: p["y"] for b, p in zip((5, 15, 30, 45), pixels, strict=True)}
    assert ys[45] < ys[30] < ys[15] < ys[5]

    # and heard: the output is not silent
    page.wait_for_function("carillon.peak > 1e-3")
    page.wait_for_function("document.getElementById('level').textContent.includes('dBFS')")


JITTER_SCRIPT = """async () => {
  const { JitterBuffer, percentileOf } = await import('/static/js/jitter_buffer.js');
  let seed = 12345;
  const rand = () => ((seed = (seed * 1103515245 + 12345) % 2147483648) / 2147483648);
  const buffer = new JitterBuffer();
  const events = [];
  const offset = 1000.25;          // local = engine + offset (the true clocks)
  let t = 3.0;
  let estimateError = 0;           // the clock estimate's error, re-estimated now and then
  // phases: [phrases, jitter (s, uniform 0..j), base network delay]
  const phases = [["moderate", 6, 0.06, 0.02], ["calm", 10, 0.004, 0.01],
                  ["rough", 4, 0.15, 0.03]];
  for (const [name, phrases, jitter, net] of phases) {
    for (let ph = 0; ph < phrases; ph += 1) {
      for (let k = 0; k < 24; k += 1) {
        const step = [0, 0.125, 0.25, 0.25, 0.375, 0.5][Math.floor(rand() * 6)];
        t += step;
        if (rand() < 0.1) estimateError = (rand() - 0.5) * 0.006;  // ±3 ms re-estimates
        const onsetTrue = t + offset;
        const spike = name === "moderate" && ph === 3 && k === 10;
        const arrival = onsetTrue + net + rand() * jitter + (spike ? 0.5 : 0);
        const p = buffer.place(t, arrival, onsetTrue + estimateError);
        events.push({ phase: name, phrase: `${name}${ph}`, t, arrival, spike, ...p });
      }
      t += 1.5;  // between phrases
    }
  }
  // a strike 3 s late: counted, not played; a backlog strike from long ago: not played;
  // a backlog strike still to come: played on the phrase's mapping
  t += 0.1;
  const stale = buffer.place(t, t + offset + 3.0, t + offset);
  const old = buffer.placeBacklog(t - 1.0, t + offset + 0.02, t - 1.0 + offset);
  const soon = buffer.placeBacklog(t + 0.05, t + offset + 0.03, t + 0.05 + offset);
  // no clock yet: the buffer's delay after arrival, and the next strike with one starts a phrase
  t += 0.1;
  const unsynced = buffer.place(t, t + offset + 0.02, null);
  const resumed = buffer.place(t + 0.1, t + offset + 0.12, t + 0.1 + offset);
  const errors = [];
  for (const bad of [() => new JitterBuffer({ minDelayS: -1 }),
                     () => new JitterBuffer({ wobble: 1 }),
                     () => new JitterBuffer({ minDelayS: 0.5, maxDelayS: 0.2 }),
                     () => buffer.place("4", 1, 1), () => buffer.place(1, NaN, 1)]) {
    try { bad(); errors.push(null); } catch (e) { errors.push(e.message); }
  }
  return { events, stale, old, soon, unsynced, resumed, errors, stats: buffer.stats(),
           p95: percentileOf([1, 2, 3, 4, 5, 6, 7, 8, 9, 10], 0.95) };
}"""


def test_jitter_buffer_keeps_the_engine_intervals(open_page: OpenPage) -> None:
    page = open_page("listener")
    r = page.evaluate(JITTER_SCRIPT)
    ev = r["events"]
    assert len(ev) == 20 * 24
    # 1. the intervals: consecutive strikes on the same mapping keep the engine's to < 1 ms
    same = [
        (a, b)
        for a, b in zip(ev, ev[1:], strict=False)
        if a["phrase"] == b["phrase"] and not (b["reanchored"] or a["late"])
    ]
    assert len(same) > 0.9 * len(ev) - 20  # almost all of them: lates and phrase starts aside
    worst = max(abs((b["atS"] - a["atS"]) - (b["t"] - a["t"])) for a, b in same)
    assert worst < 1e-3, worst
    # 2. nothing scheduled before it could be heard; a late one is played at its arrival
    for e in ev:
        assert e["atS"] >= e["arrival"] - 1e-9
        if e["late"]:
            assert e["atS"] == e["arrival"] and e["play"]
    # 3. the spike (500 ms over) is late; the delay then covers it, clamped to 400 ms
    spike = next(e for e in ev if e["spike"])
    assert spike["late"] and spike["delayS"] == pytest.approx(0.4)
    # 4. the delay changes only between phrases (or at a late strike) and stays in [40, 400] ms
    for a, b in zip(ev, ev[1:], strict=False):
        assert 0.04 <= b["delayS"] <= 0.4
        if not (b["phraseStart"] or b["late"]):
            assert b["delayS"] == a["delayS"]

    # 5. it follows the jitter: shrinking gradually in the calm (by a quarter of its excess
    #    over the 40 ms floor at most, or 10 ms), near the floor at the end of it; rising at
    #    once in the rough
    def delay_at_end(phrase: str) -> float:
        return float([e for e in ev if e["phrase"] == phrase][-1]["delayS"])

    starts = [e for e in ev if e["phraseStart"] and e["phase"] == "calm"]
    for a, b in zip(starts, starts[1:], strict=False):
        assert 0 <= a["delayS"] - b["delayS"] <= max(0.01, 0.25 * (a["delayS"] - 0.04)) + 1e-12
    assert delay_at_end("moderate5") > 0.09
    assert delay_at_end("calm9") < 0.07
    assert delay_at_end("rough3") > 0.15
    rough = [e for e in ev if e["phase"] == "rough"]
    assert sum(e["late"] for e in rough) < 0.1 * len(rough)
    calm = [e for e in ev if e["phase"] == "calm"]
    assert not any(e["late"] for e in calm)
    # 6. too late to play, and the backlog's rules
    assert r["stale"]["late"] and r["stale"]["stale"] and not r["stale"]["play"]
    assert r["old"]["play"] is False and r["soon"]["play"] is True
    un = r["unsynced"]
    assert not un["synced"] and un["play"] and un["reanchored"] and un["latenessS"] is None
    assert r["resumed"]["phraseStart"] and r["resumed"]["synced"]
    counts = r["stats"]
    assert counts["late"] == sum(e["late"] for e in ev) + 1 and counts["stale"] == 1
    assert counts["unsynced"] == 1
    assert counts["phrases"] >= 20 and counts["backlog"] == 2
    assert r["p95"] == 10
    # 7. bad options and arguments are refused by name
    e = r["errors"]
    assert "minDelayS must be a number ≥ 0, got -1" in e[0]
    assert "unknown option(s) wobble" in e[1]
    assert "maxDelayS must be a number ≥ minDelayS" in e[2]
    assert 't must be a finite number (engine s), got "4"' in e[3]
    assert "arrivalS must be a finite number" in e[4]


def test_reconnects_and_resyncs_each_strike_once(open_page: OpenPage, performer: Peer) -> None:
    page = listening(open_page)
    before = last_seq(performer)
    play(performer, 12)
    first = strike_of(performer, 12, before)["seq"]
    page.wait_for_function(f"carillon.seqs.includes({first})")
    # the page's next sockets go through a gate: while it is shut, each reconnect is closed at
    # once (connection.js tries again every second); then they pass to the server
    gate = {"shut": True, "refused": 0, "passed": 0}

    def through_gate(ws: WebSocketRoute) -> None:
        if gate["shut"]:
            gate["refused"] += 1
            ws.close(code=4000, reason="the test's gate is shut")
        else:
            gate["passed"] += 1
            ws.connect_to_server()

    page.route_web_socket(re.compile(r"/ws/main\?"), through_gate)
    page.evaluate("carillon.connection.socket.close()")
    page.wait_for_function("document.getElementById('status').textContent === 'reconnecting…'")
    assert page.evaluate("carillon.connected") is False
    # the room plays on meanwhile
    for bell in (20, 25, 33):
        play(performer, bell)
    missed = [strike_of(performer, b, first)["seq"] for b in (20, 25, 33)]
    page.wait_for_function("carillon.connection.socket.readyState === WebSocket.CLOSED")
    assert not set(missed) & set(page.evaluate("carillon.seqs"))
    gate["shut"] = False
    # connection.js reconnects and resyncs from the last seq it holds
    page.wait_for_function(f"{missed}.every(s => carillon.seqs.includes(s))")
    page.wait_for_function("document.getElementById('status').textContent.includes('room main')")
    # and one more, live
    play(performer, 40)
    after = strike_of(performer, 40, max(missed))["seq"]
    page.wait_for_function(f"carillon.seqs.includes({after})")
    seqs = page.evaluate("carillon.seqs")
    tail = seqs[seqs.index(first) :]
    assert sorted(tail) == list(range(first, after + 1)), tail  # every seq, each exactly once
    assert len(set(seqs)) == len(seqs)
    backlog = page.evaluate(f"carillon.log.filter(e => {missed}.includes(e.seq))")
    assert len(backlog) == 3 and all(e["backlog"] for e in backlog)
    # after an outage of a second or more they are past their time: drawn hollow, not played
    assert not any(e["played"] for e in backlog)
    page.wait_for_function(
        f"{missed}.every(s => carillon.drawn.some(d => d.seq === s && !d.played))"
    )
    assert page.evaluate("carillon.resynced") >= 3 and page.evaluate("carillon.lost") == 0
    live = page.evaluate(f"carillon.log.find(e => e.seq === {after})")
    assert live["played"] and not live["backlog"]
    assert gate["passed"] == 1  # the reconnect went through the gate


SQUARE_SCRIPT = """async (cases) => {
  const { Square, SPEED_OF_SOUND_M_S, airCutoffHz } = await import('/static/js/square.js');
  const rate = 44100, at = 0.02;
  const out = [];
  for (const [enabled, distanceM, toneHz] of cases) {
    // long enough for the onset and 0.4 s of tail; a shorter belfry (1 s) renders faster
    const seconds = at + distanceM / SPEED_OF_SOUND_M_S + 0.4;
    const ctx = new OfflineAudioContext(2, Math.round(seconds * rate), rate);
    const burst = ctx.createBuffer(1, Math.round(0.004 * rate), rate);
    const d = burst.getChannelData(0);
    for (let i = 0; i < d.length; i += 1) {
      d[i] = Math.sin(2 * Math.PI * toneHz * i / rate) * Math.sin(Math.PI * i / d.length);
    }
    const src = ctx.createBufferSource();
    src.buffer = burst;
    const square = new Square(ctx, { enabled, distanceM, wet: 0.35, rt60S: 1.0 });
    src.connect(square.input);
    square.output.connect(ctx.destination);
    src.start(at);
    const rendered = await ctx.startRendering();
    const x = rendered.getChannelData(0);
    let peak = 0, onset = null, late = 0, early = 0;
    for (let i = 0; i < x.length; i += 1) peak = Math.max(peak, Math.abs(x[i]));
    for (let i = 0; i < x.length && onset === null; i += 1) {
      if (Math.abs(x[i]) > 0.01 * peak) onset = i / rate;
    }
    const o = Math.round(onset * rate);
    for (let i = o; i < o + 0.01 * rate; i += 1) early = Math.max(early, Math.abs(x[i]));
    for (let i = o + Math.round(0.3 * rate); i < x.length; i += 1) {
      late = Math.max(late, Math.abs(x[i]));
    }
    out.push({ enabled, distanceM, toneHz, onset: onset - at, peak, early, late,
               expect: distanceM / SPEED_OF_SOUND_M_S, cutoff: airCutoffHz(distanceM) });
  }
  return out;
}"""


def test_hear_it_from_the_square(open_page: OpenPage, performer: Peer) -> None:
    page = listening(open_page)
    cases = [
        [False, 171.5, 500],
        [True, 171.5, 500],
        [True, 60, 500],
        [True, 300, 500],
        [False, 300, 9000],
        [True, 300, 9000],
    ]
    r = page.evaluate(SQUARE_SCRIPT, cases)
    off, far, near, farthest, off_hi, far_hi = r
    assert off["onset"] == pytest.approx(0, abs=2e-4) and off["late"] == 0  # a dry wire
    for on in (far, near, farthest):  # delayed by distance / 343 m/s, then a reverberant tail
        assert on["onset"] == pytest.approx(on["expect"], abs=1e-3), on
        assert on["late"] > 1e-3 * on["peak"]
    assert far["onset"] == pytest.approx(0.5, abs=1e-3)
    # farther: the direct sound is quieter; the air takes the highs
    assert farthest["early"] < near["early"]
    assert farthest["cutoff"] < near["cutoff"] < 20000
    assert far_hi["early"] / far["early"] < 0.3 * (off_hi["early"] / off["early"])

    # the page's controls reroute the live graph
    assert page.evaluate("carillon.square.enabled") is False
    page.check("#square-on")
    page.fill("#distance", "200")  # a range input: fill sets it and fires `input`
    sq = page.evaluate("carillon.square")
    assert sq["enabled"] and sq["routed"] and sq["distanceM"] == 200
    assert sq["delayS"] == pytest.approx(200 / 343)
    assert "583 ms later" in (page.text_content("#square-note") or "")
    before = last_seq(performer)
    play(performer, 22)
    seq = strike_of(performer, 22, before)["seq"]
    page.wait_for_function(f"carillon.log.some(e => e.seq === {seq} && e.played)")
    page.wait_for_function("carillon.peak > 1e-3")  # heard through the square
    page.uncheck("#square-on")
    page.wait_for_function("!carillon.square.routed")  # off: the convolver is cut out
