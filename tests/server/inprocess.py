"""The whole app (``create_app``) in this process, served by uvicorn on a free loopback port on a
thread of its own: real sockets and the real ASGI server, without an engine child or viser.
What the room does is driven from the test through ``Site.call`` (on the server's loop)."""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

import uvicorn

from server.app.app import create_app
from server.app.auth import Authority
from server.app.rooms import Room
from server.app.settings import Settings

from .wsclient import Peer

T = TypeVar("T")


class ReadyServer(uvicorn.Server):
    """uvicorn's server, telling when it listens (``ready``) and on which loop."""

    def __init__(self, config: uvicorn.Config) -> None:
        super().__init__(config)
        self.ready = threading.Event()
        self.loop: asyncio.AbstractEventLoop | None = None

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        self.loop = asyncio.get_running_loop()
        await super().startup(sockets)
        self.ready.set()


class Site:
    def __init__(self, settings: Settings, server: ReadyServer, app: Any) -> None:
        self.settings = settings
        self.app = app
        self._server = server
        self.base_url = settings.base_url
        self.origin = settings.base_url

    @property
    def authority(self) -> Authority:
        authority: Authority = self.app.state.authority
        return authority

    def room(self, room_id: str = "main") -> Room:
        room: Room | None = self.app.state.rooms.get(room_id)
        assert room is not None, f"no room {room_id!r}"
        return room

    def token(self, role: str, room: str = "main", ttl_s: float | None = None) -> str:
        return self.call(lambda: self.authority.issue(role, room, ttl_s))

    def ws_url(self, token: str, room: str = "main") -> str:
        return f"ws://{self.base_url.removeprefix('http://')}/ws/{room}?token={token}"

    def peer(self, role: str, room: str = "main", token: str | None = None) -> Peer:
        return Peer(self.ws_url(token or self.token(role, room), room), self.origin)

    def call(self, fn: Callable[[], T], timeout_s: float = 30.0) -> T:
        """``fn()`` on the server's event loop (where rooms and outboxes live); its result."""
        assert self._server.loop is not None

        async def run() -> T:
            return fn()

        return asyncio.run_coroutine_threadsafe(run(), self._server.loop).result(timeout_s)


@contextmanager
def serve(data_dir: Path, **settings: Any) -> Iterator[Site]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    base = Settings(
        data_dir=data_dir,
        port=port,
        spawn_engines=False,
        viser=False,
        realtime=False,
        secret="in-process-secret",
    )
    config = replace(base, **settings)
    app = create_app(config)
    server = ReadyServer(
        uvicorn.Config(
            app,
            log_level="warning",
            ws_per_message_deflate=False,
            ws_max_size=1 << 20,
            lifespan="on",
            timeout_graceful_shutdown=5,
        )
    )  # as `carillon serve`
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        assert server.ready.wait(120.0), "the in-process server did not start"
        yield Site(config, server, app)
    finally:
        server.should_exit = True
        thread.join(30.0)
        sock.close()


def engine_strike(bell: int, t: float, seq: int, velocity_m_s: float = 1.0) -> dict[str, Any]:
    """A strike as the engine's link delivers it."""
    return {
        "type": "strike",
        "seq": seq,
        "bell": bell,
        "t": t,
        "velocity_m_s": velocity_m_s,
        "contact_s": 0.002,
        "still_moving": False,
        "resting": False,
    }
