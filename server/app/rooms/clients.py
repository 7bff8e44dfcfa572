"""A room's clients and the fan-out to them.

A strike is numbered by the room (``seq`` runs on across engine restarts and replays, so a gap
seen by a client always means a missed strike), serialised once, framed once and appended to
every client's outbox; a state frame is offered to every client that wants it (the newest
replaces an unsent older one). Nothing here awaits a client's socket.

A room shared by several server processes (``server.app.cluster``): its owner delivers what it
numbers to its own clients at once, as one process does, and hands it to its ``relay`` (the
room's Redis stream); every other process delivers what the stream brings (``deliver_strike``,
``deliver_end``), so each strike is framed once per process and the resync ring is the same
everywhere. The owner numbers only while its relay says it may (``Relay.numbering``: its lease
could not have run out); strikes it numbered that the stream then refused (another process
took the room meanwhile) are retracted (``retract``).
"""

from __future__ import annotations

import collections
import itertools
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import msgspec

from server.app import messages as M
from server.app import wire
from server.app.auth import Principal
from server.app.fanout import Outbox
from server.link import protocol as link


@dataclass(eq=False)  # by identity: a set of connections
class Client:
    who: Principal
    outbox: Outbox
    joined: float = field(default_factory=time.monotonic)


class Relay(Protocol):
    """Where the owner of a room shared by several processes (``server.app.cluster``) sends
    what its clients get (delivered here at once, and to the other processes): numbered
    strikes and their ends (by the room's stream), state frames and broadcasts."""

    def numbering(self) -> bool:
        """Whether this process may number a strike now (it holds the room's lease)."""
        ...

    def strike(self, seq: int, text: str) -> None: ...

    def strike_end(self, seq: int, text: str, whole: str) -> None: ...

    def state(self, raw: bytes) -> None: ...

    def event(self, text: str, roles: tuple[str, ...] | None) -> None: ...


class Clients:
    """The room's connections, its strike numbering and the strikes still held for resync."""

    def __init__(self, room_id: str, outbox_events: int, outbox_bytes: int) -> None:
        self.room_id = room_id
        self.outbox_events = outbox_events
        self.outbox_bytes = outbox_bytes
        self.members: set[Client] = set()
        self.seq = 0  # the latest strike delivered (and kept for resync)
        self.numbered = 0  # the latest number given to a strike (here, or by the owner before)
        self.relay: Relay | None = None  # a room owned by this process of a cluster
        # the texts of the latest strikes, numbered self.seq - len + 1 … self.seq
        self.recent: collections.deque[str] = collections.deque(maxlen=M.RESYNC_KEPT)
        self.latest_state: bytes | None = None
        self._open: dict[int, M.Strike] = {}  # engine seq → its live strike, until its end
        self.events_sent = 0  # to clients that have left, and of those as shared frames
        self.events_sent_raw = 0

    def join(self, who: Principal, outbox: Outbox, welcome: M.Welcome) -> Client:
        """Add a client: its welcome first, then the current state (a late joiner sees the
        batons where they are at once)."""
        client = Client(who, outbox)
        outbox.event(M.dumps(welcome))
        if self.latest_state is not None:
            outbox.state(self.latest_state)
        self.members.add(client)
        return client

    def leave(self, client: Client) -> None:
        self.members.discard(client)
        client.outbox.close()
        self.events_sent += client.outbox.sent_events
        self.events_sent_raw += client.outbox.sent_raw

    def close(self) -> None:
        for c in list(self.members):
            c.outbox.close()

    def strike(self, engine_msg: link.Strike | Mapping[str, Any], source: str) -> M.Strike | None:
        """Number a strike and deliver it (``deliver_strike``), and hand it to the ``relay`` of
        a room shared by several processes; the message sent. One without its contact yet (a
        live impact) waits for ``strike_end``. None: not numbered (the relay may not number:
        this process's lease of the room may have run out)."""
        if self.relay is not None and not self.relay.numbering():
            return None
        self.numbered = max(self.numbered, self.seq) + 1
        out = M.strike(self.room_id, self.numbered, engine_msg, time.monotonic(), source)
        text = M.dumps(out)
        if out.contact_s is None and out.engine_seq is not None:
            self._open[out.engine_seq] = out
        self.deliver_strike(out.seq, text)
        if self.relay is not None:
            self.relay.strike(out.seq, text)
        return out

    def deliver_strike(self, seq: int, text: str) -> None:
        """A numbered strike to every client (framed once, the same bytes for every client),
        its text kept for resync. One delivered already is not delivered again; after a gap
        (a stream trimmed past what this process had read) the ring restarts at ``seq``."""
        if seq <= self.seq:
            return
        if seq != self.seq + 1:
            self.recent.clear()
        self.seq = seq
        self.recent.append(text)
        frame = wire.text_frame(text)
        for c in self.members:
            c.outbox.event(text, frame)

    def strike_end(self, end: link.StrikeEnd) -> tuple[M.Strike, M.StrikeEnd] | None:
        """The end of an engine strike sent at its impact: delivered (``deliver_end``) or
        relayed as the strike was. The whole strike and the end sent; None for an end of no
        open strike (another engine run's)."""
        out = self._open.pop(end.seq, None)
        if out is None:
            return None
        whole = msgspec.structs.replace(out, contact_s=end.contact_s, resting=end.resting)
        msg = M.StrikeEnd(
            room=self.room_id,
            seq=out.seq,
            bell=out.bell,
            t=end.t,
            contact_s=end.contact_s,
            resting=end.resting,
            engine_seq=end.seq,
        )
        text, whole_text = M.dumps(msg), M.dumps(whole)
        self.deliver_end(out.seq, text, whole_text)
        if self.relay is not None:
            self.relay.strike_end(out.seq, text, whole_text)
        return whole, msg

    def deliver_end(self, seq: int, text: str, whole: str) -> None:
        """A strike's end to every client, and the strike held for resync made whole."""
        k = seq - (self.seq - len(self.recent) + 1)
        if 0 <= k < len(self.recent):
            self.recent[k] = whole  # a resync hands it out whole
        frame = wire.text_frame(text)
        for c in self.members:
            c.outbox.event(text, frame)

    def retract(self, to_seq: int, numbered: int, reason: str) -> int:
        """The strikes after ``to_seq`` delivered here are withdrawn (numbers another process
        gives now): the resync ring and ``seq`` go back to ``to_seq``, numbering goes on after
        ``numbered``, and every client is closed with ``retracted`` (4410): reconnected, its
        welcome's ``last_seq`` says from where to forget and resync. How many were withdrawn."""
        n = max(0, self.seq - to_seq)
        for _ in range(min(n, len(self.recent))):
            self.recent.pop()
        self.seq = min(self.seq, to_seq)
        self.numbered = max(self.seq, numbered)
        self._open = {k: v for k, v in self._open.items() if v.seq <= to_seq}
        for c in list(self.members):
            c.outbox.close(M.CLOSE_CODES["retracted"], reason)
        return n

    def engine_restarted(self) -> None:
        """A new engine run numbers its strikes from 1: the old run's open ones end no more."""
        self._open.clear()

    def state(self, raw: bytes) -> None:
        self.latest_state = raw
        for c in self.members:
            c.outbox.state(raw)
        if self.relay is not None:
            self.relay.state(raw)

    def broadcast(self, msg: link.Message, roles: tuple[str, ...] | None = None) -> None:
        text = M.dumps(msg)
        self.send_event(text, roles)
        if self.relay is not None:
            self.relay.event(text, roles)

    def send_event(self, text: str, roles: tuple[str, ...] | None = None) -> None:
        """An event's text to this process's clients of ``roles`` (None: all)."""
        for c in self.members:
            if roles is None or c.who.role in roles:
                c.outbox.event(text)

    def resync(self, from_seq: int) -> tuple[str, int]:
        """One page of the strikes from ``from_seq`` still held, as a ``strikes`` message
        (its text, and how many strikes it holds): at most ``M.RESYNC_PAGE`` strikes, made of
        the texts the fan-out sent (nothing is encoded again), continued from ``next_seq``."""
        first = self.seq - len(self.recent) + 1
        start = max(from_seq, first)
        stop = min(start + M.RESYNC_PAGE, self.seq + 1)
        texts = (
            list(itertools.islice(self.recent, start - first, stop - first))
            if start <= self.seq
            else []
        )
        next_seq = stop if stop <= self.seq else None
        return M.strikes_page(from_seq, first, next_seq, self.seq, texts), len(texts)

    def limits(self) -> dict[str, Any]:
        return {
            "max_message_bytes": M.MAX_MESSAGE_BYTES,
            "outbox_events": self.outbox_events,
            "outbox_bytes": self.outbox_bytes,
            "resync_kept": M.RESYNC_KEPT,
            "resync_page": M.RESYNC_PAGE,
        }

    def roles(self) -> dict[str, int]:
        return dict(collections.Counter(c.who.role for c in self.members))

    def sent(self) -> tuple[int, int]:
        """Events sent, and of those as shared frames, by clients present and gone."""
        return (
            self.events_sent + sum(c.outbox.sent_events for c in self.members),
            self.events_sent_raw + sum(c.outbox.sent_raw for c in self.members),
        )
