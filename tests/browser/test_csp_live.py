"""Every page under its real Content-Security-Policy (the other browser tests bypass it, see
``conftest.new_context``): each draws what it shows and logs no refusal, the listener's sound
(an AudioWorklet module) starts, and an injected inline script is refused."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from playwright.sync_api import Browser, BrowserContext, Page, expect

from server.tools.serve_process import ServeProcess

from .conftest import PageErrors

# page path, role, and what it draws once ready (a selector)
PAGES = [
    ("/play/main", "performer", "g.baton >> nth=54"),
    ("/listen/main", "listener", "#listen:enabled"),
    ("/teach/main", "teacher", "#strip > * >> nth=54"),
    ("/edit/main", "editor", "#bell-select option >> nth=54"),
    ("/static/sound_lab.html", "editor", "#bell option >> nth=54"),
    ("/view/main/", "listener", "canvas[width]:not([width='0'])"),
]


@pytest.fixture
def strict(chromium: Browser) -> Iterator[tuple[BrowserContext, PageErrors]]:
    """A context that keeps the pages' policy, failing on any console error or refusal."""
    context = chromium.new_context(viewport={"width": 1024, "height": 700})
    errors = PageErrors()
    try:
        yield context, errors
    finally:
        context.close()
    assert not errors, "\n".join(errors)


def opened(
    strict: tuple[BrowserContext, PageErrors], served: ServeProcess, path: str, role: str
) -> Page:
    context, errors = strict
    page = context.new_page()
    errors.watch(page)
    response = page.goto(f"{served.base_url}{path}?token={served.token(role)}")
    assert response is not None
    policy = response.headers["content-security-policy"]
    assert "script-src 'self'" in policy and "object-src 'none'" in policy, policy
    return page


@pytest.mark.parametrize(("path", "role", "drawn"), PAGES, ids=[p for p, _, _ in PAGES])
def test_the_page_works_under_its_policy(
    strict: tuple[BrowserContext, PageErrors],
    served: ServeProcess,
    path: str,
    role: str,
    drawn: str,
) -> None:
    page = opened(strict, served, path, role)
    page.locator(drawn).wait_for(state="attached", timeout=60_000)


def test_the_listeners_sound_starts_under_the_policy(
    strict: tuple[BrowserContext, PageErrors], served: ServeProcess
) -> None:
    page = opened(strict, served, "/listen/main", "listener")
    page.locator("#listen:enabled").click()
    # the button says so once the AudioWorklet module (script-src 'self') has loaded
    expect(page.locator("#listen")).to_have_text("Listening", timeout=30_000)
    assert page.evaluate("() => carillon.listening") is True


def test_an_injected_inline_script_is_refused(
    strict: tuple[BrowserContext, PageErrors], served: ServeProcess
) -> None:
    context, errors = strict
    page = opened(strict, served, "/play/main", "performer")
    page.locator("g.baton >> nth=54").wait_for(state="attached", timeout=60_000)
    # as an injection through a name or title would try it: an inline script element
    page.evaluate("""() => { const s = document.createElement("script");
        s.textContent = "window.injected = true"; document.body.append(s); }""")
    assert page.evaluate("() => window.injected") is None
    refusals = [e for e in errors if "Content Security Policy" in e]
    assert refusals, errors
    errors[:] = [e for e in errors if e not in refusals]  # the refusal the test asked for


def test_the_players_embedded_view_works_under_both_policies(
    strict: tuple[BrowserContext, PageErrors], served: ServeProcess
) -> None:
    page = opened(strict, served, "/play/main", "performer")
    page.locator("g.baton >> nth=54").wait_for(state="attached", timeout=60_000)
    page.evaluate("() => carillon.showView()")  # the page's frame-src, the view's ancestors
    page.frame_locator("iframe.view3d").locator("canvas[width]:not([width='0'])").wait_for(
        state="attached", timeout=60_000
    )
