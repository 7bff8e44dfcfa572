"""The network's health lights (``web/js/network.js``, docs/player.md "Health lights"): what the
figures leave out (the page's loading and its own stalls), not red on a quiet loopback after notes
are played, and the right light red when the network between the page and the server is slow or
jittery. The bad network is simulated at the page's WebSocket (the server, the socket and the
engine are real): every message held back both ways, or each pong by a different amount."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from playwright.sync_api import Browser, Page

from server.tools.serve_process import ServeProcess
from tests.browser.conftest import OpenPage, PageErrors, new_context

# Holds the page's WebSocket traffic back, in order, like a slow network: every message by
# EACH_WAY_MS each way, and the k-th pong (k = 0, 1, …) by PONG_EXTRA_MS(k) more on its way in.
SLOW_SOCKET = """(() => {
  const eachWayMs = EACH_WAY_MS;
  const pongExtraMs = PONG_EXTRA_MS;
  const Native = window.WebSocket;
  let pongs = 0;
  window.WebSocket = class SlowSocket extends Native {
    constructor(...args) { super(...args); this._up = 0; this._down = 0; }
    _later(lane, ms, fn) {  // after ms, and never before what went into this lane earlier
      const now = performance.now();
      this[lane] = Math.max(this[lane], now + ms);
      setTimeout(fn, this[lane] - now);
    }
    send(data) {
      if (!eachWayMs) { super.send(data); return; }
      this._later("_up", eachWayMs, () => {
        if (this.readyState === Native.OPEN) super.send(data);
      });
    }
    get onmessage() { return super.onmessage; }
    set onmessage(handler) {
      super.onmessage = handler && ((event) => {
        const pong = typeof event.data === "string" && event.data.startsWith('{"type":"pong"');
        const ms = eachWayMs + (pong ? pongExtraMs(pongs++) : 0);
        if (!ms) { handler.call(this, event); return; }
        this._later("_down", ms, () => handler.call(this, event));
      });
    }
  };
})();"""

# the player's health lights and the figures behind them, at one moment
LIGHTS = """() => {
  const h = carillon.health;
  return {network: structuredClone(h.network), jitter: structuredClone(h.jitter),
          engine: h.engine.level, figures: carillon.connection.clock.path.figures(),
          classes: Object.fromEntries(['network', 'jitter'].map(
            (n) => [n, document.getElementById(`health-${n}`).dataset.level]))};
}"""

COUNTED = 6  # exchanges counted before the lights are read (a ping a second)
WAIT_MS = 120_000  # a busy machine: the page may take a while to load and count


@contextmanager
def slow_page(
    chromium: Browser,
    served: ServeProcess,
    role: str,
    each_way_ms: float = 0.0,
    pong_extra_ms: str = "(k) => 0",
) -> Iterator[Page]:
    """A role's page behind the simulated network; fails on any console error."""
    context = new_context(chromium, 1280, 800)
    context.add_init_script(
        SLOW_SOCKET.replace("EACH_WAY_MS", json.dumps(each_way_ms)).replace(
            "PONG_EXTRA_MS", pong_extra_ms
        )
    )
    errors = PageErrors()
    try:
        page = context.new_page()
        errors.watch(page)
        page.goto(served.invites[role])
        yield page
    finally:
        context.close()
    assert not errors, "\n".join(errors)


def counted(
    page: Page, figures: str = "carillon.connection.clock.path.figures()", n: int = COUNTED
) -> None:
    page.wait_for_function(f"window.carillon && ({figures}).counted >= {n}", timeout=WAIT_MS)


def lights_of(page: Page) -> dict[str, Any]:
    lights: dict[str, Any] = page.evaluate(LIGHTS)
    for name in ("network", "jitter"):  # the colour drawn is the level reported
        assert lights["classes"][name] == (lights[name]["level"] or "none")
    return lights


def test_the_figures_leave_out_the_page_loading_and_its_own_stalls(open_page: OpenPage) -> None:
    page = open_page("performer")
    got = page.evaluate("""async () => {
      const { NetworkPath } = await import('/static/js/network.js');
      const stalls = [[20.0, 20.4]];  // the page's main thread busy 400 ms
      let now = 30.0;
      const path = new NetworkPath({ stalls: () => stalls, loadedS: () => 10.0,
                                     nowS: () => now });
      const pong = (sent, upMs, downMs) => path.observe(
        { client_t: sent, server_t: sent + upMs / 1000 }, sent + (upMs + downMs) / 1000);
      const seen = [];
      pong(9.0, 200, 3000);          // sent while the page loaded: not counted
      for (const sent of [11, 12, 13]) pong(sent, 10, 10);
      seen.push(path.figures());     // three count: still measuring
      pong(20.1, 10, 350);           // its pong waited for the stall: not counted
      pong(21.0, 10, 14);
      seen.push(path.figures());
      [20, 40, 30, 50, 60].forEach((upMs, k) => pong(22 + k, upMs, 10));  // a jittery way up
      seen.push(path.figures());
      now = 26.1 + 32;               // nothing for 32 s (the page cut off): nothing known
      seen.push(path.figures());
      // pings watched as they go: a pong handled 30 ms after the page last got to its probe
      // waited for the page (busy), one 5 ms after did not
      const watched = new NetworkPath({ stalls: () => [], loadedS: () => 0, nowS: () => now });
      const exchange = (sent, ms) => {
        now = sent; watched.sent(sent);
        now = sent + ms / 1000; watched.observe({ client_t: sent, server_t: sent }, now);
      };
      for (let k = 0; k < 4; k++) exchange(100 + k, 30);
      seen.push(watched.figures());
      for (let k = 0; k < 4; k++) exchange(110 + k, 5);
      seen.push(watched.figures());
      return seen;
    }""")
    assert got[0] == {"rttMs": None, "jitterMs": None, "counted": 3, "exchanges": 4, "busy": False}
    # round trips 20, 20, 20, 24 ms: their median; the down legs 10, 10, 10, 14 ms lie
    # within 0 ms of their median, half of them
    assert got[1]["counted"] == 4 and got[1]["exchanges"] == 6
    assert got[1]["rttMs"] == pytest.approx(20.0)
    assert got[1]["jitterMs"] == pytest.approx(0.0, abs=1e-6)
    # up legs 10 × 4, 20, 40, 30, 50, 60 ms: median 20, absolute deviations 10 × 4, 0, 20, 10,
    # 30, 40: their median 10 (the down legs' is 0: the worse direction is shown)
    assert got[2]["counted"] == 9
    assert got[2]["rttMs"] == pytest.approx(30.0)
    assert got[2]["jitterMs"] == pytest.approx(10.0)
    assert got[3] == {"rttMs": None, "jitterMs": None, "counted": 0, "exchanges": 0, "busy": False}
    # four pongs that each waited for the page: none counts, and the page says it is busy
    assert got[4] == {"rttMs": None, "jitterMs": None, "counted": 0, "exchanges": 4, "busy": True}
    assert got[5]["counted"] == 4 and got[5]["rttMs"] == pytest.approx(5.0)


def test_on_a_quiet_loopback_the_network_lights_are_not_red_after_notes(
    open_page: OpenPage,
) -> None:
    page = open_page("performer")
    page.wait_for_function(
        "window.carillon && carillon.connected && carillon.keys > 0", timeout=WAIT_MS
    )
    page.click("#sound-on")  # the sound's start is one of the page's own stalls
    page.wait_for_function("carillon.soundOn || carillon.error !== null")
    assert page.evaluate("carillon.error") is None
    before = page.evaluate("carillon.strikes.length")
    for letter in "zxcvb":
        page.keyboard.press(letter)
    page.wait_for_function(f"carillon.strikes.length >= {before + 5}", timeout=WAIT_MS)
    counted(page)
    page.wait_for_function("carillon.health.network.value !== null")  # the next report
    lights = lights_of(page)
    assert lights["engine"] == "ok"
    for name, red_ms in (("network", 150.0), ("jitter", 20.0)):
        light = lights[name]
        assert light["level"] in ("ok", "warn"), lights  # a figure, and not red
        assert 0.0 <= light["value"] < red_ms, lights
        assert re.fullmatch(r"\d+\.\d ms", light["text"]), lights
    figures = lights["figures"]
    assert figures["rttMs"] > 0 and figures["counted"] <= figures["exchanges"] <= 16


def test_a_slow_network_turns_the_network_light_red_on_both_pages(
    chromium: Browser, served: ServeProcess
) -> None:
    with slow_page(chromium, served, "performer", each_way_ms=100.0) as page:
        counted(page)
        page.wait_for_function("carillon.health.network.level === 'bad'", timeout=WAIT_MS)
        lights = lights_of(page)
        assert lights["network"]["value"] >= 200.0, lights  # 100 ms each way, and loopback
        assert re.fullmatch(r"\d+\.\d ms", lights["network"]["text"]), lights
    with slow_page(chromium, served, "teacher", each_way_ms=100.0) as page:
        counted(page, "carillon.network")
        page.wait_for_function(
            "document.getElementById('light-net').classList.contains('bad')", timeout=WAIT_MS
        )
        text = page.text_content("#light-net") or ""
        shown = re.fullmatch(r"network (\d+) ± (\d+) ms", text)
        assert shown and int(shown[1]) >= 200, text


# the k-th pong held back 0–150 ms more, spread evenly whichever of them count
SPREAD = "(k) => 150 * ((k * 0.6180339887) % 1)"


def test_a_jittery_network_turns_the_jitter_light_red(
    chromium: Browser, served: ServeProcess
) -> None:
    with slow_page(chromium, served, "performer", pong_extra_ms=SPREAD) as page:
        counted(page)
        page.wait_for_function("carillon.health.jitter.level === 'bad'", timeout=WAIT_MS)
        lights = lights_of(page)
        # one-way delays spread over 150 ms: half lie within about 37 ms of their median
        assert 20.0 <= lights["jitter"]["value"] <= 75.0, lights
        assert lights["network"]["value"] < 150.0 + 75.0, lights
