"""The whole app (``create_app``) in this process, served by uvicorn on a free loopback port on a
thread of its own: real sockets and the real ASGI server, by default without an engine child or
viser. What the room does is driven from the test through ``Site.call`` (on the server's loop);
``serve(..., spawn_engines=True)`` gives the default room its real engine child instead, and
waits until it answers, as ``carillon serve`` does before it says ``ready``. ``Site.complaints``
is what the server logged as an error or with a traceback (a process's stderr, in process)."""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

import uvicorn

from server.app.app import create_app
from server.app.auth import Authority
from server.app.rooms import Room
from server.app.settings import Settings
from server.cli.serve import listening_socket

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


class Records(logging.Handler):
    """Log records of the server's loggers (and the root's) while the site runs."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if not any(r is record for r in self.records[-2:]):  # seen by both loggers
            self.records.append(record)


# uvicorn's own logging config (another server's in this process) stops "uvicorn" propagating to
# the root: both are watched
WATCHED_LOGGERS = ("", "uvicorn")


class Site:
    def __init__(
        self,
        settings: Settings,
        server: ReadyServer,
        app: Any,
        thread: threading.Thread,
        records: Records,
    ) -> None:
        self.settings = settings
        self.app = app
        self._server = server
        self._thread = thread
        self._records = records
        self.base_url = settings.base_url
        self.origin = settings.base_url

    def alive(self) -> bool:
        """Whether the server still runs (its thread, not asked to stop)."""
        return self._thread.is_alive() and not self._server.should_exit

    def complaints(self) -> list[str]:
        """What was logged at ERROR or above, or with a traceback, so far."""
        return [
            f"{r.name}: {r.getMessage()}"
            for r in list(self._records.records)
            if r.levelno >= logging.ERROR or r.exc_info
        ]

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

    def run(self, make: Callable[[], Awaitable[T]], timeout_s: float = 30.0) -> T:
        """``await make()`` on the server's event loop; its result."""
        assert self._server.loop is not None

        async def run() -> T:
            return await make()

        return asyncio.run_coroutine_threadsafe(run(), self._server.loop).result(timeout_s)


@contextmanager
def serve(data_dir: Path, **settings: Any) -> Iterator[Site]:
    sock = listening_socket(settings.get("host", "127.0.0.1"), 0)  # `carillon serve`'s socket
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
            log_config=None,  # no dictConfig: it would take the handlers off a live site's loggers
            ws_per_message_deflate=False,
            ws_max_size=1 << 20,
            lifespan="on",
            timeout_graceful_shutdown=5,
        )
    )  # as `carillon serve`
    records = Records()
    for name in WATCHED_LOGGERS:
        logging.getLogger(name).addHandler(records)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        assert server.ready.wait(120.0), "the in-process server did not start"
        site = Site(config, server, app, thread, records)
        room = site.room(config.default_room)
        if config.spawn_engines and room.elsewhere is None:  # (its own engine: another
            # process's, in a cluster, is that process's to wait for)
            assert server.loop is not None
            asyncio.run_coroutine_threadsafe(room.wait_ready(120.0), server.loop).result(130.0)
        yield site
    finally:
        server.should_exit = True
        thread.join(30.0)
        sock.close()
        for name in WATCHED_LOGGERS:
            logging.getLogger(name).removeHandler(records)


@contextmanager
def serve_with_engine(data_dir: Path, **settings: Any) -> Iterator[Site]:
    """``serve`` with the default room's real engine child, as ``carillon serve`` runs it
    (ready before it yields). At the end the server has logged no error and no traceback, and
    its engine never exited: what a process's stderr would have told."""
    with serve(data_dir, spawn_engines=True, **settings) as s:
        engine = s.room().engine_link.process
        assert engine is not None
        yield s
        assert not s.complaints(), s.complaints()
        assert s.call(lambda: (engine.starts, engine.exits)) == (1, [])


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
