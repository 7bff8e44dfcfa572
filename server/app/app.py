"""``create_app(settings)``: the FastAPI application.

Its lifespan opens the recording database, the profile library and the default room (which
spawns its engine and its viser scene; with ``Settings.redis_url``, the connection to the Redis
the rooms are shared through first, and the engine only where this process owns the room,
``server.app.cluster``; there too the invite revocations, the rooms created by REST and the
REST rate limits are the cluster's), and closes them in the reverse order: a stopped server
leaves every recording flushed and marked stopped. Every route checks Origin, token and role
(``server.app.auth``); the pages are the invite links' targets.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Iterator, Mapping
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

import profiles
import web
from server.app import (
    api_performances,
    api_profiles,
    api_recordings,
    api_rooms,
    api_sound,
    streams,
    viser_relay,
    wire,
)
from server.app.auth import Authority, Principal, require
from server.app.cluster import Cluster
from server.app.cluster.limits import SharedLimiter
from server.app.cluster.registry import Registry
from server.app.cluster.revocations import Revocations
from server.app.profile_library import ProfileLibrary
from server.app.ratelimit import RestLimiter
from server.app.recordings import RecordingStore
from server.app.rooms import Room, RoomManager
from server.app.settings import Settings

log = logging.getLogger("carillon.app")

# The pages' Content-Security-Policy: scripts, styles, connections and frames of this origin
# only (the pages hold no inline script or style); audio and images may be made in the page.
PAGE_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; "
    "img-src 'self' data: blob:; media-src 'self' blob:; connect-src 'self'; "
    "worker-src 'self' blob:; frame-src 'self'; frame-ancestors 'self'; "
    "base-uri 'none'; form-action 'self'; object-src 'none'"
)
# On every HTTP response that lacks them: no MIME sniffing, no Referer (invite tokens ride in
# page URLs), the policy (viser's page brings its own: server/app/viser_relay.py).
SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy", PAGE_POLICY.encode()),
)

PAGE_FILES = {
    "play": ("performer", "player.html"),
    "teach": ("teacher", "teacher.html"),
    "listen": ("listener", "listener.html"),
    "edit": ("editor", "editor.html"),
}


def create_app(settings: Settings) -> FastAPI:
    data_dir = Path(settings.data_dir)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # rooms shared with other processes: a Redis that does not answer starts nothing
        cluster = (
            await Cluster.open(settings.redis_url, settings.redis_lease_s)
            if settings.redis_url
            else None
        )
        app.state.cluster = cluster
        data_dir.mkdir(parents=True, exist_ok=True)
        store = RecordingStore(
            data_dir / "recordings.sqlite3", commit_interval_s=settings.recording_commit_s
        )
        app.state.recordings = store
        scene_factory = _make_scene if settings.viser else None
        app.state.rooms = RoomManager(
            lambda room_id, inst: Room(
                room_id,
                inst,
                data_dir,
                settings.outbox_events,
                store,
                scene_factory,
                settings.device,
                settings.device_bells,
                settings.realtime,
                settings.spawn_engines,
                settings.outbox_bytes,
            ),
            app.state.authority,
            cluster,
        )
        revocations = registry = None
        try:
            if cluster is not None:  # revoked on one process, refused on all; one allowance
                revocations = Revocations(cluster.client, app.state.authority)
                await revocations.start()
                app.state.limiter = SharedLimiter(cluster.client)
            room = await app.state.rooms.create(
                settings.default_room, app.state.library.instrument(settings.profile), first=True
            )
            if cluster is not None:  # the rooms the other processes created, opened here
                registry = Registry(cluster.client, app.state.rooms)
                app.state.rooms.registry = registry
                await registry.start()
            # the editor's simulations compile while the engine starts, on the other core:
            # once its process exists (begun first, Numba's loading of the cached kernels,
            # which holds the interpreter, kept the server from even starting it for ~1 s)
            await room.engine_link.wait_spawned()
            await asyncio.to_thread(api_profiles.warm_up)
            yield
        finally:
            if registry is not None:
                await registry.stop()
            await app.state.rooms.stop()
            if revocations is not None:
                await revocations.stop()
            if cluster is not None:
                await cluster.close()
            store.close()

    # No interactive docs pages (they would be pages without a token); the OpenAPI document is
    # public, as the static scripts are: neither holds anything of a room.
    app = FastAPI(
        title="Haptic Carillon",
        version="1",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url="/api/openapi.json",
    )
    app.state.settings = settings
    app.state.authority = Authority(
        settings.secret, settings.token_ttl_s, data_dir / "revoked.json"
    )
    app.state.limiter = RestLimiter()
    app.state.library = ProfileLibrary(data_dir)
    app.state.scenes = _Scenes(app)
    for router in (
        streams.router,
        api_rooms.router,
        api_performances.router,
        api_profiles.router,
        api_recordings.router,
        api_sound.router,
        viser_relay.router,
    ):
        app.include_router(router)
    _pages(app)
    app.add_middleware(wire.capture_send)
    app.add_middleware(_SecurityHeaders)
    _document_refusals(app)
    app.add_exception_handler(RequestValidationError, _refused)
    return app


async def _refused(request: Request, exc: Exception) -> JSONResponse:
    """A request FastAPI's own validation refused (path, query or body): the one refusal shape
    of every route, ``{"detail": "...", "errors": [{"loc", "msg"}]}``, naming where."""
    assert isinstance(exc, RequestValidationError)
    errors = [
        {"loc": list(e.get("loc", ())) or ["request"], "msg": str(e.get("msg", "invalid"))}
        for e in exc.errors()
    ]
    detail = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors)
    return JSONResponse({"detail": detail or "the request is invalid", "errors": errors}, 422)


REFUSAL_SCHEMA: dict[str, Any] = {
    "title": "Refusal",
    "type": "object",
    "required": ["detail"],
    "properties": {
        "detail": {"type": "string", "description": "what was wrong"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["loc", "msg"],
                "properties": {
                    "loc": {
                        "type": "array",
                        "items": {"anyOf": [{"type": "string"}, {"type": "integer"}]},
                    },
                    "msg": {"type": "string"},
                },
            },
        },
    },
}


def _document_refusals(app: FastAPI) -> None:
    """The OpenAPI document declares the app's refusals as they are (docs/api.md): every 4xx
    an operation documents, FastAPI's default 422 included, is a ``Refusal``."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = FastAPI.openapi(app)
        schemas = schema.setdefault("components", {}).setdefault("schemas", {})
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        schemas["Refusal"] = REFUSAL_SCHEMA
        for item in schema.get("paths", {}).values():
            for operation in item.values():
                for code, response in operation.get("responses", {}).items():
                    if str(code).startswith("4"):
                        if str(code) == "422":
                            response["description"] = "Refused: what was wrong, and where"
                        response["content"] = {
                            "application/json": {"schema": {"$ref": "#/components/schemas/Refusal"}}
                        }
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


class _SecurityHeaders:
    """Adds ``SECURITY_HEADERS`` to every HTTP response that lacks them (pure ASGI)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Any) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers += [(k, v) for k, v in SECURITY_HEADERS if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _make_scene(instrument: profiles.Instrument) -> Any:
    from server.app.scene import RoomScene

    return RoomScene(instrument)


class _Scenes(Mapping[str, Any]):
    """Each open room's viser scene by room id (for the relay)."""

    def __init__(self, app: FastAPI) -> None:
        self._app = app

    def _all(self) -> dict[str, Any]:
        rooms: RoomManager | None = getattr(self._app.state, "rooms", None)
        if rooms is None:
            return {}
        return {rid: r.scene for rid, r in rooms.rooms.items() if r.scene is not None}

    def __getitem__(self, room: str) -> Any:
        return self._all()[room]

    def __iter__(self) -> Iterator[str]:
        return iter(self._all())

    def __len__(self) -> int:
        return len(self._all())


def _pages(app: FastAPI) -> None:
    assets = web.asset_dir()
    app.mount("/static", StaticFiles(directory=assets), name="static")

    @app.get("/favicon.ico", include_in_schema=False)
    async def favicon() -> FileResponse:
        return FileResponse(assets / "favicon.svg", media_type="image/svg+xml")

    def page(kind: str) -> Any:
        role, filename = PAGE_FILES[kind]

        allowed = require(role)  # (a closure's name cannot appear in a postponed annotation)

        async def serve(room: str, request: Request, who: Principal = allowed) -> FileResponse:
            if request.app.state.rooms.get(room) is None:
                raise HTTPException(404, f"there is no room {room!r}")
            return FileResponse(assets / filename, headers={"Cache-Control": "no-store"})

        return serve

    for kind in PAGE_FILES:
        app.add_api_route(f"/{kind}/{{room}}", page(kind), methods=["GET"], include_in_schema=False)
