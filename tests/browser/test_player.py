"""The performer's page in headless Chromium against a real ``carillon serve``: the clavier drawn
from the profile, a computer key and a pointer press that strike (seen by a listener too), the
batons' live motion, the player's own sound, health lights, and a recording."""

from __future__ import annotations

import json
import re
import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, Page, WebSocketRoute

import profiles
from server.app import rooms
from server.tools.serve_process import ServeProcess
from tests.browser.conftest import OpenPage, PageErrors, new_context
from tests.server.serving import peer
from tests.server.wsclient import Peer

# the computer keys of the lower row, from the octave's C (docs/player.md)
LOWER_ROW = ["z", "s", "x", "d", "c", "v", "g", "b", "h", "n", "j", "m"]


@pytest.fixture
def listener(served: ServeProcess) -> Iterator[Peer]:
    p = peer(served, "listener")
    p.wait_for("welcome")
    yield p
    p.close()


def performing(open_page: OpenPage) -> Page:
    """The performer's page, connected, its clavier drawn and its forces read from the profile."""
    page = open_page("performer")
    page.wait_for_function(
        "window.carillon && carillon.connected && carillon.keys > 0 && carillon.forcesReady"
    )
    assert page.evaluate("carillon.error") is None
    return page


def bells_of(page: Page) -> list[dict[str, Any]]:
    bells: list[dict[str, Any]] = page.evaluate("carillon.instrument.bells")
    return bells


def last_seq(page: Page) -> int:
    seq: int = page.evaluate(
        "Math.max(carillon.connection.lastSeq, ...carillon.strikes.map(s => s.seq), 0)"
    )
    return seq


def wait_strike(page: Page, bell: int, after: int) -> dict[str, Any]:
    page.wait_for_function(f"carillon.strikes.some(s => s.bell === {bell} && s.seq > {after})")
    strike: dict[str, Any] = page.evaluate(
        f"carillon.strikes.find(s => s.bell === {bell} && s.seq > {after})"
    )
    return strike


def test_the_clavier_is_drawn_from_the_profile_with_health_lights(
    open_page: OpenPage, served: ServeProcess
) -> None:
    p = peer(served, "performer")
    try:
        instrument = p.wait_for("welcome")["instrument"]
    finally:
        p.close()
    page = performing(open_page)
    bells = instrument["bells"]
    assert len(bells) == 55 and page.evaluate("carillon.keys") == 55
    assert page.locator("g.baton").count() == 55
    assert page.locator("g.baton.sharp").count() == sum(b["sharp"] for b in bells) == 22
    drawn = page.evaluate("""[...document.querySelectorAll('g.baton')].map(g => {
        const r = g.querySelector('.face').getBoundingClientRect();
        return {bell: +g.dataset.bell, key: +g.dataset.key, sharp: g.classList.contains('sharp'),
                label: g.querySelector('.label').textContent,
                x: r.left + r.width / 2, top: r.top, bottom: r.bottom};
    })""")
    by_bell = {d["bell"]: d for d in drawn}
    for b in bells:
        d = by_bell[b["bell"]]
        assert (d["key"], d["sharp"], d["label"]) == (
            b["key_midi"],
            b["sharp"],
            b["key"].replace("#", "♯"),
        )
    naturals = sorted((d for d in drawn if not d["sharp"]), key=lambda d: d["key"])
    sharps = [d for d in drawn if d["sharp"]]
    # two rows: the sharps above (behind) the naturals, each between its two neighbours
    assert max(s["bottom"] for s in sharps) < min(n["top"] for n in naturals)
    assert all(a["x"] < b["x"] for a, b in zip(naturals, naturals[1:], strict=False))
    x_of = {n["key"]: n["x"] for n in naturals}
    for s in sharps:
        if s["key"] - 1 in x_of and s["key"] + 1 in x_of:
            assert x_of[s["key"] - 1] < s["x"] < x_of[s["key"] + 1]
    assert page.locator("rect.absent").count() == 1  # written G#3: Canberra has no sounding G3
    assert "1 semitone lower (transposition −1)" in (page.text_content("#transposition") or "")
    assert page.text_content("#instrument") == "National Carillon, Canberra: 55 bells, keys G3–D8"
    # health lights (the engine's loop, the network's delay and jitter, the device): the values
    # and the lights drawn from them, taken at one moment (they change every 0.5 s)
    lights, classes = page.wait_for_function("""() => {
        const h = carillon.health;
        if (h.loop.value === null || h.network.value === null || h.jitter.value === null)
          return null;
        const classes = Object.fromEntries(['loop', 'network', 'jitter'].map(
          (n) => [n, document.getElementById(`health-${n}`).className]));
        return [structuredClone(h), classes];
    }""").json_value()
    assert lights["engine"] == {"level": "ok", "text": "connected", "value": True}
    for name in ("loop", "network", "jitter"):
        assert lights[name]["level"] in ("ok", "warn", "bad")
        assert lights[name]["level"] in classes[name].split()
    assert "µs" in lights["loop"]["text"] and " ms" in lights["network"]["text"]
    assert page.text_content("#health-device") == "device none"
    # MIDI: headless Chromium has none, or refuses it; a status, never a console error
    assert page.evaluate("carillon.midi") in (
        "off",
        "not available in this browser",
        "refused by the browser's settings",
    )
    if page.is_visible("#midi-on"):
        page.click("#midi-on")
        page.wait_for_function("carillon.midi !== 'asking…'")
    assert (page.text_content("#midi-status") or "").startswith("MIDI: ")
    # the 3D view is embedded once its panel is scrolled into view
    page.locator("#view3d").scroll_into_view_if_needed()
    page.wait_for_function(
        "carillon.view && carillon.view.contentDocument?.readyState === 'complete'"
    )
    src = page.get_attribute("#view3d iframe.view3d", "src") or ""
    assert src.startswith("/view/main/?token=")


def test_a_computer_key_strikes_its_bell_and_the_player_hears_it(
    open_page: OpenPage, listener: Peer
) -> None:
    page = performing(open_page)
    page.click("#sound-on")
    page.wait_for_function("carillon.soundOn || carillon.error !== null")
    assert page.evaluate("carillon.error") is None
    assert page.text_content("#sound-on") == "Sound is on"
    assert page.evaluate("carillon.audioLatencyMs") >= 0
    base = page.evaluate("carillon.octave.base")
    assert base == 60 and page.text_content("#octave") == "Z = C4"
    keys = {b["key_midi"]: b["bell"] for b in bells_of(page)}
    letter, key = next((c, base + i) for i, c in enumerate(LOWER_ROW) if base + i in keys)
    bell = keys[key]
    before = last_seq(page)
    page.keyboard.down(letter)
    page.keyboard.down(letter)  # the key's repeat: ignored
    page.keyboard.up(letter)
    strike = wait_strike(page, bell, before)
    heard = listener.wait_for("strike", lambda m: m["seq"] == strike["seq"])
    assert heard["bell"] == bell and heard["velocity_m_s"] > 0
    notes = [m for m in page.evaluate("carillon.sent") if m["type"] == "note"]
    assert notes[-2:] == [
        {"type": "note", "key": key, "velocity": 80},
        {"type": "note", "key": key, "velocity": 0},
    ]
    assert sum(1 for m in notes if m["velocity"] > 0) == 1
    latency = page.evaluate("carillon.lastLatencyMs")
    assert 0 < latency < 3000
    shown = re.fullmatch(r"(\d+) ms \(bell (\d+)\)", page.text_content("#latency") or "")
    assert shown and abs(int(shown[1]) - latency) <= 1 and int(shown[2]) == bell
    # the player's own strike, played at once: the output is not silent
    page.wait_for_function("carillon.peakMax > 1e-3")
    # Shift plays an accent; ↑ moves the keyboard an octave up
    page.keyboard.press("Shift+KeyZ")
    page.wait_for_function("carillon.sent.some(m => m.type === 'note' && m.velocity === 127)")
    page.keyboard.press("ArrowUp")
    assert page.evaluate("carillon.octave") == {"base": 72, "name": "C5"}
    assert page.text_content("#octave") == "Z = C5"


def test_a_pointer_press_strikes_and_the_baton_moves(open_page: OpenPage) -> None:
    page = performing(open_page)
    bell = next(b["bell"] for b in bells_of(page) if not b["sharp"] and b["key_midi"] >= 72)
    scale = page.evaluate(f"carillon.forceScaleN[{bell}]")
    box = page.locator(f'g.baton[data-bell="{bell}"] .face').bounding_box()
    assert box is not None
    x = box["x"] + box["width"] / 2
    before = last_seq(page)
    page.mouse.move(x, box["y"] + 0.9 * box["height"])
    page.mouse.down()
    page.wait_for_function("carillon.sent.some(m => m.type === 'force')")
    press = page.evaluate("carillon.sent.find(m => m.type === 'force')")
    assert press["bell"] == bell and press["action"] == "press"
    assert press["force_n"] == pytest.approx(scale * (2.2 + 2.8 * 0.9), rel=0.02)
    # the page's baton goes down with the engine's (the largest travel in the frames received
    # since the press: the baton rises again once the press eases, sooner than a slow display
    # draws), and the bell sounds
    travel = f"+document.querySelector('g.baton[data-bell=\"{bell}\"]').dataset.travel"
    page.wait_for_function(f"carillon.travelPeak[{bell}] > 0.5")
    wait_strike(page, bell, before)
    # having sounded, the press eases off; sliding up the baton pushes again, softer
    page.wait_for_function("carillon.sent.some(m => m.type === 'force' && m.action === 'drag')")
    eased = page.evaluate("carillon.sent.filter(m => m.action === 'drag')[0]")
    assert eased["force_n"] == pytest.approx(0.3 * scale, rel=0.01)
    page.mouse.move(x, box["y"] + 0.2 * box["height"])
    page.wait_for_function("carillon.sent.filter(m => m.action === 'drag').length >= 2")
    slid = page.evaluate("carillon.sent.filter(m => m.action === 'drag')[1]")
    assert slid["force_n"] == pytest.approx(scale * (2.2 + 2.8 * 0.2), rel=0.02)
    page.mouse.up()
    assert page.evaluate("carillon.sent.at(-1)") == {
        "type": "force",
        "bell": bell,
        "action": "release",
        "force_n": 0,
    }
    page.wait_for_function(f"{travel} < 0.1")
    assert page.evaluate("carillon.frames") > 5 and page.evaluate("carillon.state") > 0


def test_a_recording_started_and_stopped_from_the_page_is_kept(
    open_page: OpenPage, served: ServeProcess
) -> None:
    page = performing(open_page)
    assert page.text_content("#rec-button") == "Start recording"
    title = f"player test {uuid.uuid4().hex[:8]}"
    page.fill("#rec-title", title)
    page.click("#rec-button")
    page.wait_for_function("carillon.recording && carillon.recording.state === 'recording'")
    rec = page.evaluate("carillon.recording")
    assert rec["title"] == title and rec["by"] == "performer"
    assert page.text_content("#rec-state") == (
        f"recording no. {rec['id']} “{title}”, started by the performer"
    )
    assert page.text_content("#rec-button") == "Stop recording"
    page.click("#rec-button")
    page.wait_for_function("carillon.recording.state === 'stopped'")
    assert page.text_content("#rec-button") == "Start recording"
    r = httpx.get(
        f"{served.base_url}/api/recordings",
        headers={"Authorization": f"Bearer {served.token('performer')}"},
    )
    assert r.status_code == 200
    kept = [x for x in r.json() if x["id"] == rec["id"]]
    assert kept and kept[0]["title"] == title and kept[0]["status"] == "stopped"
    assert kept[0]["room"] == "main"


def test_pen_pressure_sets_the_force_where_a_touch_reports_none(open_page: OpenPage) -> None:
    page = performing(open_page)
    bell = next(b["bell"] for b in bells_of(page) if b["sharp"] and b["key_midi"] >= 72)
    scale = page.evaluate(f"carillon.forceScaleN[{bell}]")
    # synthetic Pointer Events, as a pen (pressure 0.8) and a finger (0.5: "not reported") send
    sent = page.evaluate(
        """([bell]) => {
        const hit = document.querySelector(`g.baton[data-bell="${bell}"] .hit`);
        const r = hit.getBoundingClientRect();
        const at = (type, pointerType, pressure, id) => hit.dispatchEvent(new PointerEvent(type,
            {bubbles: true, pointerId: id, pointerType, pressure, isPrimary: true,
             clientX: r.left + r.width / 2, clientY: r.top + 0.25 * r.height}));
        const n = carillon.sent.length;
        at("pointerdown", "pen", 0.8, 41); at("pointerup", "pen", 0, 41);
        at("pointerdown", "touch", 0.5, 42); at("pointercancel", "touch", 0, 42);
        return carillon.sent.slice(n);
    }""",
        [bell],
    )
    assert [(m["action"], m["bell"]) for m in sent] == [("press", bell), ("release", bell)] * 2
    assert sent[0]["force_n"] == pytest.approx(scale * (2.2 + 2.8 * 0.8), rel=0.01)
    depth = 0.25 * (80 + 10) / 80  # the hit area is the baton at rest and its travel below
    assert sent[2]["force_n"] == pytest.approx(scale * (2.2 + 2.8 * depth), rel=0.02)


# a stand-in for the browser's Web MIDI: one input, whose messages the test sends
FAKE_MIDI = """() => {
    window.__midiInput = {id: "fake-1", name: "Test clavier", onmidimessage: null};
    navigator.requestMIDIAccess = async () => ({
        inputs: new Map([["fake-1", window.__midiInput]]), outputs: new Map(),
        onstatechange: null});
}"""


def test_web_midi_notes_play_the_clavier(open_page: OpenPage) -> None:
    page = performing(open_page)
    assert page.is_visible("#midi-on")  # headless Chromium: not granted, so the page asks first
    page.evaluate(FAKE_MIDI)
    page.click("#midi-on")
    page.wait_for_function("carillon.midi === 'Test clavier'")
    assert page.text_content("#midi-status") == "MIDI: Test clavier"
    bells = bells_of(page)
    key, bell = bells[30]["key_midi"], bells[30]["bell"]
    before = last_seq(page)
    page.evaluate(f"""() => {{
        __midiInput.onmidimessage({{data: new Uint8Array([0x90, {key}, 100])}});
        __midiInput.onmidimessage({{data: new Uint8Array([0x80, {key}, 0])}});
        __midiInput.onmidimessage({{data: new Uint8Array([0x90, 20, 100])}});
    }}""")
    wait_strike(page, bell, before)
    notes = [m for m in page.evaluate("carillon.sent") if m["type"] == "note"]
    assert notes == [
        {"type": "note", "key": key, "velocity": 100},
        {"type": "note", "key": key, "velocity": 0},
    ]
    assert page.evaluate("carillon.midi") == "key 20 is not on this clavier"


def describe(name: str) -> dict[str, Any]:
    """An instrument as the server describes it in `welcome` and `profile_applied`."""
    inst = profiles.load(name)
    return rooms.describe(inst, rooms.hold_forces(inst))


@pytest.fixture
def relayed(chromium: Browser, served: ServeProcess) -> Iterator[tuple[Page, list[WebSocketRoute]]]:
    """The performer's page with its WebSocket relayed by Playwright, so that a test can send it
    messages as if from the server; no console error at the end."""
    context = new_context(chromium, 1280, 800)
    page = context.new_page()
    errors = PageErrors()
    errors.watch(page)
    sockets: list[WebSocketRoute] = []

    def relay(ws: WebSocketRoute) -> None:
        ws.connect_to_server()  # everything passes both ways; the test adds server messages
        sockets.append(ws)

    page.route_web_socket(re.compile(r"/ws/"), relay)
    page.goto(served.invites["performer"])
    yield page, sockets
    context.close()
    assert not errors, "\n".join(errors)


def test_profile_applied_select_and_faults_reach_the_page(
    relayed: tuple[Page, list[WebSocketRoute]],
) -> None:
    page, sockets = relayed
    page.wait_for_function("window.carillon && carillon.connected && carillon.forcesReady")
    to_page = sockets[-1].send
    # a bell clicked in the 3D view
    to_page(json.dumps({"type": "select", "bell": 12}))
    page.wait_for_function("carillon.selected === 12")
    assert "selected" in (page.get_attribute('g.baton[data-bell="12"]', "class") or "")
    # a device fault: the device light turns red, and back when it is cleared
    device = {"url": "udp://x", "connected": True, "stale": False, "name": "bench", "faults": []}
    to_page(
        json.dumps(
            {
                "type": "fault",
                "t": 1.0,
                "raised": ["OVER_FORCE"],
                "cleared": [],
                "device": {**device, "faults": ["OVER_FORCE"]},
            }
        )
    )
    page.wait_for_function("carillon.health.device.level === 'bad'")
    assert page.text_content("#health-device") == "device OVER_FORCE"
    to_page(
        json.dumps(
            {"type": "fault", "t": 1.5, "raised": [], "cleared": ["OVER_FORCE"], "device": device}
        )
    )
    page.wait_for_function("carillon.health.device.level === 'ok'")
    # another instrument: the clavier is redrawn from it, its forces read from its profile
    to_page(
        json.dumps(
            {
                "type": "profile_applied",
                "t": 2.0,
                "profile": "loughborough",
                "how": "restarted",
                "instrument": describe("loughborough"),
            }
        )
    )
    page.wait_for_function("carillon.keys === 47 && carillon.forcesReady")
    assert page.locator("g.baton").count() == 47
    assert page.locator("rect.absent").count() == 2  # sounding A3 and B3: written C#4, D#4
    assert "4 semitones lower (transposition −4)" in (page.text_content("#transposition") or "")
    assert page.evaluate("carillon.forceScaleN[1]") > 5 * page.evaluate("carillon.forceScaleN[47]")
