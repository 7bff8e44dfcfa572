"""The browser's dispatcher (``web/js/connection.js``) against the generated ``protocol.js``: a
message type the schema does not know is reported (a console error naming it), never dropped
silently; a known type the page has no handler for is ignored without a word."""

from __future__ import annotations

import json
import re
from typing import Any

from playwright.sync_api import Browser, WebSocketRoute

from server.app import messages as M
from server.tools.serve_process import ServeProcess
from tests.browser.conftest import PageErrors, new_context
from tests.server.inprocess import engine_strike


def test_an_unknown_message_type_is_reported(chromium: Browser, served: ServeProcess) -> None:
    context = new_context(chromium)
    try:
        page = context.new_page()
        errors = PageErrors()  # this page's own: the test expects exactly one error
        errors.watch(page)
        routes: list[WebSocketRoute] = []

        def relay(ws: WebSocketRoute) -> None:  # the page's socket, passed on to the server
            ws.connect_to_server()
            routes.append(ws)

        page.route_web_socket(re.compile(r"/ws/main\?"), relay)
        page.goto(served.invites["listener"])
        page.wait_for_function("window.carillon && window.carillon.connected")
        assert len(routes) == 1 and not errors
        # known to protocol.js, handled by no listener page: ignored quietly
        routes[0].send(json.dumps({"type": "select", "bell": 1, "t": None}))
        with page.expect_console_message(lambda m: m.type == "error") as logged:
            routes[0].send(json.dumps({"type": "no_such_type", "x": 1}))
        text = logged.value.text
        assert 'unknown message type "no_such_type"' in text, text
        assert "welcome" in text  # it names what protocol.js knows
        assert len(errors) == 1, errors  # the select before it said nothing
        assert page.evaluate("window.carillon.connected") is True  # and the page goes on
    finally:
        context.close()


def test_strikes_retracted_by_a_stalled_owner_are_forgotten_and_fetched_again(
    chromium: Browser, served: ServeProcess
) -> None:
    """Closed with 4410 (``carillon serve --redis``: the owner that sent strikes past N lost
    the room while stalled, and another process numbers its own from N + 1), the page forgets
    the strikes past N and, welcomed again, resyncs from N + 1 (without, the new owner's strikes
    of those numbers would be dropped as already heard)."""
    context = new_context(chromium)
    try:
        page = context.new_page()
        errors = PageErrors()
        errors.watch(page)
        routes: list[WebSocketRoute] = []
        welcome: list[dict[str, Any]] = []
        sent_by_page: list[dict[str, Any]] = []

        def first(ws: WebSocketRoute) -> None:  # the first socket passed on to the server
            routes.append(ws)
            if len(routes) > 1:  # the page's reconnection: this test plays the server
                ws.on_message(lambda m: sent_by_page.append(json.loads(m)))
                ws.send(json.dumps({**welcome[0], "last_seq": base + 3}))
                return
            server = ws.connect_to_server()

            def down(m: str | bytes) -> None:
                if isinstance(m, str) and json.loads(m)["type"] == "welcome":
                    welcome.append(json.loads(m))
                ws.send(m)

            server.on_message(down)

        page.route_web_socket(re.compile(r"/ws/main\?"), first)
        page.goto(served.invites["listener"])
        page.wait_for_function("window.carillon && window.carillon.connected")
        base = welcome[0]["last_seq"]
        for k in (1, 2, 3):  # the stalled owner's strikes past `base`
            msg = M.strike("main", base + k, engine_strike(10 + k, 0.1 * k, 900 + k), 0.0)
            routes[0].send(M.dumps(msg))
        seq = "window.carillon.connection.lastSeq"
        page.wait_for_function(f"{seq} === {base + 3}")
        routes[0].close(code=4410, reason=f"strikes after {base} were retracted (test): resync")
        # welcomed again, the page resyncs at once (in the welcome's own handler)
        page.wait_for_function(f"{seq} === {base} && window.carillon.connected", timeout=20_000)
        asked: list[dict[str, Any]] = []
        for _ in range(20):  # round trips to the page: its socket's messages reach this test
            asked = [m for m in sent_by_page if m["type"] == "resync"]
            if asked:
                break
            page.evaluate("0")
        assert asked and asked[0]["from_seq"] == base + 1, sent_by_page
        assert not errors, errors
    finally:
        context.close()
