"""The 3D view of a served room: the page through the app, the engine's own motion and strikes
arriving as viser messages through the relay, under the room's tokens. Against the whole app
served in this process with viser and the default room's real engine child
(``tests/server/inprocess.py``); at the end the server has logged no error and no traceback,
and its engine never exited."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect

from .inprocess import Site, serve_with_engine
from .serving import play
from .test_scene import CAMERA, VISER_SUBPROTOCOL, ViserClient, encode_viser, made, scene_update


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    """The app as ``carillon serve --no-realtime`` runs it: viser, the default room's engine
    child (ready before the first test)."""
    with serve_with_engine(tmp_path_factory.mktemp("serve_view"), viser=True) as s:
        yield s


def view_url(site: Site) -> str:
    """The relay's stream under a listener's token."""
    return site.ws_url(site.token("listener")).replace("/ws/main?", "/view/main/ws?")


def test_the_page_is_served_under_the_apps_origin(site: Site) -> None:
    url = f"{site.base_url}/view/main/?token={site.token('listener')}"
    r = httpx.get(url, follow_redirects=True)
    assert r.status_code == 200 and "<html" in r.text.lower()
    assert r.history[0].status_code == 307
    assert r.url.params["websocket"].startswith(f"ws://{r.url.netloc.decode()}/view/main/ws?")
    assert httpx.get(f"{site.base_url}/view/main/").status_code == 401


def test_a_forged_host_gets_no_token_back_and_nothing_is_cached(site: Site) -> None:
    token = site.token("listener")
    r = httpx.get(
        f"{site.base_url}/view/main/",
        params={"token": token, "fixedDpr": "1"},
        headers={"Host": "evil.example"},
    )
    assert r.status_code == 307 and r.headers["cache-control"] == "no-store"
    location = r.headers["location"]
    assert location.startswith("/view/main/?") and "evil" not in location
    page = httpx.get(f"{site.base_url}{location}")
    assert page.status_code == 200 and page.headers["cache-control"] == "no-store"
    assert page.url.params["websocket"].startswith(f"{site.origin.replace('http', 'ws')}/")
    assert page.url.params["fixedDpr"] == "1"


def test_the_engine_moves_the_scene_and_a_strike_flashes_its_bell(site: Site) -> None:
    ws_url = view_url(site)
    performer = site.peer("performer")

    async def go() -> None:
        async with connect(
            ws_url, subprotocols=[VISER_SUBPROTOCOL], additional_headers={"Origin": site.origin}
        ) as ws:
            client = ViserClient(ws)
            for part in ("bells", "batons", "cranks", "clappers"):
                await client.wait_for(made(f"/carillon/{part}"), 15.0)
            await ws.send(encode_viser(CAMERA))
            first = await client.wait_for(scene_update("/carillon/batons", "batched_wxyzs"))
            await asyncio.to_thread(play, performer, 12)
            lit = await client.wait_for(scene_update("/carillon/bells", "batched_colors"), 10.0)
            colours = lit["updates"]["batched_colors"].reshape(-1, 3).astype(int)
            resting = np.median(colours, axis=0)
            assert (colours[11] > resting + 10).all()  # bell 12 lit, brighter by its velocity
            assert (np.delete(colours, 11, axis=0) == resting).all()
            moved = await client.wait_for(
                lambda m: (
                    scene_update("/carillon/batons", "batched_wxyzs")(m)
                    and not np.allclose(
                        m["updates"]["batched_wxyzs"], first["updates"]["batched_wxyzs"]
                    )
                ),
                10.0,
            )
            assert moved

    try:
        performer.wait_for("welcome")
        asyncio.run(go())
    finally:
        performer.close()


def test_clicking_a_bell_in_the_view_selects_it_on_every_page(site: Site) -> None:
    ws_url = view_url(site)
    teacher, editor = site.peer("teacher"), site.peer("editor")

    def click(index: int | None, name: str = "/carillon/bells") -> dict[str, object]:
        return {
            "type": "SceneNodeClickMessage",
            "name": name,
            "instance_index": index,
            "ray_origin": [0.0, -10.0, 5.0],
            "ray_direction": [0.0, 1.0, 0.0],
            "screen_pos": [0.5, 0.5],
            "modifier": None,
        }

    async def go() -> None:
        async with connect(
            ws_url, subprotocols=[VISER_SUBPROTOCOL], additional_headers={"Origin": site.origin}
        ) as ws:
            client = ViserClient(ws)
            await client.wait_for(made("/carillon/clappers"), 15.0)
            await ws.send(encode_viser(CAMERA))
            await ws.send(encode_viser(click(999)))  # no such bell: nothing selected
            await ws.send(encode_viser(click(27, "/carillon/batons")))
            await ws.send(encode_viser(click(54)))

    try:
        teacher.wait_for("welcome")
        editor.wait_for("welcome")
        asyncio.run(go())
        for who in (teacher, editor):
            who.wait_for("select", lambda m: m["bell"] == 55)
            # the 28th baton selects bell 28; the click on no bell selected nothing
            assert [m["bell"] for m in who.messages if m["type"] == "select"] == [28, 55]
    finally:
        teacher.close()
        editor.close()


def test_the_relay_refuses_a_bad_origin(site: Site) -> None:
    ws_url = view_url(site)

    async def go() -> int | None:
        async with connect(
            ws_url,
            subprotocols=[VISER_SUBPROTOCOL],
            additional_headers={"Origin": "http://evil.example"},
        ) as ws:
            with contextlib.suppress(Exception):
                await ws.recv()
            return ws.close_code

    assert asyncio.run(go()) == 4403
