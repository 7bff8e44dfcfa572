"""The viser relay under a real uvicorn socket server: the page, its assets, and a protocol
client talking to a room's scene through ``/view/{room}/ws`` with the app's tokens and Origin
checks."""

from __future__ import annotations

import asyncio
import re
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI
from viser import infra
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

import profiles
from server.app import viser_relay
from server.app.auth import Authority
from server.app.scene import RoomScene, action_quaternions
from server.app.settings import Settings
from server.app.viser_relay import router
from tests.server.test_scene import (
    CAMERA,
    VISER_SUBPROTOCOL,
    ViserClient,
    ask_for_a_share_url,
    encode_viser,
    frame,
    made,
    scene_update,
)

from .inprocess import ReadyServer


@dataclass
class Site:
    base: str
    ws: str
    origin: str
    authority: Authority
    scene: RoomScene

    def token(self, role: str = "listener", room: str = "main") -> str:
        return self.authority.issue(role, room)


@pytest.fixture(scope="module")
def site() -> Iterator[Site]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    app = FastAPI()
    app.state.settings = settings = Settings(port=port, rate_per_s=1000.0, rate_burst=1000)
    app.state.authority = authority = Authority("test-secret", 3600)
    scene = RoomScene(profiles.load("canberra"))
    app.state.scenes = {"main": scene}
    app.include_router(router)
    server = ReadyServer(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    assert server.ready.wait(10.0)
    try:
        yield Site(settings.base_url, f"ws://127.0.0.1:{port}", settings.base_url, authority, scene)
    finally:
        server.should_exit = True
        thread.join(10.0)
        scene.close()
        sock.close()


def view(site: Site, token: str | None, room: str = "main") -> str:
    return f"{site.ws}/view/{room}/ws" + (f"?token={token}" if token is not None else "")


def run(coro: object) -> object:
    return asyncio.run(coro)  # type: ignore[arg-type]


# -- the page --------------------------------------------------------------------------------


def test_the_page_is_vised_client_at_its_canonical_address(site: Site) -> None:
    token = site.token()
    with httpx.Client(base_url=site.base) as http:
        first = http.get("/view/main/", params={"token": token})
        assert first.status_code == 307
        target = urlsplit(first.headers["location"])
        query = {k: v[0] for k, v in parse_qs(target.query).items()}
        assert query == {"token": token, "websocket": f"{view(site, token)}"}
        page = http.get(first.headers["location"])
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert page.content == (viser_relay.CLIENT_BUILD_DIR / "index.html").read_bytes()


def test_the_redirect_gives_the_token_to_no_host_the_request_named(site: Site) -> None:
    token = site.token()
    with httpx.Client(base_url=site.base) as http:
        forged = http.get(
            "/view/main/", params={"token": token}, headers={"Host": "evil.example:8000"}
        )
        assert forged.status_code == 307
        location = forged.headers["location"]
        assert location.startswith("/view/main/?") and "evil" not in location
        query = {k: v[0] for k, v in parse_qs(urlsplit(location).query).items()}
        assert query["websocket"] == view(site, token)  # the server's own origin
        assert forged.headers["cache-control"] == "no-store"
        # the server's other name for itself is kept: the page and its stream stay one origin
        port = urlsplit(site.base).port
        other = http.get(
            "/view/main/", params={"token": token}, headers={"Host": f"localhost:{port}"}
        )
        websocket = parse_qs(urlsplit(other.headers["location"]).query)["websocket"][0]
        assert websocket.startswith(f"ws://localhost:{port}/view/main/ws?")
        page = http.get(location)
    assert page.status_code == 200 and page.headers["cache-control"] == "no-store"


def test_the_page_keeps_its_pixel_ratio_setting_and_refuses_a_bad_one(site: Site) -> None:
    token = site.token()
    with httpx.Client(base_url=site.base) as http:
        first = http.get("/view/main/", params={"token": token, "fixedDpr": "1"})
        assert first.status_code == 307
        query = parse_qs(urlsplit(first.headers["location"]).query)
        assert query["fixedDpr"] == ["1"]
        assert http.get(first.headers["location"]).status_code == 200
        for bad in ("0", "1e9", "nan", "x"):
            r = http.get("/view/main/", params={"token": token, "fixedDpr": bad})
            assert r.status_code == 400 and "fixedDpr" in r.json()["detail"], r.text


def test_a_page_that_would_load_a_scene_from_elsewhere_is_redirected(site: Site) -> None:
    token = site.token()
    with httpx.Client(base_url=site.base) as http:
        for extra in ({"websocket": "ws://evil.example/"}, {"playbackPath": "http://evil/x"}):
            r = http.get("/view/main/", params={"token": token, **extra})
            assert r.status_code == 307
            assert "evil" not in r.headers["location"]


def test_the_page_wants_a_token_for_its_room(site: Site) -> None:
    with httpx.Client(base_url=site.base) as http:
        assert http.get("/view/main/").status_code == 401
        assert (
            http.get("/view/main/", params={"token": site.token(room="other")}).status_code == 403
        )
        assert (
            http.get("/view/nowhere/", params={"token": site.token(room="nowhere")}).status_code
            == 404
        )


def test_the_build_needs_no_other_file_and_assets_are_served_from_it(
    site: Site, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    html = (viser_relay.CLIENT_BUILD_DIR / "index.html").read_text()
    refs = re.findall(r"""(?:src|href)=["']([^"']+)""", html)
    assert all(r.startswith(("data:", "http://www.w3.org")) for r in refs), refs
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "app.js").write_text("export {};")
    (tmp_path / "index.html").write_text("<html></html>")
    (tmp_path.parent / "secret.txt").write_text("no")
    monkeypatch.setattr(viser_relay, "CLIENT_BUILD_DIR", tmp_path)
    with httpx.Client(base_url=site.base) as http:
        js = http.get("/view/main/assets/app.js")
        assert js.status_code == 200 and js.text == "export {};"
        assert "javascript" in js.headers["content-type"]
        assert http.get("/view/main/assets/missing.js").status_code == 404
        assert http.get("/view/main/%2e%2e/secret.txt").status_code == 404
        assert http.get("/view/main/index.html").status_code == 404  # only with a token


# -- the stream ------------------------------------------------------------------------------


async def _closed_with(url: str, origin: str | None = None) -> int | None:
    headers = {"Origin": origin} if origin else {}
    async with connect(url, subprotocols=[VISER_SUBPROTOCOL], additional_headers=headers) as ws:
        with pytest.raises(ConnectionClosed):
            await asyncio.wait_for(ws.recv(), 5.0)
        return ws.close_code


@pytest.mark.parametrize(
    ("who", "code"),
    [
        ("none", 4401),
        ("forged", 4401),
        ("other room", 4403),
        ("bad origin", 4403),
        ("no scene", 4404),
    ],
)
def test_refused_streams_are_closed_with_the_reason(site: Site, who: str, code: int) -> None:
    good = site.token()
    forged = Authority("not-the-secret", 3600).issue("listener", "main")
    url, origin = {
        "none": (view(site, None), site.origin),
        "forged": (view(site, forged), site.origin),
        "other room": (view(site, site.token(room="other")), site.origin),
        "bad origin": (view(site, good), "http://evil.example"),
        "no scene": (view(site, site.token(room="empty"), room="empty"), site.origin),
    }[who]
    assert run(_closed_with(url, origin)) == code


def test_the_scene_updates_and_strikes_come_through_the_relay(site: Site) -> None:
    n = 55
    scene = site.scene

    async def go() -> None:
        async with connect(
            view(site, site.token()),
            subprotocols=[VISER_SUBPROTOCOL],
            additional_headers={"Origin": site.origin},
        ) as ws:
            assert ws.subprotocol == VISER_SUBPROTOCOL
            client = ViserClient(ws)
            for part in ("bells", "batons", "cranks", "clappers"):
                await client.wait_for(made(f"/carillon/{part}"))
            await client.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            await ws.send(encode_viser(CAMERA))

            scene.update(frame(n, scene.drawn_seq + 1, baton=0.15, crank=0.12, clapper=0.03))
            got = await client.wait_for(scene_update("/carillon/cranks", "batched_wxyzs"))
            expect = action_quaternions(
                np.full(n, 0.15),
                np.full(n, 0.12),
                np.full(n, 0.03),
                scene._layout.baton_tilt_rad,
                scene._layout.clapper_rest_rad,
            )
            np.testing.assert_allclose(
                got["updates"]["batched_wxyzs"].reshape(n, 4), expect[1], atol=1e-6
            )

            scene.strike(4, 1.0)
            lit = await client.wait_for(scene_update("/carillon/bells", "batched_colors"))
            colours = lit["updates"]["batched_colors"].reshape(n, 3).astype(int)
            assert (colours[3] > colours[4] + 20).all()

    run(go())


def test_a_share_request_through_the_relay_gets_nowhere(
    site: Site, monkeypatch: pytest.MonkeyPatch
) -> None:
    ask_for_a_share_url(site.scene, view(site, site.token()), {}, monkeypatch)


@pytest.mark.parametrize(
    ("message", "code"),
    [
        ("text", 1003),
        (b"\xc1 not msgpack", 1003),
        (encode_viser({"type": "ViewerCameraMessage", "pad": "x" * (1 << 20)}), 1009),
    ],
)
def test_a_malformed_or_oversized_message_closes_the_stream(
    site: Site, message: str | bytes, code: int
) -> None:
    async def go() -> int | None:
        async with connect(view(site, site.token()), subprotocols=[VISER_SUBPROTOCOL]) as ws:
            await ws.send(message)
            with pytest.raises(ConnectionClosed):
                while True:
                    await asyncio.wait_for(ws.recv(), 5.0)
            return ws.close_code

    assert run(go()) == code


def test_closing_the_viewer_closes_its_viser_connection(site: Site) -> None:
    ws_server = site.scene.viser._websock_server
    mine: list[int] = []
    gone = threading.Event()

    async def opened(conn: infra.WebsockClientConnection) -> None:
        mine.append(conn.client_id)

    async def closed(conn: infra.WebsockClientConnection) -> None:
        if conn.client_id in mine:
            gone.set()

    ws_server.on_client_connect(opened)
    ws_server.on_client_disconnect(closed)

    async def go() -> None:
        async with connect(view(site, site.token()), subprotocols=[VISER_SUBPROTOCOL]) as ws:
            await ViserClient(ws).wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            assert len(mine) == 1 and not gone.is_set()

    run(go())
    assert gone.wait(5.0)
