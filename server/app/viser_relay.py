"""The 3D view under the app's own origin: viser's client page and a relay of its WebSocket.

``GET /view/{room}/?token=T`` serves viser's client build straight from the installed package
(``CLIENT_BUILD_DIR``). That client connects to the WebSocket named by its ``websocket`` query
parameter, else to the page's own URL less query and trailing slash, which would lose the token;
so the page is always served at its canonical address, ``?token=T&websocket=ws://HOST/view/
{room}/ws?token=T`` (plus ``fixedDpr``, viser's pixel-ratio setting, when asked for), and any
other query (another ``websocket``, a ``playbackPath``: both would load a scene, markdown and
all, from elsewhere into this origin) is redirected to it. HOST is this server's own (the one
the request named when it is one of the server's own names, else ``Settings.base_url``), never
a Host header it does not own, and the redirect's ``Location`` is a path: a token never goes
to another host. Both answers carry ``Cache-Control: no-store``.

``WEBSOCKET /view/{room}/ws`` checks Origin, token and room like every stream (refusals are
accepted then closed with 4401/4403, 4404 for a room with no scene, so a client can read why),
then pumps frames between the viewer and the room's viser server on loopback (``RoomScene.url``,
with the relay key). Viewer → viser: binary msgpack only (a text frame or an undecodable one
closes with 1003), at most ``MAX_VIEWER_MESSAGE_BYTES`` (else 1009), rate-limited by the
settings, and only the message types in ``VIEWER_MESSAGES``: the view is read-only, so a share
URL request, an upload or a GUI edit is dropped here (and the share handler is gone in viser).
viser → viewer: everything, as it comes; a slow viewer backs up its own socket only, and viser
keeps just the newest pose for it. Revoking the viewer's token closes the stream (4401).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import functools
import hashlib
import math
from collections.abc import Mapping
from html.parser import HTMLParser
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlencode

import msgspec
import viser
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, RedirectResponse, Response
from starlette.websockets import WebSocket, WebSocketDisconnect
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

from server.app.auth import ROLES, AuthError, Ending, authorize, require, token_of
from server.app.ratelimit import TokenBucket
from server.app.scene import RoomScene
from server.app.settings import Settings

CLIENT_BUILD_DIR = Path(viser.__file__).resolve().parent / "client" / "build"


class _InlineScripts(HTMLParser):
    """The text of each ``<script>`` without a ``src`` (an attribute may hold any '>')."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=False)
        self.bodies: list[str] = []
        self._inside = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "script" and not any(name == "src" for name, _ in attrs):
            self._inside = True
            self.bodies.append("")

    def handle_endtag(self, tag: str) -> None:
        if tag == "script":
            self._inside = False

    def handle_data(self, data: str) -> None:
        if self._inside:
            self.bodies[-1] += data


@functools.cache
def view_policy() -> str:
    """The Content-Security-Policy of viser's page: its inline loader by hash (any other
    inline script is refused), the eval and WebAssembly its unpacked bundle needs, the inline
    styles its components inject; connections, frames and forms to this origin only."""
    inline = _InlineScripts()
    inline.feed((CLIENT_BUILD_DIR / "index.html").read_text(encoding="utf-8"))
    hashes = " ".join(
        "'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
        for body in inline.bodies
    )
    return (
        "default-src 'self'; "
        f"script-src 'self' {hashes} 'strict-dynamic' 'unsafe-eval' 'wasm-unsafe-eval' blob:; "
        "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
        "font-src 'self' data:; connect-src 'self' data: blob:; worker-src 'self' blob:; "
        "frame-ancestors 'self'; base-uri 'none'; form-action 'self'; object-src 'none'"
    )


MAX_VIEWER_MESSAGE_BYTES = 1 << 20
# viser's display settings a page address may carry (name: allowed range): they load nothing.
# fixedDpr pins the canvas's pixel ratio (a test's pictures stay comparable)
VIEW_SETTINGS = {"fixedDpr": (0.25, 4.0)}
_PRIVATE = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"}  # a token inside
VIEWER_MESSAGES = frozenset({"ViewerCameraMessage", "ScenePointerMessage", "SceneNodeClickMessage"})
CLOSE_NO_SCENE = 4404

router = APIRouter()


class _Typed(msgspec.Struct):
    type: str


_decode_type = msgspec.msgpack.Decoder(_Typed).decode


def _scene_of(conn: Request | WebSocket, room: str) -> RoomScene | None:
    scenes: Mapping[str, RoomScene] = getattr(conn.app.state, "scenes", {})
    return scenes.get(room)


def _own_origin(request: Request, settings: Settings) -> str:
    """The server's origin as this request named it, when that is one of the server's own
    (``127.0.0.1`` or ``localhost``); else ``Settings.base_url``. Never a forged Host."""
    named = f"{request.url.scheme}://{request.url.netloc}"
    return named if named in settings.origins - set(settings.extra_origins) else settings.base_url


def _stream_url(origin: str, room: str, token: str) -> str:
    scheme, _, authority = origin.partition("://")
    return (
        f"{'wss' if scheme == 'https' else 'ws'}://{authority}/view/{quote(room, safe='')}"
        f"/ws?{urlencode({'token': token})}"
    )


def _view_settings(request: Request) -> list[tuple[str, str]]:
    """The viser display settings the page keeps (``VIEW_SETTINGS``), checked: they load
    nothing. A value that is not a number within its range is refused, naming it (400)."""
    kept = []
    for name, (low, high) in VIEW_SETTINGS.items():
        values = request.query_params.getlist(name)
        if not values:
            continue
        try:
            value = float(values[-1])
        except ValueError:
            value = math.nan
        if not low <= value <= high:
            raise HTTPException(
                400, f"{name} must be a number within {low:g}..{high:g}, not {values[-1][:40]!r}"
            )
        kept.append((name, f"{value:g}"))
    return kept


@router.get("/view/{room}/", dependencies=[require(*ROLES)])
async def view_page(room: str, request: Request) -> Response:
    """viser's client page for ``room``, at its canonical address (see the module docstring)."""
    if _scene_of(request, room) is None:
        raise HTTPException(404, f"room {room!r} has no 3D view")
    token = token_of(request) or ""
    origin = _own_origin(request, request.app.state.settings)
    canonical = [
        ("token", token),
        ("websocket", _stream_url(origin, room, token)),
        *_view_settings(request),
    ]
    if sorted(request.query_params.multi_items()) != sorted(canonical):
        return RedirectResponse(
            f"/view/{quote(room, safe='')}/?{urlencode(canonical)}", 307, headers=_PRIVATE
        )
    return FileResponse(
        CLIENT_BUILD_DIR / "index.html",
        media_type="text/html",
        headers={**_PRIVATE, "Content-Security-Policy": view_policy()},
    )


@router.get("/view/{room}/{asset:path}")
async def view_asset(room: str, asset: str) -> Response:
    """A file of viser's client build beside its page (the 1.1 build is one file and needs
    none; a later one may). Public: these are viser's own static files."""
    root = CLIENT_BUILD_DIR
    path = (root / asset).resolve()
    if asset in ("", "index.html") or not path.is_relative_to(root) or not path.is_file():
        raise HTTPException(404, "no such file")
    return FileResponse(path)


async def _refuse(websocket: WebSocket, code: int, reason: str, subprotocol: str | None) -> None:
    await websocket.accept(subprotocol=subprotocol)
    await websocket.close(code=code, reason=reason[:120])


@router.websocket("/view/{room}/ws")
async def view_stream(websocket: WebSocket, room: str) -> None:
    """Relay one viewer to the room's viser server (see the module docstring)."""
    app: Any = websocket.app
    requested = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
    offered = requested[0] if requested else None
    try:
        who = authorize(websocket, app.state.settings, app.state.authority, ROLES, room)
        await app.state.authority.confirm(who)  # (revoked by another process of a cluster)
    except AuthError as e:
        await _refuse(websocket, e.close_code, str(e), offered)
        return
    rooms = getattr(app.state, "rooms", None)
    if rooms is not None:  # (in a cluster: a room just made elsewhere, opened here first)
        await rooms.find(room)
    scene = _scene_of(websocket, room)
    if scene is None:
        await _refuse(websocket, CLOSE_NO_SCENE, f"room {room!r} has no 3D view", offered)
        return
    try:
        upstream = await connect(
            scene.url,
            subprotocols=[Subprotocol(p) for p in requested],
            additional_headers=scene.relay_headers,
            compression=None,
            max_size=None,
            open_timeout=5.0,
            ping_interval=None,
        )
    except (OSError, InvalidHandshake, TimeoutError):
        await _refuse(websocket, 1011, "the 3D view is not available", offered)
        return
    async with upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)
        settings = app.state.settings
        bucket = TokenBucket(settings.rate_per_s, settings.rate_burst)
        down = asyncio.create_task(_downstream(upstream, websocket))
        up = asyncio.create_task(_upstream(websocket, upstream, bucket))
        ended = Ending()
        revocation = asyncio.create_task(ended.wait())
        try:
            with app.state.authority.watching(who, ended.revoked, ended.expired):
                done, _ = await asyncio.wait(
                    (down, up, revocation), return_when=asyncio.FIRST_COMPLETED
                )
        finally:
            for task in (down, up, revocation):
                task.cancel()
            await asyncio.gather(down, up, revocation, return_exceptions=True)
        if revocation in done:
            code, reason = 4401, revocation.result()
        else:
            code, reason = (down if down in done else up).result()
        await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await websocket.close(code=code, reason=reason[:120])


async def _downstream(upstream: ClientConnection, websocket: WebSocket) -> tuple[int, str]:
    """viser → viewer until viser closes; the close to pass on."""
    try:
        async for message in upstream:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)
    except ConnectionClosed:
        pass
    except (WebSocketDisconnect, RuntimeError, OSError):
        return 1000, ""  # the viewer left while we were sending
    code = upstream.close_code
    if code is None or code in (1005, 1006, 1015):
        return 1011, "the 3D view went away"
    return code, upstream.close_reason or ""


async def _upstream(
    websocket: WebSocket, upstream: ClientConnection, bucket: TokenBucket
) -> tuple[int, str]:
    """viewer → viser, checked, until the viewer leaves or breaks a rule; the close."""
    while True:
        event = await websocket.receive()
        if event["type"] == "websocket.disconnect":
            return 1000, ""
        data = event.get("bytes")
        if data is None:
            return 1003, "viser messages are binary"
        if len(data) > MAX_VIEWER_MESSAGE_BYTES:
            return 1009, f"message of {len(data)} bytes exceeds {MAX_VIEWER_MESSAGE_BYTES}"
        try:
            kind = _decode_type(data).type
        except (msgspec.DecodeError, msgspec.ValidationError):
            return 1003, "not a viser message"
        if kind not in VIEWER_MESSAGES or not bucket.take():
            continue  # read-only view, or too fast: dropped, the viewer carries on
        try:
            await upstream.send(data)
        except ConnectionClosed:
            return 1011, "the 3D view went away"
