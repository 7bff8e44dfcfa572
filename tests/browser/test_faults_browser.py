"""The engine killed under open pages (issue 6): the listener and player pages in Chromium show
the instrument offline, then, once the server has restarted the engine, hear a performer's next
strike over the same WebSocket, without a reload."""

from __future__ import annotations

import os
import signal
import time

from playwright.sync_api import Page

from server.tools.serve_process import ServeProcess
from tests.browser.conftest import OpenPage
from tests.server.serving import play
from tests.server.test_faults import ENGINE_RESTART_S, room_state, wait_engine_back
from tests.server.wsclient import Peer


def keep_changes(page: Page, selector: str) -> None:
    """Keep in ``window.__lightSeen`` each state the light at ``selector`` takes from now on:
    ``{text, level}``, recorded by a MutationObserver as the page changes it."""
    page.evaluate(
        """(selector) => {
        const el = document.querySelector(selector);
        window.__lightSeen = [];
        const keep = () => window.__lightSeen.push(
            {text: el.textContent, level: el.dataset.level || el.className});
        new MutationObserver(keep).observe(el, {attributes: true, childList: true,
                                                characterData: true, subtree: true});
    }""",
        selector,
    )


def test_pages_survive_a_killed_engine_without_a_reload(
    open_page: OpenPage, served: ServeProcess, performer: Peer
) -> None:
    listener = open_page("listener")
    player = open_page("performer")
    for page in (listener, player):
        page.wait_for_function("window.carillon && window.carillon.connected")
        page.evaluate("window.__notReloaded = true")
    listener.wait_for_function("carillon.engine && carillon.engine.connected")
    # the lights go red only until the restarted engine dials in, which can be sooner than a
    # busy page's next poll: every change of the two lights is kept as it happens
    for page, light in ((listener, "#engine-light"), (player, "#health-engine")):
        keep_changes(page, light)
    pid = int(room_state(served)["engine"]["pid"])
    seen = len(performer.of("engine"))
    try:
        os.kill(pid, signal.SIGKILL)
        listener.wait_for_function(
            "window.__lightSeen.some(s => s.text.includes('offline'))", timeout=20_000
        )
        player.wait_for_function("window.__lightSeen.some(s => s.level === 'bad')", timeout=20_000)
        # the server restarts the engine; the open pages are told on the same socket
        listener.wait_for_function(
            "carillon.engine.connected === true", timeout=ENGINE_RESTART_S * 1000
        )
        player.wait_for_function("carillon.health.engine.level === 'ok'", timeout=20_000)
    finally:  # the package's server must be playing again for the tests that follow
        performer.wait(
            lambda: any(m["connected"] for m in performer.of("engine")[seen:]), ENGINE_RESTART_S
        )
    assert room_state(served)["engine"]["pid"] != pid
    # a strike played after the restart reaches both pages, which never reloaded
    before = time.monotonic()
    play(performer, 16)
    struck = performer.wait_for("strike", lambda m: m["bell"] == 16, 10.0)
    seq = struck["seq"]
    listener.wait_for_function(f"carillon.seqs.includes({seq})", timeout=20_000)
    player.wait_for_function(f"carillon.strikes.some(s => s.seq === {seq})", timeout=20_000)
    for page in (listener, player):
        assert page.evaluate("window.__notReloaded === true && carillon.connected")
    listener.wait_for_function(f"carillon.drawn.some(d => d.seq === {seq})", timeout=20_000)
    assert time.monotonic() - before < 10.0
    wait_engine_back(performer, 1.0)
