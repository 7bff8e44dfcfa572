"""The security headers of the app served by uvicorn on a real socket, in process: nosniff,
no-referrer (invite tokens ride in page URLs) and a Content-Security-Policy on every page, static
file, API answer and viser's view page, which has a policy of its own. The pages carry no inline
script or style, so theirs is 'self' alone (docs/security.md); tests/browser/test_csp_live.py opens
them under it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from server.app.app import PAGE_FILES, PAGE_POLICY
from server.app.viser_relay import view_policy

from .inprocess import Site, serve

STATIC = [
    "/static/js/player.js",
    "/static/js/bell_worklet.js",
    "/static/css/carillon.css",
    "/static/vendor/uplot/uPlot.esm.js",
    "/static/favicon.svg",
    "/favicon.ico",
]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    with serve(tmp_path_factory.mktemp("csp")) as site:
        yield site


def assert_headers(response: httpx.Response, policy: str = PAGE_POLICY) -> None:
    assert response.headers["x-content-type-options"] == "nosniff", response.url
    assert response.headers["referrer-policy"] == "no-referrer", response.url
    assert response.headers["content-security-policy"] == policy, response.url


def test_every_page_static_file_and_api_answer_has_the_headers(site: Site) -> None:
    urls = [
        f"{site.base_url}/{kind}/main?token={site.token(role)}"
        for kind, (role, _) in PAGE_FILES.items()
    ]
    urls += [site.base_url + path for path in STATIC]
    urls += [
        f"{site.base_url}/api/openapi.json",
        f"{site.base_url}/static/nothing.js",
        f"{site.base_url}/play/main",
    ]  # a 404 and a 401 carry them too
    for url in urls:
        r = httpx.get(url, timeout=10)
        assert r.status_code in (200, 401, 404), (url, r.status_code)
        assert_headers(r)
    redirect = httpx.get(f"{site.base_url}/view/main/?token={site.token('listener')}", timeout=10)
    assert_headers(redirect)


def test_the_pages_have_no_inline_script_or_style() -> None:
    """What would let a policy's script-src and style-src be 'self' alone."""
    import web

    for page in Path(web.asset_dir()).glob("*.html"):
        html = page.read_text(encoding="utf-8")
        assert "<style" not in html and " style=" not in html, page
        for tag in html.split("<script")[1:]:
            assert 'src="/static/' in tag.split(">")[0], (page, tag[:80])


def test_the_view_pages_policy_trusts_its_loader_alone() -> None:
    """viser's page: its one inline loader by hash, what that loader adds by 'strict-dynamic'
    (so 'self' and any injected inline script are not trusted), nothing inline besides."""
    directives = dict(d.strip().split(" ", 1) for d in view_policy().split(";"))
    script = directives["script-src"].split()
    assert [s for s in script if s.startswith("'sha256-")] and "'strict-dynamic'" in script
    assert "'unsafe-inline'" not in script
    assert directives["object-src"] == "'none'" and directives["base-uri"] == "'none'"
    assert directives["frame-ancestors"] == "'self'"  # the player page may embed it
