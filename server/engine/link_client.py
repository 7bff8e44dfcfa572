"""The engine's end of the engine ↔ server link: a thread with its own asyncio loop.

The real-time loop hands it strikes at their impact (``publish_strike``) and then their ends
(``publish_strike_end``): both kept, in order, until the server acknowledges the strike whole,
and resent after a reconnect, so none is ever lost; the newest state frame
(``publish_state``: a slow link gets the latest, never a backlog) and other events
(``publish``). Commands from the server arrive through ``on_command`` (called on the link's
thread: keep it to a queue put). It reconnects by itself, with back-off, until stopped.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from server.link.protocol import (
    Ack,
    Error,
    Hello,
    LinkError,
    Message,
    Strike,
    StrikeEnd,
    Welcome,
    decode_command,
    dumps,
)

log = logging.getLogger("carillon.link")

MAX_UNACKED = 1_000_000  # strikes kept for resending: hours of playing
BACKOFF_S = (0.05, 0.1, 0.2, 0.5, 1.0)


@dataclass
class _Held:
    """A strike kept until the server holds it whole: its impact, its end once known, and
    whether that end has gone out on the present connection."""

    strike: Strike
    end: StrikeEnd | None = None
    end_sent: bool = False


class LinkClient:
    """Dial ``url`` and keep the link up. ``hello`` is sent first on every connection."""

    def __init__(
        self,
        url: str,
        hello: Hello,
        on_command: Callable[[Message | dict[str, Any]], None],
        fifo_priority: int | None = None,
    ) -> None:
        """``fifo_priority``: run the link's thread under SCHED_FIFO at this priority (below
        the loop's), so that a strike leaves at once even when other processes fill the other
        core; refused quietly where the OS does not allow it."""
        self.url = url
        self.fifo_priority = fifo_priority
        self.hello = hello
        self.on_command = on_command
        self._unacked: collections.deque[_Held] = collections.deque()
        self._sent_upto = 0  # highest strike seq sent on the present connection
        self._state: bytes | None = None
        self._events: collections.deque[Message] = collections.deque(maxlen=1000)
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="carillon-link", daemon=True)
        self.connected = threading.Event()
        self.connections = 0
        self.refused: str | None = None
        self.overflowed = 0

    # -- called from the real-time loop ------------------------------------------------------
    def publish_strike(self, message: Strike) -> None:
        """A strike at its impact (numbered one after the last)."""
        with self._lock:
            if len(self._unacked) >= MAX_UNACKED:
                self._unacked.popleft()
                self.overflowed += 1
            self._unacked.append(_Held(message))
        self._poke()

    def publish_strike_end(self, message: StrikeEnd) -> None:
        """The end of a strike published before (ignored if it is no longer held)."""
        with self._lock:
            if self._unacked:
                k = message.seq - self._unacked[0].strike.seq  # held strikes run on by one
                if 0 <= k < len(self._unacked) and self._unacked[k].strike.seq == message.seq:
                    self._unacked[k].end = message
        self._poke()

    def publish_state(self, frame: bytes) -> None:
        self._state = frame
        self._poke()

    def publish(self, message: Message) -> None:
        self._events.append(message)
        self._poke()

    def _poke(self) -> None:
        if self.connected.is_set():
            self._poke_stop()

    @property
    def unacked(self) -> int:
        return len(self._unacked)

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._poke_stop()
        self._thread.join(timeout_s)

    def _poke_stop(self) -> None:
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None:
            with contextlib.suppress(RuntimeError):  # the loop may just have finished
                loop.call_soon_threadsafe(wake.set)

    def _run(self) -> None:
        if self.fifo_priority is not None:
            from server.engine.rtloop import request_fifo

            request_fifo(self.fifo_priority)
        try:
            asyncio.run(self._main())
        finally:
            self._loop = None

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        attempt = 0
        while not self._stop.is_set():
            try:
                async with connect(
                    self.url, compression=None, open_timeout=2.0, ping_interval=None, max_size=2**20
                ) as ws:
                    attempt = 0
                    await self._session(ws)
            except (
                OSError,
                ConnectionClosed,
                InvalidHandshake,
                InvalidURI,
                TimeoutError,
                LinkError,
            ) as e:
                log.info("link to %s down: %s", self.url, e)
            finally:
                self.connected.clear()
            if self._stop.is_set() or self.refused:
                break
            delay = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
            attempt += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), delay)
            self._wake.clear()

    async def _session(self, ws: ClientConnection) -> None:
        await ws.send(dumps(self.hello))
        welcome = decode_command(await asyncio.wait_for(ws.recv(), 5.0))
        if isinstance(welcome, Error):
            self.refused = welcome.message
            log.error("server refused the engine: %s", self.refused)
            return
        if not isinstance(welcome, Welcome):
            raise LinkError(f"expected 'welcome', got '{welcome.type}'")
        resume = welcome.resend_from
        with self._lock:
            while self._unacked and self._unacked[0].strike.seq < resume:
                self._unacked.popleft()
            for held in self._unacked:  # from here on, every strike and end goes again
                held.end_sent = False
        self._sent_upto = resume - 1
        self.connections += 1
        self.connected.set()
        receiver = asyncio.create_task(self._receive(ws))
        try:
            await self._send(ws, receiver)
        finally:
            receiver.cancel()

    async def _send(self, ws: ClientConnection, receiver: asyncio.Task[None]) -> None:
        assert self._wake is not None
        while not self._stop.is_set() and not receiver.done():
            self._wake.clear()
            with self._lock:  # strikes first, in order, each end after its strike
                pending = [
                    h
                    for h in self._unacked
                    if h.strike.seq > self._sent_upto or (h.end is not None and not h.end_sent)
                ]
            for h in pending:
                if h.strike.seq > self._sent_upto:
                    await ws.send(dumps(h.strike))
                    self._sent_upto = h.strike.seq
                end = h.end
                if end is not None and not h.end_sent:
                    await ws.send(dumps(end))
                    h.end_sent = True
            state, self._state = self._state, None
            if state is not None:
                await ws.send(state)
            while self._events:
                await ws.send(dumps(self._events.popleft()))
            if self._stop.is_set():
                break
            waiter = asyncio.ensure_future(self._wake.wait())
            done, _ = await asyncio.wait({receiver, waiter}, return_when=asyncio.FIRST_COMPLETED)
            if waiter not in done:
                waiter.cancel()
        if receiver.done() and receiver.exception() is not None:
            raise receiver.exception()  # type: ignore[misc]

    async def _receive(self, ws: ClientConnection) -> None:
        async for raw in ws:
            if isinstance(raw, bytes):
                continue
            try:
                msg = decode_command(raw)
            except LinkError as e:
                refused = _object_of(raw)
                if refused is None:  # not even a JSON object with a type
                    self.publish(Error(message=str(e)))
                else:  # the engine refuses it by name, counts it and answers the error
                    self.on_command(refused)
                continue
            if isinstance(msg, Ack):
                with self._lock:
                    while self._unacked and self._unacked[0].strike.seq <= msg.seq:
                        self._unacked.popleft()
            else:  # commands, pings (the engine answers with its clock), profiles
                self.on_command(msg)


def _object_of(raw: str) -> dict[str, Any] | None:
    """A refused message as a dict, if it is a JSON object with a string ``type``."""
    try:
        msg = msgspec.json.decode(raw, type=dict[str, Any])
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    return msg if isinstance(msg.get("type"), str) else None
