"""Fan-out to browsers: one bounded outbox and one sender task per client.

No client waits for another: ``Room`` only appends to outboxes (never awaits a socket), and
each client's own task drains its outbox into its socket. Events (strikes, cues, errors …) are
kept in order and never dropped: a client that falls ``max_events`` behind is cut off instead
(close code ``too_slow``) and resynchronises by sequence number when it reconnects. State
frames are not events: an outbox keeps only the newest, so a slow client gets the latest pose,
never a backlog.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Awaitable, Callable

SendText = Callable[[str], Awaitable[None]]
SendBytes = Callable[[bytes], Awaitable[None]]


class TooSlow(Exception):
    """The client fell further behind than its outbox holds."""


class Outbox:
    def __init__(self, send_text: SendText, send_bytes: SendBytes, max_events: int,
                 state: bool) -> None:
        self._send_text = send_text
        self._send_bytes = send_bytes
        self.max_events = max_events
        self.wants_state = state
        self._events: collections.deque[str] = collections.deque()
        self._state: bytes | None = None
        self._wake = asyncio.Event()
        self._overflow = asyncio.Event()
        self.overflowed = False
        self.closed = False
        self.sent_events = 0
        self.sent_states = 0
        self.skipped_states = 0  # replaced before they could be sent

    def event(self, text: str) -> None:
        """Queue an event (a pre-serialised JSON message) in order."""
        if self.closed:
            return
        if len(self._events) >= self.max_events:
            self.overflowed = True
            self._overflow.set()
            return
        self._events.append(text)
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

    def close(self) -> None:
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
            raise TooSlow(f"fell {self.max_events} events behind")
        sending.result()

    async def _send_loop(self) -> None:
        events = self._events
        while True:
            await self._wake.wait()
            self._wake.clear()
            while events:
                await self._send_text(events.popleft())
                self.sent_events += 1
            frame, self._state = self._state, None
            if frame is not None:
                await self._send_bytes(frame)
                self.sent_states += 1
            if self.closed:
                return
