"""The server's end of the engine ↔ server link (asyncio), and a threaded wrapper for tools.

``LinkServer`` accepts engines on ``ws://HOST:PORT/engine``: checks the hello and its token
(constant-time), answers ``welcome`` with where to resume strikes (the engine resends anything
newer than the strikes this server holds whole, so a reconnect loses none), acknowledges the
strikes as they are held whole (a strike's impact and its end), and hands strikes, their ends,
state frames and other messages to its ``sink``. Commands go back
with ``send``. A gap in strike numbers (a restarted engine) is counted, never hidden.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from server.link.protocol import (
    Ack,
    EngineMessage,
    Error,
    Hello,
    LinkError,
    Message,
    StateFrame,
    Strike,
    StrikeEnd,
    Welcome,
    decode_engine,
    decode_state,
    dumps,
    parse_hello,
)

log = logging.getLogger("carillon.link")


@dataclass
class LinkSink:
    """Callbacks for what arrives (called on the server's event loop), as the link's typed
    messages (``server.link.protocol``): ``Strike``, ``Health``, ``Fault`` ..., ``Hello``."""

    strike: Callable[[Strike, float], None] = lambda m, t: None
    strike_end: Callable[[StrikeEnd, float], None] = lambda m, t: None
    state: Callable[[StateFrame, float], None] = lambda f, t: None
    raw_state: Callable[[bytes, float], None] = lambda b, t: None  # the frame's bytes, as sent
    message: Callable[[EngineMessage, float], None] = lambda m, t: None
    connected: Callable[[Hello], None] = lambda hello: None
    disconnected: Callable[[], None] = lambda: None


@dataclass
class LinkCounters:
    strikes: int = 0
    duplicates: int = 0
    gaps: int = 0
    states: int = 0
    bad_messages: int = 0
    refused: int = 0
    connections: int = 0
    last_seq: int = 0  # the latest strike number held of the present engine run
    open: set[int] = field(default_factory=set)  # strikes held whose end has not come
    ends: int = 0
    runs: int = 1  # engine runs served (a restarted engine is a new run, numbered from 1)
    hellos: list[dict[str, Any]] = field(default_factory=list)

    @property
    def whole_upto(self) -> int:
        """Every strike up to this number is held whole (its end too): what is acknowledged."""
        return min(self.open) - 1 if self.open else self.last_seq


class LinkServer:
    """Serves one engine at a time per server (a room's engine)."""

    def __init__(self, token: str, sink: LinkSink, host: str = "127.0.0.1", port: int = 0):
        self.token = token
        self.sink = sink
        self.host = host
        self.port = port
        self.counters = LinkCounters()
        self._server: Server | None = None
        self._engine: ServerConnection | None = None

    async def start(self) -> None:
        self._server = await serve(
            self._handle, self.host, self.port, compression=None, max_size=2**20, ping_interval=None
        )
        self.port = self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}/engine"

    @property
    def engine_connected(self) -> bool:
        return self._engine is not None

    async def drop_engine(self) -> None:
        """Close the engine's connection (as a network fault would); it will dial again."""
        if self._engine is not None:
            await self._engine.close(1012, "dropped")

    async def send(self, message: Message | dict[str, Any]) -> bool:
        """Send a command to the engine; False if none is connected."""
        ws = self._engine
        if ws is None:
            return False
        try:
            await ws.send(dumps(message))
        except ConnectionClosed:
            return False
        return True

    async def _handle(self, ws: ServerConnection) -> None:
        if ws.request is None or ws.request.path.split("?")[0] != "/engine":
            await ws.close(4404, "the engine link lives at /engine")
            return
        try:
            hello = parse_hello(await asyncio.wait_for(ws.recv(), 5.0))
        except (LinkError, TimeoutError, ConnectionClosed) as e:
            self.counters.refused += 1
            await _refuse(ws, f"bad hello: {e}")
            return
        if not hmac.compare_digest(hello.token.encode(), self.token.encode()):
            self.counters.refused += 1
            await _refuse(ws, "bad token")
            return
        if self._engine is not None:
            await self._engine.close(4409, "replaced by a newer engine connection")
        self._engine = ws
        self.counters.connections += 1
        previous = self.counters.hellos[-1] if self.counters.hellos else None
        if previous is not None and previous.get("engine") != hello.engine:
            # another engine run (a restart): it numbers its strikes from 1 again; held
            # numbers are the old run's, which would drop the new run's first strikes
            self.counters.runs += 1
            self.counters.last_seq = 0
            self.counters.open.clear()
        self.counters.hellos.append({k: v for k, v in hello.items() if k != "token"})
        await ws.send(dumps(Welcome(resend_from=self.counters.whole_upto + 1)))
        self.sink.connected(hello)
        try:
            async for raw in ws:
                now = time.monotonic()
                if isinstance(raw, bytes):
                    try:
                        frame = decode_state(raw)
                    except LinkError:
                        self.counters.bad_messages += 1
                        continue
                    self.counters.states += 1
                    self.sink.raw_state(raw, now)
                    self.sink.state(frame, now)
                    continue
                try:
                    msg = decode_engine(raw)
                except LinkError as e:
                    self.counters.bad_messages += 1
                    log.warning("bad message from the engine: %s", e)
                    continue
                if isinstance(msg, Strike):
                    await self._strike(ws, msg, now)
                elif isinstance(msg, StrikeEnd):
                    await self._strike_end(ws, msg, now)
                elif isinstance(msg, Hello):
                    self.counters.bad_messages += 1  # a hello comes first, once
                else:
                    self.sink.message(msg, now)
        except ConnectionClosed:
            pass
        finally:
            if self._engine is ws:
                self._engine = None
                self.sink.disconnected()

    async def _strike(self, ws: ServerConnection, msg: Strike, now: float) -> None:
        seq = msg.seq
        c = self.counters
        if seq <= c.last_seq:
            c.duplicates += 1  # a resend of one already held
            return
        if seq != c.last_seq + 1:
            c.gaps += 1
            log.warning("strike gap: %d follows %d", seq, c.last_seq)
        before = c.whole_upto
        c.last_seq = seq
        c.strikes += 1
        if not msg.whole:
            c.open.add(seq)
        self.sink.strike(msg, now)
        await self._ack(ws, before)

    async def _strike_end(self, ws: ServerConnection, msg: StrikeEnd, now: float) -> None:
        c = self.counters
        if msg.seq not in c.open:
            c.duplicates += 1  # a resend of one already held, or of another run's
            return
        before = c.whole_upto
        c.open.discard(msg.seq)
        c.ends += 1
        self.sink.strike_end(msg, now)
        await self._ack(ws, before)

    async def _ack(self, ws: ServerConnection, before: int) -> None:
        """Acknowledge the strikes held whole, when that has grown."""
        upto = self.counters.whole_upto
        if upto > before:
            await ws.send(dumps(Ack(seq=upto)))


async def _refuse(ws: ServerConnection, why: str) -> None:
    try:
        await ws.send(dumps(Error(message=why)))
        await ws.close(4401, why[:100])
    except ConnectionClosed:
        pass


class ThreadedLinkServer:
    """A ``LinkServer`` on its own thread and loop: for the command line, benches and tests.
    Collects strikes and their ends (with their monotonic arrival time) and the latest state."""

    def __init__(self, token: str, host: str = "127.0.0.1", port: int = 0) -> None:
        self.strikes: list[tuple[Strike, float]] = []  # at their impact
        self.ends: list[tuple[StrikeEnd, float]] = []
        self.messages: list[tuple[EngineMessage, float]] = []
        self.latest_state: StateFrame | None = None
        self.changed = threading.Condition()
        sink = LinkSink(
            strike=self._on_strike,
            strike_end=self._on_strike_end,
            state=self._on_state,
            message=self._on_message,
        )
        self.link = LinkServer(token, sink, host, port)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="link-server", daemon=True
        )

    def _on_strike(self, msg: Strike, t: float) -> None:
        with self.changed:
            self.strikes.append((msg, t))
            self.changed.notify_all()

    def _on_strike_end(self, msg: StrikeEnd, t: float) -> None:
        with self.changed:
            self.ends.append((msg, t))
            self.changed.notify_all()

    def whole_strikes(self) -> list[Strike]:
        """The strikes whose end has come, whole (their contact and resting filled in)."""
        with self.changed:
            ends = {e.seq: e for e, _ in self.ends}
            return [
                msgspec.structs.replace(
                    s, contact_s=ends[s.seq].contact_s, resting=ends[s.seq].resting
                )
                if s.seq in ends
                else s
                for s, _ in self.strikes
                if s.whole or s.seq in ends
            ]

    def _on_state(self, frame: StateFrame, t: float) -> None:
        with self.changed:
            self.latest_state = frame
            self.changed.notify_all()

    def _on_message(self, msg: EngineMessage, t: float) -> None:
        with self.changed:
            self.messages.append((msg, t))
            self.changed.notify_all()

    def start(self) -> ThreadedLinkServer:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.link.start(), self._loop).result(5.0)
        return self

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.link.stop(), self._loop).result(5.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        self._loop.close()

    @property
    def url(self) -> str:
        return self.link.url

    def send(self, message: Message | dict[str, Any]) -> bool:
        return asyncio.run_coroutine_threadsafe(self.link.send(message), self._loop).result(5.0)

    def drop_engine(self) -> None:
        asyncio.run_coroutine_threadsafe(self.link.drop_engine(), self._loop).result(5.0)

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` holds (re-checked on every arrival) or the timeout."""
        with self.changed:
            return self.changed.wait_for(predicate, timeout_s)

    def __enter__(self) -> ThreadedLinkServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
