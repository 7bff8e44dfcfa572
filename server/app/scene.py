"""The live 3D view of one room: a viser scene of the bells and their action.

Geometry (metres, z up, one bell's action in the y–z plane, bells side by side along x): the
bells hang in rows in bell order, the bourdon's row at the back, each bell's lip 3 m up; in front
of each bell its crank, beside the lip; below the crank, at clavier height, its baton, pivoted at
the back end with its tip towards the player (−y). Every moving body is one instance of a
batched mesh whose pivot is the mesh origin, so a state frame moves it by a rotation alone
(about +x): ``update`` writes three ``(n, 4)`` quaternion arrays (batons, cranks, clappers) in
one ``server.atomic()`` block, at most 60 times a second, newest frame wins. The bells are a
fourth batched mesh, static but for their colours: ``strike`` brightens a bell for
``FLASH_S``. Lengths come from the profile (``baton.tip_arm_m``, ``crank.baton_arm_m`` and
``clapper_arm_m``, ``clapper.ball_arm_m`` and ``cable_arm_m``; bell size from ``diameter_m``).

viser serves on a loopback port that only ``server/app/viser_relay.py`` should reach: its
share-tunnel handlers are unregistered (``ShareUrlRequest`` from a client is ignored, no tunnel
is ever opened) and a connection that does not present the relay's key
(``relay_headers``) is closed with 4403 before it is sent anything.
"""

from __future__ import annotations

import contextlib
import hmac
import ipaddress
import math
import secrets
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
from viser import _messages as viser_messages
from viser import infra

from profiles import Instrument
from server.link.protocol import StateFrame

MAX_UPDATE_HZ = 60.0  # a browser draws at about this; more would be wasted messages
FLASH_S = 0.15  # how long a struck bell stays bright, s
FULL_FLASH_M_S = 2.0  # clapper impact velocity that flashes a bell fully, m/s
LIP_Z_M = 3.0  # height of every bell's lip
CLAVIER_Z_M = 1.0  # height of the batons
ROW_WIDTH_M = 7.0  # bells per row: as many as fit in this width
RELAY_KEY_HEADER = "X-Carillon-Relay-Key"

_BRONZE = np.array([176, 132, 64], dtype=np.float64)
_FLASH = np.array([255, 244, 190], dtype=np.float64)
_WOOD = (150, 100, 60)
_STEEL = (120, 122, 132)
_IRON = (60, 60, 66)
_WIRE = (40, 40, 40)


def about_x(angle_rad: np.ndarray) -> np.ndarray:
    """Unit quaternions (wxyz, float32, shape ``angle.shape + (4,)``) of rotations by
    ``angle_rad`` (rad) about +x."""
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)
    q = np.zeros((*half.shape, 4), dtype=np.float32)
    q[..., 0] = np.cos(half)
    q[..., 1] = np.sin(half)
    return q


def action_quaternions(
    baton_rad: np.ndarray,
    crank_rad: np.ndarray,
    clapper_rad: np.ndarray,
    baton_tilt_rad: np.ndarray,
    clapper_rest_rad: np.ndarray,
) -> np.ndarray:
    """The orientation of every bell's baton, crank and clapper, shape ``(3, n, 4)`` (wxyz).

    Angles in rad from détente, positive in the playing direction (MODEL: baton down, clapper
    toward the bell). Each body turns about +x at its pivot: the baton, whose tip points −y,
    sits ``baton_tilt_rad`` above horizontal at détente (a rotation of ``angle − tilt``); the
    crank's arms are drawn at détente (``angle``); the clapper hangs ``clapper_rest_rad`` from
    vertical towards the crank's side, −y (``−(rest + angle)``).
    """
    angles = np.stack(
        [
            np.asarray(baton_rad) - baton_tilt_rad,
            np.asarray(crank_rad),
            -(np.asarray(clapper_rest_rad) + clapper_rad),
        ]
    )
    return about_x(angles)


@dataclass(frozen=True)
class Layout:
    """Where each bell and its action are (m): pivots, scales and the static rotation data."""

    bell_lip: np.ndarray  # (n, 3) centre of the lip
    bell_diameter: np.ndarray  # (n,)
    baton_pivot: np.ndarray  # (n, 3)
    baton_scale: np.ndarray  # (n, 3)
    crank_pivot: np.ndarray  # (n, 3)
    crank_scale: np.ndarray  # (n, 3)
    clapper_pivot: np.ndarray  # (n, 3)
    clapper_scale: np.ndarray  # (n,)
    wires: np.ndarray  # (2n, 2, 3): baton → crank, crank → clapper flight, at détente
    baton_tilt_rad: np.ndarray  # (n,)
    clapper_rest_rad: np.ndarray  # (n,)
    ball_fraction: float  # clapper ball along the clapper, fraction of cable_arm_m
    centre: np.ndarray  # (3,) the middle of the instrument, for the camera
    extent_m: float  # its size


def layout(instrument: Instrument) -> Layout:
    """Place the instrument's bells in rows and their actions in front of them (pure)."""
    bells = instrument.bells
    n = len(bells)
    d = np.array([b.diameter_m for b in bells])
    height = 0.8 * d  # a carillon bell is about 0.8 diameters tall
    lip = np.zeros((n, 3))
    rows: list[list[int]] = [[]]
    width = 0.0
    for i in range(n):
        foot = d[i] + 0.25
        if rows[-1] and width + foot > ROW_WIDTH_M:
            rows.append([])
            width = 0.0
        rows[-1].append(i)
        width += foot
    y = 0.0
    for r, row in enumerate(rows):
        feet = d[row] + 0.25
        x = np.cumsum(feet) - feet / 2 - feet.sum() / 2
        if r:
            y -= d[rows[r - 1]].max() / 2 + 1.0 + d[row].max() / 2
        lip[row, 0] = x
        lip[row, 1] = y
    lip[:, 2] = LIP_Z_M

    tip = np.array([b.baton.tip_arm_m for b in bells])
    baton_cable = np.array([b.baton.cable_arm_m for b in bells])
    crank_baton = np.array([b.crank.baton_arm_m for b in bells])
    crank_clapper = np.array([b.crank.clapper_arm_m for b in bells])
    ball = np.array([b.clapper.ball_arm_m for b in bells])
    flight = np.array([b.clapper.cable_arm_m for b in bells])
    rest = np.array([b.clapper.rest_rad for b in bells])
    tilt = np.array([b.baton.tilt_rad for b in bells])

    clapper_pivot = lip + np.outer(0.85 * height, (0.0, 0.0, 1.0))
    flight_end = clapper_pivot + np.stack(
        [np.zeros(n), -flight * np.sin(rest), -flight * np.cos(rest)], axis=1
    )
    crank_pivot = np.stack(
        [lip[:, 0], lip[:, 1] - d / 2 - 0.15, flight_end[:, 2] - crank_clapper], axis=1
    )
    wire_top = crank_pivot - np.outer(crank_baton, (0.0, 1.0, 0.0))
    baton_pivot = np.stack(
        [
            lip[:, 0],
            wire_top[:, 1] + baton_cable * np.cos(tilt),
            CLAVIER_Z_M - baton_cable * np.sin(tilt),
        ],
        axis=1,
    )
    wire_bottom = np.stack([lip[:, 0], wire_top[:, 1], np.full(n, CLAVIER_Z_M)], axis=1)
    clapper_arm_top = crank_pivot + np.outer(crank_clapper, (0.0, 0.0, 1.0))
    wires = np.concatenate(
        [np.stack([wire_bottom, wire_top], axis=1), np.stack([clapper_arm_top, flight_end], axis=1)]
    )

    lo = np.minimum(lip.min(axis=0) - d.max() / 2, baton_pivot.min(axis=0) - tip.max())
    hi = np.maximum(lip.max(axis=0) + d.max() / 2, (lip + np.outer(height, (0, 0, 1))).max(0))
    lo[2] = 0.0
    return Layout(
        bell_lip=lip,
        bell_diameter=d,
        baton_pivot=baton_pivot,
        baton_scale=np.stack([np.full(n, 0.035), tip, np.full(n, 0.025)], axis=1),
        crank_pivot=crank_pivot,
        crank_scale=np.stack(
            [np.full(n, 0.012), crank_baton, np.maximum(crank_clapper, 0.04)], axis=1
        ),
        clapper_pivot=clapper_pivot,
        clapper_scale=flight,
        wires=wires,
        baton_tilt_rad=tilt,
        clapper_rest_rad=rest,
        ball_fraction=float(np.mean(ball / flight)),
        centre=(lo + hi) / 2,
        extent_m=float(np.linalg.norm(hi - lo)),
    )


def _box(
    lo: tuple[float, float, float], hi: tuple[float, float, float], first: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array(
        [[(lo, hi)[i >> 2 & 1][0], (lo, hi)[i >> 1 & 1][1], (lo, hi)[i & 1][2]] for i in range(8)],
        dtype=np.float32,
    )
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, e in quads for t in ((a, b, c), (a, c, e))]) + first
    return corners, faces.astype(np.uint32)


def _lathe(
    outline: list[tuple[float, float]], segments: int, z0: float = 0.0, first: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A surface of revolution about z of ``(radius, z)`` points."""
    phi = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    r = np.array([p[0] for p in outline])
    z = np.array([p[1] for p in outline]) + z0
    verts = np.stack(
        [
            np.outer(r, np.cos(phi)),
            np.outer(r, np.sin(phi)),
            np.repeat(z[:, None], segments, axis=1),
        ],
        axis=-1,
    ).reshape(-1, 3)
    faces = []
    for i in range(len(outline) - 1):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            c, e = a + segments, b + segments
            faces += [(a, b, e), (a, e, c)]
    return verts.astype(np.float32), np.array(faces, dtype=np.uint32) + first


def _bell_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A bell of unit diameter, lip centre at the origin, crown at z = 0.8."""
    outline = [
        (0.50, 0.0),
        (0.48, 0.04),
        (0.42, 0.12),
        (0.36, 0.28),
        (0.33, 0.45),
        (0.31, 0.62),
        (0.27, 0.74),
        (0.18, 0.79),
        (0.0, 0.80),
    ]
    return _lathe(outline, 28)


def _clapper_mesh(ball_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """A clapper of unit length hanging along −z from its pivot, with its ball."""
    rod_v, rod_f = _box((-0.012, -0.012, -1.0), (0.012, 0.012, 0.0))
    rb = 0.09
    theta = np.linspace(0.0, math.pi, 8)
    outline = [(rb * math.sin(t), -rb * math.cos(t)) for t in theta]
    ball_v, ball_f = _lathe(outline, 12, z0=-ball_fraction, first=len(rod_v))
    return np.concatenate([rod_v, ball_v]), np.concatenate([rod_f, ball_f])


def _crank_mesh() -> tuple[np.ndarray, np.ndarray]:
    """An L of unit arms: towards −y (to the baton wire) and up (to the clapper cable)."""
    a_v, a_f = _box((-0.5, -1.0, -0.1), (0.5, 0.1, 0.1))
    b_v, b_f = _box((-0.5, -0.1, -0.1), (0.5, 0.1, 1.0), first=len(a_v))
    return np.concatenate([a_v, b_v]), np.concatenate([a_f, b_f])


def _refuse_share_tunnel(server: viser.ViserServer) -> None:
    """Unregister viser's share-URL handlers: a client's ``ShareUrlRequest`` then reaches no
    code, and no ``ViserTunnel`` to share.viser.studio is ever created."""
    ws = server._websock_server
    for message_cls in (viser_messages.ShareUrlRequest, viser_messages.ShareUrlDisconnect):
        if message_cls in ws._incoming_handlers:
            ws.unregister_handler(message_cls)
    if viser_messages.ShareUrlRequest in ws._incoming_handlers:  # pragma: no cover
        raise RuntimeError("viser's share-URL handler could not be removed")


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


class RoomScene:
    """One room's viser server and scene: ``update`` with state frames, ``strike`` to flash.

    Thread-safe; ``update`` and ``strike`` cost well under a millisecond of Python (see
    docs/scene.md) and never block on viewers.
    """

    def __init__(self, instrument: Instrument, host: str = "127.0.0.1", port: int = 0) -> None:
        if not _is_loopback(host):
            raise ValueError(f"the 3D view binds loopback only, not {host!r}")
        self._host = host
        self._relay_key = secrets.token_urlsafe(24)
        with contextlib.redirect_stdout(sys.stderr):  # its banner: stdout carries our contract
            self._server = viser.ViserServer(host=host, port=port, verbose=False)
        _refuse_share_tunnel(self._server)
        self._server._websock_server.on_client_connect(self._check_relay_key)
        self._server._websock_server.disconnect_all_clients()  # any that came before the check
        self._server.gui.configure_theme(
            show_logo=False, show_share_button=False, brand_color=(184, 134, 43)
        )
        self._server.scene.configure_fog(1.0, 1000.0, enabled=False)  # bronze, not mist
        # no image-based lighting: viser's default (an HDRI in the page) keeps the canvas at 5 %
        # opacity until the image is decoded and prefiltered, then fades it in over five
        # frames; software WebGL takes 10-20 s for that, a washed-out view (docs/scene.md)
        self._server.scene.configure_environment_map(None)
        # in its place a sky light; and no shadows (three more passes a frame, and striped
        # "acne" on the bells)
        self._server.scene.configure_default_lights(True, cast_shadow=False)
        self._server.scene.add_light_hemisphere(
            "/daylight", sky_color=(255, 255, 255), ground_color=(150, 140, 125), intensity=1.5
        )
        self._lock = threading.Condition(threading.RLock())
        self._closed = False
        self._handles: tuple[viser.SceneNodeHandle, ...] = ()
        self._pending: StateFrame | None = None
        self._next_update_s = 0.0
        self.updates_sent = 0  # frames drawn
        self.updates_coalesced = 0  # frames replaced by a newer one before they were drawn
        self.drawn_seq = -1  # the sequence number of the last frame drawn
        self.refused = 0  # frames and strikes that did not fit the instrument
        self.on_select: Callable[[int], None] | None = None  # a viewer clicked this bell
        self.set_instrument(instrument)
        self._worker = threading.Thread(target=self._run, name="scene-timer", daemon=True)
        self._worker.start()

    @property
    def port(self) -> int:
        return self._server.get_port()

    @property
    def url(self) -> str:
        """viser's WebSocket (and page) on loopback, for the relay only."""
        return f"ws://{self._host}:{self.port}"

    @property
    def relay_headers(self) -> dict[str, str]:
        """Headers the relay's connection to ``url`` must send; others are closed (4403)."""
        return {RELAY_KEY_HEADER: self._relay_key}

    @property
    def viser(self) -> viser.ViserServer:
        return self._server

    def set_instrument(self, instrument: Instrument) -> None:
        """Rebuild the scene for ``instrument`` (another profile, maybe another bell count)."""
        geo = layout(instrument)
        n = len(instrument.bells)
        scene = self._server.scene
        with self._lock:
            if self._closed:
                raise RuntimeError("the scene is closed")
            for old in self._handles:
                old.remove()
            self._layout = geo
            self._index_of = {b.bell: i for i, b in enumerate(instrument.bells)}
            self._bell_at = [b.bell for b in instrument.bells]
            self._flash_until = np.zeros(n)
            self._flash_level = np.zeros(n)
            self._colours = np.tile(_BRONZE.astype(np.uint8), (n, 1))
            self._pending = None
            rest = action_quaternions(
                np.zeros(n), np.zeros(n), np.zeros(n), geo.baton_tilt_rad, geo.clapper_rest_rad
            )
            with self._server.atomic():
                self._server.gui.set_panel_label(f"{instrument.name}: {n} bells")
                bv, bf = _bell_mesh()
                self._bells = scene.add_batched_meshes_simple(
                    "/carillon/bells",
                    bv,
                    bf,
                    about_x(np.zeros(n)),
                    geo.bell_lip,
                    batched_scales=geo.bell_diameter,
                    batched_colors=self._colours,
                    side="double",
                    lod="off",
                )
                tv, tf = _box((-0.5, -1.0, -0.5), (0.5, 0.0, 0.5))
                self._batons = scene.add_batched_meshes_simple(
                    "/carillon/batons",
                    tv,
                    tf,
                    rest[0],
                    geo.baton_pivot,
                    batched_scales=geo.baton_scale,
                    batched_colors=_WOOD,
                    lod="off",
                )
                cv, cf = _crank_mesh()
                self._cranks = scene.add_batched_meshes_simple(
                    "/carillon/cranks",
                    cv,
                    cf,
                    rest[1],
                    geo.crank_pivot,
                    batched_scales=geo.crank_scale,
                    batched_colors=_STEEL,
                    lod="off",
                )
                kv, kf = _clapper_mesh(geo.ball_fraction)
                self._clappers = scene.add_batched_meshes_simple(
                    "/carillon/clappers",
                    kv,
                    kf,
                    rest[2],
                    geo.clapper_pivot,
                    batched_scales=geo.clapper_scale,
                    batched_colors=_IRON,
                    lod="off",
                )
                wires = scene.add_line_segments(
                    "/carillon/wires", geo.wires.astype(np.float32), _WIRE, thickness=0.004
                )
                grid = scene.add_grid(
                    "/carillon/floor",
                    2 * geo.extent_m,
                    2 * geo.extent_m,
                    position=(geo.centre[0], geo.centre[1], 0.0),
                )
                self._handles = (
                    self._bells,
                    self._batons,
                    self._cranks,
                    self._clappers,
                    wires,
                    grid,
                )
                for part in (self._bells, self._batons, self._cranks, self._clappers):
                    part.on_click(self._clicked)
                cam = self._server.initial_camera
                cam.look_at = geo.centre
                cam.position = geo.centre + geo.extent_m * np.array([0.1, -0.55, 0.4])
                cam.up = (0.0, 0.0, 1.0)
            self._lock.notify_all()

    def update(self, frame: StateFrame) -> bool:
        """Show ``frame``'s angles (rad). At most ``MAX_UPDATE_HZ``: a frame arriving sooner
        is kept and drawn when due unless a newer one replaces it. False (counted in
        ``refused``) for a frame whose bell count is not the instrument's: one from before
        ``set_instrument``, say."""
        with self._lock:
            if self._closed:
                return False
            if frame.baton_rad.shape != (len(self._index_of),):
                self.refused += 1
                return False
            if self._pending is None and time.monotonic() >= self._next_update_s:
                self._draw(frame)
            else:
                if self._pending is not None:
                    self.updates_coalesced += 1
                self._pending = frame
                self._lock.notify_all()
        return True

    def strike(self, bell_number: int, velocity_m_s: float) -> bool:
        """Flash bell ``bell_number`` (1 = bourdon) for ``FLASH_S``, brighter the faster the
        clapper hit it (m/s). False (counted in ``refused``) for a bell the instrument lacks
        or a velocity that is not finite."""
        with self._lock:
            if self._closed:
                return False
            i = self._index_of.get(bell_number)
            if i is None or not math.isfinite(velocity_m_s):
                self.refused += 1
                return False
            level = min(max(abs(velocity_m_s) / FULL_FLASH_M_S, 0.25), 1.0)
            self._flash_until[i] = time.monotonic() + FLASH_S
            self._flash_level[i] = level
            self._paint(time.monotonic())
            self._lock.notify_all()
        return True

    def _clicked(self, event: Any) -> None:
        """A viewer clicked a bell or a part of its action: select that bell."""
        i = event.instance_index
        with self._lock:
            bells = self._bell_at
        if i is None or not 0 <= i < len(bells) or self.on_select is None:
            return
        self.on_select(bells[i])

    def wait_drawn(self, seq: int, timeout_s: float) -> bool:
        """Wait until the frame numbered ``seq`` or a later one is drawn (false on timeout, s);
        for tests and tools."""
        with self._lock:
            return self._lock.wait_for(lambda: self.drawn_seq >= seq, timeout_s)

    def close(self) -> None:
        """Stop the timer thread and the viser server (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._lock.notify_all()
        self._worker.join(timeout=5.0)
        self._server.stop()

    def __enter__(self) -> RoomScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- inside the lock ------------------------------------------------------------------

    def _draw(self, frame: StateFrame) -> None:
        q = action_quaternions(
            frame.baton_rad,
            frame.crank_rad,
            frame.clapper_rad,
            self._layout.baton_tilt_rad,
            self._layout.clapper_rest_rad,
        )
        with self._server.atomic():
            self._batons.batched_wxyzs = q[0]
            self._cranks.batched_wxyzs = q[1]
            self._clappers.batched_wxyzs = q[2]
        self._next_update_s = time.monotonic() + 1.0 / MAX_UPDATE_HZ
        self.updates_sent += 1
        self.drawn_seq = frame.seq
        self._lock.notify_all()

    def _paint(self, now: float) -> None:
        lit = np.where(self._flash_until > now, self._flash_level, 0.0)
        colours = (_BRONZE + np.outer(lit, _FLASH - _BRONZE)).round().astype(np.uint8)
        if not np.array_equal(colours, self._colours):
            self._colours = colours
            self._bells.batched_colors = colours

    def _run(self) -> None:
        """Draw a held-back frame when it falls due; end each flash when it expires."""
        with self._lock:
            while not self._closed:
                now = time.monotonic()
                if self._pending is not None and now >= self._next_update_s:
                    frame, self._pending = self._pending, None
                    self._draw(frame)
                lit = self._flash_until[self._flash_until > 0.0]
                if lit.size and lit.min() <= now:
                    self._paint(now)
                    self._flash_until[self._flash_until <= now] = 0.0
                    lit = self._flash_until[self._flash_until > 0.0]
                due = [
                    t
                    for t in (
                        self._next_update_s if self._pending is not None else None,
                        lit.min() if lit.size else None,
                    )
                    if t is not None
                ]
                self._lock.wait(timeout=max(min(due) - now, 0.0) if due else None)

    async def _check_relay_key(self, conn: infra.WebsockClientConnection) -> None:
        ws = self._server._websock_server._live_connections.get(conn.client_id)
        if ws is None:
            return
        given = ws.request.headers.get(RELAY_KEY_HEADER, "") if ws.request else ""
        if not hmac.compare_digest(given.encode(), self._relay_key.encode()):
            await ws.close(4403, "the 3D view is reached through the carillon server")
