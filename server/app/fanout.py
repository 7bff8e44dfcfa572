"""Fan-out to browsers: one bounded outbox and one sender task per client.

No client waits for another: ``Room`` only appends to outboxes (never awaits a socket), and
each client's own task drains its outbox into its socket. Events (strikes, cues, errors …) are
kept in order and never dropped: a client that falls ``max_events`` behind, or whose queued
events hold more than ``max_bytes`` of text (resync pages are large), is cut off instead
(close code ``too_slow``) and resynchronises by sequence number when it reconnects. State
frames are not events: an outbox keeps only the newest, so a slow client gets the latest pose,
never a backlog.

The fast path: an event for a client whose sender is parked with nothing queued is sent at
once, inside ``event()``: its send coroutine is started there and almost always finishes there
(a socket write that need not wait), which saves waking a task per client per strike, about
40 % of what a fan-out costs (``docs/benchmarks.md``). A send that must wait (a full socket)
is handed, as it stands, to the client's sender task, which finishes it before anything else;
so the order of events, the cut-off of a slow client and "nobody waits for anybody" hold as
before.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any

SendText = Callable[[str], Coroutine[Any, Any, None]]
SendBytes = Callable[[bytes], Awaitable[None]]


class TooSlow(Exception):
    """The client fell further behind than its outbox holds."""


class Outbox:
    def __init__(
        self,
        send_text: SendText,
        send_bytes: SendBytes,
        max_events: int,
        state: bool,
        raw_write: Callable[[bytes], bool] | None = None,
        max_bytes: int = 2 * 1024 * 1024,
    ) -> None:
        """``raw_write`` (``server.app.wire``): writes a frame made once for every client, or
        declines (False) where only the normal path may send. ``max_bytes``: characters of
        queued event text past which the client is cut off too."""
        self._raw_write = raw_write
        self._send_text = send_text
        self._send_bytes = send_bytes
        self.max_events = max_events
        self.max_bytes = max_bytes
        self._queued_chars = 0
        self.wants_state = state
        self._events: collections.deque[str] = collections.deque()
        self._state: bytes | None = None
        self._wake = asyncio.Event()
        self._overflow = asyncio.Event()
        self.overflowed = False
        self.closed = False
        self.close_with: tuple[int, str] | None = None  # a close code and reason, if not 1001
        self._idle = False  # the sender is parked, nothing queued: an event may go at once
        self._stuck: tuple[Coroutine[Any, Any, None], Any] | None = None  # a send that waits
        self._failure: Exception | None = None  # what a send started by event() raised
        self.sent_events = 0
        self.sent_raw = 0  # of which written as a frame made once for everyone
        self.sent_states = 0
        self.skipped_states = 0  # replaced before they could be sent

    def event(self, text: str, frame: bytes | None = None) -> None:
        """Queue an event (a pre-serialised JSON message) in order; sent at once, here, when
        the sender is parked with nothing queued."""
        if self.closed:
            return
        if self._idle and not self._events:
            if frame is not None and self._raw_write is not None and self._raw_write(frame):
                self.sent_events += 1
                self.sent_raw += 1
                return
            self._send_now(text)
            return
        if len(self._events) >= self.max_events or self._queued_chars + len(text) > self.max_bytes:
            self.overflowed = True
            self._overflow.set()
            return
        self._events.append(text)
        self._queued_chars += len(text)
        self._wake.set()

    def _send_now(self, text: str) -> None:
        """Start the send here; if it has to wait, the sender task takes it over."""
        send = self._send_text(text)
        try:
            waiting = send.send(None)
        except StopIteration:
            self.sent_events += 1
            return
        except Exception as e:  # the socket failed: the sender task raises it
            self._failure = e
        else:
            self._stuck = (send, waiting)
        self._idle = False
        self._wake.set()

    def state(self, frame: bytes) -> None:
        """Offer the newest state frame; an unsent older one is replaced."""
        if not self.wants_state or self.closed:
            return
        if self._state is not None:
            self.skipped_states += 1
        self._state = frame
        self._wake.set()

    @property
    def backlog(self) -> int:
        return len(self._events)

    def close(self, code: int | None = None, reason: str = "") -> None:
        """Stop sending; the connection is closed with ``code`` (default: 1001, the room was
        closed)."""
        if code is not None and not self.closed:
            self.close_with = (code, reason)
        self.closed = True
        self._wake.set()

    async def run(self) -> None:
        """Send until closed; raises ``TooSlow`` as soon as the client overflows its outbox
        (even while a send is stuck on a stalled socket), and whatever the socket raises."""
        sending = asyncio.ensure_future(self._send_loop())
        overflow = asyncio.ensure_future(self._overflow.wait())
        try:
            await asyncio.wait({sending, overflow}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (sending, overflow):
                task.cancel()
        if self.overflowed:
            raise TooSlow(f"fell {self.max_events} events or {self.max_bytes} bytes behind")
        sending.result()

    async def _send_loop(self) -> None:
        try:
            while True:
                self._idle = True  # (a set wake returns at once: no event can slip in)
                await self._wake.wait()
                self._idle = False
                self._wake.clear()
                await self._send_pending()
                if self.closed:
                    return
        finally:
            self._idle = False

    async def _send_pending(self) -> None:
        events = self._events
        if self._failure is not None:
            raise self._failure
        if self._stuck is not None:
            send, waiting = self._stuck
            self._stuck = None
            await _finish(send, waiting)
            self.sent_events += 1
        while events:
            text = events.popleft()
            self._queued_chars -= len(text)
            await self._send_text(text)
            self.sent_events += 1
        frame, self._state = self._state, None
        if frame is not None:
            await self._send_bytes(frame)
            self.sent_states += 1


async def _finish(send: Coroutine[Any, Any, None], waiting: Any) -> None:
    """Run a send started elsewhere on to its end, as a task would: wait for the future it
    yielded (``None``: one turn of the loop), resume it, again until it returns. Cancelled,
    the send is closed (its ``finally`` blocks run)."""
    try:
        while True:
            if waiting is None:
                await asyncio.sleep(0)
            elif asyncio.isfuture(waiting):
                waiting._asyncio_future_blocking = False
                await asyncio.wait((waiting,))
            else:
                raise RuntimeError(f"a send yielded {waiting!r}, not a future")
            waiting = send.send(None)
    except StopIteration:
        return
    finally:
        send.close()
