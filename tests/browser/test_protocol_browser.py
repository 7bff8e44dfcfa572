"""The browser's dispatcher (``web/js/connection.js``) against the generated ``protocol.js``: a
message type the schema does not know is reported (a console error naming it), never dropped
silently; a known type the page has no handler for is ignored without a word."""

from __future__ import annotations

import json
import re

from playwright.sync_api import Browser, WebSocketRoute

from server.tools.serve_process import ServeProcess
from tests.browser.conftest import PageErrors, new_context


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
