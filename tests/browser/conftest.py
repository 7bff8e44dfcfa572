"""Browser tests: the pages in Debian's headless Chromium (never a downloaded build), driven by
Playwright, against a real ``carillon serve`` process.

Fixtures: ``chromium`` (the browser, once for this folder: its files run first on each
worker, ``tests/conftest.py``), ``served`` (the server, viser on),
``open_page(role, path=None, room="main")`` (a new browser context on a role's page; the test
fails at teardown if any page logged a console error or threw).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from playwright.sync_api import (
    Browser,
    BrowserContext,
    ConsoleMessage,
    Page,
    expect,
    sync_playwright,
)

from server.tools.screenshots import CHROMIUM, CHROMIUM_ARGS
from server.tools.serve_process import ServeProcess
from tests.server.serving import peer, serving
from tests.server.wsclient import Peer

SECRET = "test-secret-of-the-browser-suite-0123"

# An assertion on a page waits for what it expects, and ends as soon as it holds: a bound of
# 30 s (Playwright's own for actions), not its 5 s, holds with the cores busy (a fresh clone's
# first run, or two suites at once)
expect.set_options(timeout=30_000)


def launch(playwright: Any) -> Browser:
    if not CHROMIUM.exists():
        pytest.fail(
            f"{CHROMIUM} is missing: `make test` installs Debian's chromium package "
            "(apt-get install chromium)"
        )
    browser: Browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    return browser


def new_context(browser: Browser, width: int = 1280, height: int = 800) -> BrowserContext:
    """A test's browser context. Playwright runs string predicates (``wait_for_function``) as
    evaluated JavaScript, which the pages' Content-Security-Policy refuses, so tests bypass
    it; ``test_csp_live.py`` opens every page under the policy."""
    return browser.new_context(viewport={"width": width, "height": height}, bypass_csp=True)


@pytest.fixture(scope="package")
def chromium() -> Iterator[Browser]:
    with sync_playwright() as p:
        browser = launch(p)
        yield browser
        browser.close()


@pytest.fixture(scope="package")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    """One server for every page test (``tests/conftest.py``'s ``served`` is per module), with
    the 3D view."""
    with serving(
        tmp_path_factory.mktemp("browser"), viser=True, secret=SECRET, clean_stderr=False
    ) as s:
        yield s


@pytest.fixture
def performer(served: ServeProcess) -> Iterator[Peer]:
    """A performer's WebSocket (a browser stand-in), welcomed."""
    p = peer(served, "performer")
    p.wait_for("welcome")
    yield p
    p.close()


class PageErrors(list[str]):
    """What a page logged as errors (console.error, uncaught exceptions, failed loads)."""

    def watch(self, page: Page) -> None:
        def console(m: ConsoleMessage) -> None:
            if m.type == "error":
                self.append(f"{page.url}: console.error: {m.text} ({m.location})")

        page.on("console", console)
        page.on("pageerror", lambda e: self.append(f"{page.url}: uncaught: {e}"))


OpenPage = Callable[..., Page]


@pytest.fixture
def open_page(chromium: Browser, served: ServeProcess) -> Iterator[OpenPage]:
    contexts = []
    errors = PageErrors()

    def open_(
        role: str,
        path: str | None = None,
        room: str = "main",
        viewport: tuple[int, int] = (1280, 800),
        token: str | None = None,
    ) -> Page:
        """A role's page: its invite link, or ``path`` (``/teach/main``) with the role's token
        (``token``: another room's invite token, say)."""
        context = new_context(chromium, *viewport)
        contexts.append(context)
        page = context.new_page()
        errors.watch(page)
        url = served.invites[role]
        if path is not None or room != "main" or token is not None:
            page_path = path or url.split("?")[0].split(served.base_url)[1].replace("main", room)
            url = f"{served.base_url}{page_path}?token={token or served.token(role)}"
        page.goto(url)
        return page

    yield open_
    for context in contexts:
        context.close()
    assert not errors, "\n".join(errors)
