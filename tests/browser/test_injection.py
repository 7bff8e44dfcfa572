"""HTML/JS injection: a profile whose name, place and notes, and a recording whose title, are
markup that would run script if a page parsed it. Saved over REST (an editor's token), played in
a room of its own, then shown on the editor's, teacher's, player's and listener's pages: the text
appears literally, no injected element exists and no injected script ran."""

from __future__ import annotations

from collections.abc import Iterator
from urllib.parse import parse_qs, urlparse

import httpx
import pytest

from server.tools.serve_process import ServeProcess

from .conftest import OpenPage

MARK = "injected-by-test"
PAYLOAD = (
    f'<img src=x class={MARK} onerror="window.__pwned=1">'
    f'"><svg class={MARK} onload="window.__pwned=2"></svg>'
    f"<script>window.__pwned=3</script><b class={MARK}>bold</b>"
)
ROOM = "inject"


def _auth(served: ServeProcess, role: str, token: str | None = None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token or served.token(role)}", "Origin": served.origin}


@pytest.fixture(scope="module")
def tokens(served: ServeProcess) -> Iterator[dict[str, str]]:
    """The room ``inject`` on a profile full of markup, recording under a title of markup: the
    tokens of its four invites."""
    ed = _auth(served, "editor")
    r = httpx.post(
        f"{served.base_url}/api/profiles/canberra/fork",
        json={"as": "injected", "name": PAYLOAD},
        headers=ed,
        timeout=30,
    )
    assert r.status_code == 201, r.text
    r = httpx.patch(
        f"{served.base_url}/api/profiles/injected",
        json={"place": PAYLOAD, "notes": [PAYLOAD]},
        headers=ed,
        timeout=30,
    )
    assert r.status_code == 200, r.text
    assert r.json()["name"] == PAYLOAD  # stored as sent: it is text, to be shown as text
    r = httpx.post(
        f"{served.base_url}/api/rooms",
        json={"id": ROOM, "profile": "injected"},
        headers=ed,
        timeout=120,
    )
    assert r.status_code == 201, r.text
    toks = {
        role: parse_qs(urlparse(url).query)["token"][0] for role, url in r.json()["invites"].items()
    }
    try:
        r = httpx.post(
            f"{served.base_url}/api/rooms/{ROOM}/recording",
            json={"action": "start", "title": PAYLOAD},
            headers=_auth(served, "performer", toks["performer"]),
            timeout=30,
        )
        assert r.status_code == 200, r.text
        yield toks
    finally:
        httpx.delete(f"{served.base_url}/api/rooms/{ROOM}", headers=ed, timeout=60)
        httpx.delete(f"{served.base_url}/api/profiles/injected", headers=ed, timeout=30)


def _inert(page: object) -> None:
    p = page  # a playwright Page
    assert p.evaluate("window.__pwned") is None  # type: ignore[attr-defined]
    assert p.locator(f".{MARK}").count() == 0  # type: ignore[attr-defined]
    assert (
        p.evaluate(  # type: ignore[attr-defined]
            "[...document.scripts].filter(s => s.textContent.includes('__pwned')).length"
        )
        == 0
    )


@pytest.mark.parametrize(
    "role,shows",
    [
        ("editor", ["#status"]),  # "editor · room inject · <name>" (and the profile list)
        ("teacher", ["#status", "#rec-state"]),
        ("performer", ["#instrument"]),
        ("listener", ["#instrument", "#place"]),
    ],
)
def test_markup_in_profile_and_recording_texts_is_shown_inert(
    open_page: OpenPage, tokens: dict[str, str], role: str, shows: list[str]
) -> None:
    page = open_page(role, room=ROOM, token=tokens[role])
    for selector in shows:
        el = page.locator(selector)
        el.wait_for()
        page.wait_for_function(
            "([sel, needle]) => document.querySelector(sel).textContent.includes(needle)",
            arg=[selector, PAYLOAD],
            timeout=20_000,
        )
    if role == "editor":  # the profile list names it too, and the form holds it as a value
        page.wait_for_function(
            "(needle) => [...document.querySelectorAll('option')]"
            ".some(o => o.textContent.includes(needle))",
            arg=PAYLOAD,
            timeout=20_000,
        )
    _inert(page)
