"""A room's performance: a piece (a MIDI file's strokes, ``server.music.score``) sent whole to the
engine as one ``perform`` command and played there on engine time, through the model, like a
player's strokes: its batons move, its strikes reach every client and the recording.

At most one plays at a time. The engine says when it starts (``playing``, with the engine time
of its t = 0), finishes or is stopped (``link.PerformanceEvent``); the room tells its clients
(``M.Performance``, with the reference notes when it starts, so that a teacher can draw them)."""

from __future__ import annotations

import asyncio
import secrets
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from server.app import messages as M
from server.app.fanout import Outbox
from server.app.rooms.engine_link import EngineLink
from server.link import protocol as link
from server.music.score import Stroke

ENGINE_ANSWER_S = 5.0  # the engine answers a perform or stop within a few ticks


class PerformanceRefused(Exception):
    """A performance that cannot start or stop: ``status`` the HTTP status, the message why."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class Playing:
    """The performance under way: who sent it, its strokes, and from the engine its start."""

    id: str
    by: str
    strokes: list[Stroke]
    duration_s: float
    start_t: float | None = None  # engine time of its t = 0, once the engine has said
    state: str = "starting"
    played: int = 0
    extra: dict[str, Any] = field(default_factory=dict)  # what the answer adds (outside ...)

    def message(self, state: str, t: float | None, **more: Any) -> M.Performance:
        return M.Performance(
            id=self.id,
            by=self.by,
            state=state,  # type: ignore[arg-type]
            t=t,
            start_t=self.start_t if self.start_t is not None else 0.0,
            duration_s=self.duration_s,
            strokes=len(self.strokes),
            played=self.played,
            **more,
        )

    def notes(self) -> list[dict[str, Any]]:
        """The reference notes: each stroke's bell and the engine time it is to sound (its
        note's; its start where that is not known)."""
        start = self.start_t or 0.0
        return [{"t": start + s.note_s, "bell": s.bell} for s in self.strokes]


class Performances:
    """The room's performance, if one plays (``current``); ``broadcast`` tells its clients,
    ``now`` is the engine's clock (``EngineClock.now``)."""

    def __init__(
        self,
        room_id: str,
        engine: EngineLink,
        broadcast: Callable[[link.Message], None],
        now: Callable[[], float | None],
    ) -> None:
        self.room_id = room_id
        self.current: Playing | None = None
        self._engine = engine
        self._broadcast = broadcast
        self._now = now
        self._waiting: dict[str, asyncio.Future[link.PerformanceEvent | link.Error]] = {}

    async def start(
        self, by: str, strokes: list[Stroke], lead_s: float = 0.2
    ) -> tuple[Playing, link.PerformanceEvent]:
        """Send ``strokes`` to the engine and wait until it plays them (its ``playing``)."""
        if self.current is not None:
            raise PerformanceRefused(
                f"performance {self.current.id} is playing in room {self.room_id!r} "
                f"(by the {self.current.by}); stop it first (DELETE .../performances)",
                409,
            )
        if not self._engine.connected:
            raise PerformanceRefused(
                f"room {self.room_id!r}: the engine is not connected (it is starting)", 503
            )
        duration = max(max(s.t_s + s.press_s, s.note_s) for s in strokes)
        playing = Playing(secrets.token_urlsafe(8), by, strokes, duration)
        self.current = playing
        command = link.PerformCommand(
            id=playing.id,
            strokes=[
                link.PerformStroke(
                    t=round(s.t_s, 6), bell=s.bell, peak_n=s.peak_n, press_s=s.press_s
                )
                for s in strokes
            ],
            lead_s=lead_s,
        )
        try:
            reply = await self._ask("perform", command)
        except BaseException:
            if self.current is playing:
                self.current = None
            raise
        if isinstance(reply, link.Error) or reply["type"] == "error":
            if self.current is playing:
                self.current = None
            raise PerformanceRefused(f"the engine refused the performance: {reply['message']}", 409)
        return playing, reply

    async def stop(self, by: str) -> tuple[Playing, link.PerformanceEvent | None]:
        """Stop the performance at once (the engine lets go of every baton)."""
        playing = self.current
        if playing is None:
            raise PerformanceRefused(f"nothing is playing in room {self.room_id!r}", 404)
        playing.extra["stopped_by"] = by
        if not self._engine.connected:
            self._end(playing, "stopped", None)
            return playing, None
        reply = await self._ask("stop_performance", link.StopPerformance(id=playing.id))
        if reply["type"] == "error" and self.current is playing:
            self._end(playing, "stopped", self._now())  # it had ended as we asked
        return playing, reply if reply["type"] == "performance" else None  # type: ignore[return-value]

    async def _ask(self, kind: str, command: link.Message) -> link.PerformanceEvent | link.Error:
        fut: asyncio.Future[link.PerformanceEvent | link.Error] = (
            asyncio.get_running_loop().create_future()
        )
        self._waiting[kind] = fut
        try:
            await self._engine.send(command)
            return await asyncio.wait_for(fut, ENGINE_ANSWER_S)
        except TimeoutError:
            raise PerformanceRefused(
                f"room {self.room_id!r}: the engine did not answer {kind!r} "
                f"within {ENGINE_ANSWER_S:g} s",
                503,
            ) from None
        finally:
            if self._waiting.get(kind) is fut:
                del self._waiting[kind]

    def _answer(self, kind: str, msg: link.PerformanceEvent | link.Error) -> None:
        fut = self._waiting.get(kind)
        if fut is not None and not fut.done():
            fut.set_result(msg)

    # -- from the engine ------------------------------------------------------------------------
    def engine_event(self, msg: link.PerformanceEvent) -> None:
        """The engine's ``performance``: it started, finished or was stopped."""
        playing = self.current
        if playing is None or msg["id"] != playing.id:
            return  # not this room's (an engine's performance the server did not send)
        playing.played = msg["played"]
        if msg["state"] == "playing":
            playing.start_t = msg["start_s"]
            playing.state = "playing"
            self._broadcast(playing.message("playing", msg["t"], notes=playing.notes()))
            self._answer("perform", msg)
        else:
            self._end(playing, msg["state"], msg["t"])
            self._answer("stop_performance", msg)

    def engine_reply(self, msg: link.Error) -> None:
        """An engine's ``error``: the answer to a ``perform`` or ``stop_performance``."""
        kind = msg.get("command")
        if kind in ("perform", "stop_performance"):
            self._answer(kind, msg)

    def engine_gone(self) -> None:
        """The engine went away (a new one knows nothing of the performance): it stopped."""
        if self.current is not None:
            self.current.extra["stopped_by"] = "engine"
            self._end(self.current, "stopped", None)

    def _end(self, playing: Playing, state: str, t: float | None) -> None:
        playing.state = state
        if self.current is playing:
            self.current = None
        more = (
            {"stopped_by": playing.extra.get("stopped_by", "engine")} if state == "stopped" else {}
        )
        self._broadcast(playing.message(state, t, **more))

    def joined(self, outbox: Outbox) -> None:
        """A client that joins while a performance plays gets it, with its notes."""
        playing = self.current
        if playing is not None and playing.state == "playing":
            outbox.event(M.dumps(playing.message("playing", self._now(), notes=playing.notes())))

    # -- what the routes answer -----------------------------------------------------------------
    def status(self) -> dict[str, Any] | None:
        """What plays (or None): its id, who sent it, notes, duration, position on the engine's
        clock and state."""
        p = self.current
        if p is None:
            return None
        now = self._now()
        position = None if now is None or p.start_t is None else now - p.start_t
        return {
            "id": p.id,
            "by": p.by,
            "notes": len(p.strokes),
            "bells": sorted({s.bell for s in p.strokes}),
            "duration_s": p.duration_s,
            "start_t": p.start_t,
            "position_s": position,
            "played": p.played,
            "state": p.state,
        }
