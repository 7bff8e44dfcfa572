"""The 3D scene: quaternions and layout (pure), then a RoomScene seen by a protocol client
speaking viser's own wire format (zstd-compressed msgpack plus raw binary buffers)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import zstandard
from scipy.spatial.transform import Rotation  # type: ignore[import-untyped]
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed
from websockets.typing import Subprotocol

import profiles
from server.app.scene import (
    FLASH_S,
    RoomScene,
    about_x,
    action_quaternions,
    layout,
)
from server.link.protocol import StateFrame

VISER_SUBPROTOCOL = Subprotocol(f"viser-v{viser.__version__}")
Message = dict[str, Any]


# -- a viser protocol client (also used by test_viser_relay.py) --------------------------------


def decode_viser(buf: bytes) -> list[Message]:
    """The messages of one server → client frame, arrays as numpy views."""
    size = int.from_bytes(buf[0:8], "little")
    compressed = int.from_bytes(buf[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(buf[16 : 16 + compressed], max_output_size=size)
    data = msgspec.msgpack.decode(inner)
    offsets, at = [], 16 + compressed
    for length in data.get("binaryBufferLengths") or ():
        at += (8 - at % 8) % 8
        offsets.append((at, length))
        at += length

    def fill(v: Any) -> Any:
        if isinstance(v, dict):
            if "__binary_index" in v and "dtype" in v:
                start, length = offsets[v["__binary_index"]]
                dtype = np.dtype(v["dtype"])
                return np.frombuffer(buf, dtype, length // dtype.itemsize, start)
            return {k: fill(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fill(x) for x in v]
        return v

    messages: list[Message] = fill(data["messages"])
    return messages


def encode_viser(message: Message) -> bytes:
    """A client → server message: plain msgpack."""
    return msgspec.msgpack.encode(message)


CAMERA = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [0.0, -10.0, 5.0],
    "fov": 1.0,
    "near": 0.01,
    "far": 1000.0,
    "image_height": 480,
    "image_width": 640,
    "look_at": [0.0, 0.0, 2.0],
    "up_direction": [0.0, 0.0, 1.0],
}


class ViserClient:
    """Receives and keeps every message; ``wait_for`` returns the first new one matching."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.seen: list[Message] = []
        self._read = 0

    async def wait_for(self, match: Callable[[Message], bool], timeout_s: float = 5.0) -> Message:
        async with asyncio.timeout(timeout_s):
            while True:
                while self._read < len(self.seen):
                    self._read += 1
                    if match(self.seen[self._read - 1]):
                        return self.seen[self._read - 1]
                raw = await self.ws.recv()
                assert isinstance(raw, bytes)
                self.seen.extend(decode_viser(raw))

    async def drain(self, timeout_s: float) -> None:
        """Keep receiving for ``timeout_s``: a window in which a message would have come."""
        with pytest.raises(TimeoutError):
            await self.wait_for(lambda m: False, timeout_s)


def made(name: str) -> Callable[[Message], bool]:
    return lambda m: m["type"] == "BatchedMeshesMessage" and m["name"] == name


def scene_update(name: str, prop: str) -> Callable[[Message], bool]:
    return lambda m: (
        m["type"] == "SceneNodeUpdateMessage" and m["name"] == name and prop in m["updates"]
    )


def frame(
    n: int, seq: int, baton: float = 0.0, crank: float = 0.0, clapper: float = 0.0
) -> StateFrame:
    return StateFrame(
        seq,
        seq / 1000.0,
        np.full(n, baton),
        np.full(n, crank),
        np.full(n, clapper),
        np.zeros(n),
        np.zeros(n, np.uint8),
    )


# -- pure parts --------------------------------------------------------------------------------


def test_about_x_matches_scipy() -> None:
    angles = np.random.default_rng(1).uniform(-3.0, 3.0, 50)
    ours = about_x(angles).astype(np.float64)
    ref = Rotation.from_rotvec(np.outer(angles, (1.0, 0.0, 0.0))).as_quat(scalar_first=True)
    signs = np.sign((ours * ref).sum(axis=1))  # q and -q are the same rotation
    np.testing.assert_allclose(ours, ref * signs[:, None], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-6)


def _rotate(wxyz: np.ndarray, point: tuple[float, float, float]) -> np.ndarray:
    rotation = Rotation.from_quat(wxyz.astype(np.float64), scalar_first=True)
    rotated: np.ndarray = rotation.apply(point)
    return rotated


def test_playing_direction_moves_each_body_the_right_way() -> None:
    """Positive angles: baton tip (−y) down, crank's baton arm (−y) down, clapper foot
    towards the crank's side (−y)."""
    zero, push = np.zeros(2), np.array([0.0, 0.2])
    q = action_quaternions(push, push, push, baton_tilt_rad=zero, clapper_rest_rad=zero)
    tip = _rotate(q[0], (0.0, -1.0, 0.0))
    arm = _rotate(q[1], (0.0, -1.0, 0.0))
    foot = _rotate(q[2], (0.0, 0.0, -1.0))
    np.testing.assert_allclose(tip[0], (0.0, -1.0, 0.0), atol=1e-6)
    assert tip[1, 2] == pytest.approx(-np.sin(0.2), abs=1e-6)
    assert arm[1, 2] == pytest.approx(-np.sin(0.2), abs=1e-6)
    assert foot[1, 1] == pytest.approx(-np.sin(0.2), abs=1e-6)


def test_rest_angles_tilt_the_baton_up_and_hang_the_clapper_off_vertical() -> None:
    q = action_quaternions(
        np.zeros(1),
        np.zeros(1),
        np.zeros(1),
        baton_tilt_rad=np.array([0.1]),
        clapper_rest_rad=np.array([0.17]),
    )
    assert _rotate(q[0], (0.0, -1.0, 0.0))[0, 2] == pytest.approx(np.sin(0.1), abs=1e-6)
    assert _rotate(q[2], (0.0, 0.0, -1.0))[0, 1] == pytest.approx(-np.sin(0.17), abs=1e-6)


def test_layout_hangs_bells_apart_with_each_action_in_front() -> None:
    inst = profiles.load("canberra")
    geo = layout(inst)
    n = len(inst.bells)
    lip, d = geo.bell_lip, geo.bell_diameter
    gap = np.linalg.norm(lip[:, None, :2] - lip[None, :, :2], axis=-1) - (d[:, None] + d) / 2
    assert (gap[~np.eye(n, dtype=bool)] > 0.0).all()  # no two bells overlap
    assert (geo.crank_pivot[:, 1] < lip[:, 1] - d / 2).all()  # crank outside, in front
    assert (geo.baton_pivot[:, 2] < geo.crank_pivot[:, 2]).all()
    assert (geo.clapper_pivot[:, 2] > lip[:, 2]).all()
    wire = geo.wires[:n]  # baton → crank: vertical, from the baton's cable point
    np.testing.assert_allclose(wire[:, 0, :2], wire[:, 1, :2])
    tilt = geo.baton_tilt_rad
    cable = np.array([b.baton.cable_arm_m for b in inst.bells])
    np.testing.assert_allclose(geo.baton_pivot[:, 1] - cable * np.cos(tilt), wire[:, 0, 1])
    np.testing.assert_allclose(geo.clapper_scale, [b.clapper.cable_arm_m for b in inst.bells])


# -- the viser server --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene() -> Iterator[RoomScene]:
    with RoomScene(profiles.load("canberra")) as s:
        yield s


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_binds_loopback_on_a_free_port(scene: RoomScene) -> None:
    assert scene.port > 0 and scene.url == f"ws://127.0.0.1:{scene.port}"
    with pytest.raises(ValueError, match="loopback"):
        RoomScene(profiles.load("canberra"), host="0.0.0.0")


def test_a_connection_without_the_relay_key_is_closed_unsent(scene: RoomScene) -> None:
    async def go() -> None:
        async with connect(scene.url, subprotocols=[VISER_SUBPROTOCOL]) as ws:
            with pytest.raises(ConnectionClosed):
                await asyncio.wait_for(ws.recv(), 5.0)
            assert ws.close_code == 4403

    run(go())


def test_the_scene_arrives_and_updates_stream_as_rotations(scene: RoomScene) -> None:
    n = 55

    async def go() -> None:
        async with connect(
            scene.url, subprotocols=[VISER_SUBPROTOCOL], additional_headers=scene.relay_headers
        ) as ws:
            client = ViserClient(ws)
            for part in ("bells", "batons", "cranks", "clappers"):
                mesh = await client.wait_for(made(f"/carillon/{part}"))
                assert mesh["props"]["batched_wxyzs"].shape == (n * 4,)
            await client.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            seq = scene.drawn_seq + 1
            scene.update(frame(n, seq, baton=0.2, crank=0.1, clapper=0.05))
            got = await client.wait_for(scene_update("/carillon/batons", "batched_wxyzs"))
            expect = action_quaternions(
                np.full(n, 0.2),
                np.full(n, 0.1),
                np.full(n, 0.05),
                scene._layout.baton_tilt_rad,
                scene._layout.clapper_rest_rad,
            )
            np.testing.assert_allclose(
                got["updates"]["batched_wxyzs"].reshape(n, 4), expect[0], atol=1e-6
            )
            got = await client.wait_for(scene_update("/carillon/clappers", "batched_wxyzs"))
            np.testing.assert_allclose(
                got["updates"]["batched_wxyzs"].reshape(n, 4), expect[2], atol=1e-6
            )

    run(go())


def test_a_viewer_is_lit_without_an_environment_image_before_the_scene_arrives(
    scene: RoomScene,
) -> None:
    """viser's page, told of no environment map, shows its own HDRI: it holds the canvas at
    5 % opacity until that image is decoded and prefiltered, then fades it in over five frames,
    10-20 s of a washed-out view in software WebGL (docs/scene.md). The replay turns it off,
    and the shadows, before the first mesh."""

    async def go() -> list[Message]:
        async with connect(
            scene.url, subprotocols=[VISER_SUBPROTOCOL], additional_headers=scene.relay_headers
        ) as ws:
            client = ViserClient(ws)
            await client.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            return client.seen

    seen = run(go())
    kinds = [m["type"] for m in seen]
    environment = [m for m in seen if m["type"] == "EnvironmentMapMessage"]
    assert environment and environment[-1]["hdri_data"] is None
    assert kinds.index("EnvironmentMapMessage") < kinds.index("BatchedMeshesMessage")
    lights = [m for m in seen if m["type"] == "EnableLightsMessage"]
    assert lights and lights[-1]["enabled"] and not lights[-1]["cast_shadow"]
    assert "HemisphereLightMessage" in kinds  # the sky's light in the image's place


def test_updates_faster_than_60_hz_are_coalesced_newest_last(scene: RoomScene) -> None:
    assert scene.wait_drawn(scene.drawn_seq, 1.0)
    start_sent, start_coalesced = scene.updates_sent, scene.updates_coalesced
    first = scene.drawn_seq + 1
    for k in range(10):
        scene.update(frame(55, first + k, baton=0.01 * k))
    assert scene.wait_drawn(first + 9, 2.0)
    sent = scene.updates_sent - start_sent
    assert sent <= 3  # at most one now, then the newest when due (and maybe one between)
    assert scene.updates_coalesced - start_coalesced >= 10 - sent - 1
    expect = action_quaternions(
        np.full(55, 0.09),
        np.zeros(55),
        np.zeros(55),
        scene._layout.baton_tilt_rad,
        scene._layout.clapper_rest_rad,
    )
    np.testing.assert_allclose(scene._batons.batched_wxyzs, expect[0], atol=1e-6)


def test_one_update_costs_well_under_a_millisecond(scene: RoomScene) -> None:
    costs = []
    for k in range(200):
        f = frame(55, 10_000 + k, baton=1e-3 * k, crank=1e-3 * k, clapper=1e-3 * k)
        with scene._lock:
            t = time.perf_counter()
            scene._draw(f)
            costs.append(time.perf_counter() - t)
    assert np.median(costs) < 1e-3, f"median {np.median(costs) * 1e3:.3f} ms"


def test_what_does_not_fit_the_instrument_is_refused_and_counted(scene: RoomScene) -> None:
    before, drawn = scene.refused, scene.drawn_seq
    assert not scene.update(frame(54, drawn + 1))
    assert not scene.strike(56, 1.0)
    assert not scene.strike(4, float("nan"))
    assert scene.refused == before + 3
    assert scene.drawn_seq == drawn


def test_a_strike_flashes_its_bell_then_it_fades(scene: RoomScene) -> None:
    async def go() -> None:
        async with connect(
            scene.url, subprotocols=[VISER_SUBPROTOCOL], additional_headers=scene.relay_headers
        ) as ws:
            client = ViserClient(ws)
            made = await client.wait_for(lambda m: m.get("name") == "/carillon/bells")
            bronze = made["props"]["batched_colors"].reshape(-1, 3)[3].copy()
            await client.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            struck = time.monotonic()
            scene.strike(4, 1.0)
            lit = await client.wait_for(scene_update("/carillon/bells", "batched_colors"))
            colours = lit["updates"]["batched_colors"].reshape(-1, 3)
            assert (colours[3].astype(int) > bronze.astype(int) + 20).all()
            np.testing.assert_array_equal(colours[4], bronze)
            dark = await client.wait_for(scene_update("/carillon/bells", "batched_colors"))
            assert time.monotonic() - struck >= FLASH_S * 0.9
            np.testing.assert_array_equal(
                dark["updates"]["batched_colors"].reshape(-1, 3)[3], bronze
            )

    run(go())


def ask_for_a_share_url(
    scene: RoomScene, url: str, headers: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Send viser's share requests and see that no tunnel is made and no share URL comes."""
    tunnel_made = threading.Event()

    class NoTunnel:
        def __init__(self, *args: object) -> None:
            tunnel_made.set()
            raise RuntimeError("no tunnels in tests")

    monkeypatch.setattr(viser._viser, "ViserTunnel", NoTunnel)
    connected = threading.Event()
    scene.viser.on_client_connect(lambda client: connected.set())

    async def go() -> None:
        async with connect(url, subprotocols=[VISER_SUBPROTOCOL], additional_headers=headers) as ws:
            client = ViserClient(ws)
            await client.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            for kind in ("ShareUrlRequest", "ShareUrlDisconnect"):
                await ws.send(encode_viser({"type": kind}))
            await ws.send(encode_viser(CAMERA))  # handled after the requests: a barrier
            assert await asyncio.to_thread(connected.wait, 5.0)
            await client.drain(0.5)
            assert not [m for m in client.seen if m["type"] == "ShareUrlUpdated"]

    run(go())
    assert not tunnel_made.is_set()
    assert scene.viser._share_tunnel is None


def test_a_share_url_request_reaches_no_handler_and_opens_no_tunnel(
    scene: RoomScene, monkeypatch: pytest.MonkeyPatch
) -> None:
    ask_for_a_share_url(scene, scene.url, scene.relay_headers, monkeypatch)


def test_set_instrument_rebuilds_for_another_profile() -> None:
    with RoomScene(profiles.load("canberra")) as scene:
        other = profiles.load("loughborough")
        scene.set_instrument(other)
        n = len(other.bells)

        async def go() -> None:
            async with connect(
                scene.url, subprotocols=[VISER_SUBPROTOCOL], additional_headers=scene.relay_headers
            ) as ws:
                client = ViserClient(ws)
                made = await client.wait_for(
                    lambda m: (
                        m.get("name") == "/carillon/clappers"
                        and m["type"] == "BatchedMeshesMessage"
                    )
                )
                assert made["props"]["batched_wxyzs"].shape == (n * 4,)

        run(go())
        assert scene.update(frame(n, 1, baton=0.1))
        assert scene.wait_drawn(1, 2.0)
        assert not scene.update(frame(55, 2))  # from the old instrument's engine
    scene.close()  # idempotent
    assert not scene.update(frame(n, 3))  # after close: ignored
    assert scene.drawn_seq == 1
