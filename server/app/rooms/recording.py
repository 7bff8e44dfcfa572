"""A room's recording (into the ``RecordingStore``) and its replays."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol

import msgspec

import profiles
from server.app import messages as M
from server.app.rooms.engine_link import EngineLink
from server.link import protocol as link
from server.link.protocol import StateFrame

if TYPE_CHECKING:
    from server.app.recordings import RecordingStore


class Shared(Protocol):
    """In a cluster, where the running recording is told to the other processes (a new owner
    of the room records on into it: ``server.app.cluster.recording``)."""

    def started(self, current: Mapping[str, Any], profile_id: str, doc: Any, t0: float) -> None: ...

    def stopped(self, rec_id: int) -> None: ...


class Recorder:
    """The room's running recording, if any (``current``: id, by, title, state), what goes
    into it, and the replay of a recording's strikes. ``store`` None: a server that keeps no
    recordings. ``broadcast`` tells the room's clients; ``publish`` numbers and sends a strike
    on as the room's own."""

    def __init__(
        self,
        room_id: str,
        store: RecordingStore | None,
        engine: EngineLink,
        broadcast: Callable[[link.Message], None],
        publish: Callable[[link.Strike, str], None],
    ) -> None:
        self.room_id = room_id
        self.store = store
        self.current: dict[str, Any] | None = None
        self._open: dict[int, int] = {}  # room seq of a strike awaiting its end → its recording
        self._engine = engine
        self._broadcast = broadcast
        self._publish = publish
        self._replay: asyncio.Task[None] | None = None
        self.shared: Shared | None = None  # in a cluster (``server.app.cluster.share``)

    def start(self, by: str, title: str | None, instrument: profiles.Instrument) -> M.Error | None:
        if self.store is None:
            return M.error("recording: this server keeps no recordings", "recording")
        if self.current is not None:
            return M.error(
                f"recording: number {self.current['id']} is already running", "recording"
            )
        doc, t0 = profiles.store.to_document(instrument), self.start_t()
        rec_id = self.store.start(self.room_id, instrument.id, doc, by, t0, title)
        self.current = {"id": rec_id, "by": by, "title": title, "state": "recording"}
        if self.shared is not None:
            self.shared.started(self.current, instrument.id, doc, t0)
        self._broadcast(M.Recording(id=rec_id, by=by, title=title, state="recording"))
        return None

    def start_t(self) -> float:
        """Engine time (s) a recording started now begins at: that of the latest state frame
        the room has received, so that the frames arriving from now on lie after it (a strike
        goes out before the frame of its tick). The clock's estimate of the engine's present
        runs ahead of the frames by the link's lag, which under load would leave the first
        frames and strikes before the recording's start. That estimate when no frame has
        come."""
        now = self._engine.clock.now()
        frame_t = self._engine.latest_frame_t
        if frame_t is None:
            return now or 0.0
        return frame_t if now is None else min(now, frame_t)

    def stop(self, by: str) -> M.Error | None:
        if self.current is None or self.store is None:
            return M.error("recording: none is running", "recording")
        rec, self.current = self.current, None
        self.store.stop(rec["id"])
        if self.shared is not None:
            self.shared.stopped(rec["id"])
        self._broadcast(
            M.Recording(
                id=rec["id"], by=rec["by"], title=rec["title"], state="stopped", stopped_by=by
            )
        )
        return None

    def resume(self, current: dict[str, Any]) -> None:
        """Record on into a recording another process began (``current``: id, by, title;
        ``store.resume`` done): what this process numbers from now on goes into it."""
        self.current = {**current, "state": "recording"}

    def let_go(self) -> None:
        """This process no longer owns the room: the running recording ends in its own store,
        not in the cluster's (the new owner records on into it), and nobody is told."""
        rec, self.current = self.current, None
        self._open.clear()
        if rec is not None and self.store is not None:
            self.store.stop(rec["id"])

    def shutdown(self) -> None:
        """The room closes: no more replay, and a running recording stopped."""
        if self._replay is not None:
            self._replay.cancel()
        if self.current is not None and self.store is not None:
            self.stop("shutdown")

    # -- what goes in -----------------------------------------------------------------------------
    def strike(self, out: M.Strike) -> None:
        """A strike, recorded at its impact; one whose end is still to come is completed by
        ``strike_end``."""
        if self.current is not None and self.store is not None:
            self.store.add_strike(self.current["id"], out)  # type: ignore[arg-type]  # reads as one
            if out.contact_s is None:
                self._open[out.seq] = self.current["id"]

    def strike_end(self, whole: M.Strike) -> None:
        rec_id = self._open.pop(whole.seq, None)
        if rec_id is not None and self.store is not None and whole.contact_s is not None:
            self.store.end_strike(rec_id, whole.seq, whole.contact_s, bool(whole.resting))

    def state(self, frame: StateFrame) -> None:
        if self.current is not None and self.store is not None:
            self.store.add_state(self.current["id"], frame)

    def input(self, t: float, kind: str, msg: Mapping[str, Any]) -> None:
        if self.current is not None and self.store is not None:
            self.store.add_input(self.current["id"], t, kind, msg)

    def beat(self, cue: link.CueEvent) -> None:
        """A cue the engine rendered, at its engine time: a beat to time the playing against."""
        t = cue.get("t")
        if isinstance(t, (int, float)) and math.isfinite(t):
            self.input(t, "beat", msgspec.to_builtins(cue))

    # -- replay ---------------------------------------------------------------------------------
    def replay(self, strikes: list[link.Strike]) -> None:
        """Play recorded strikes to this room's clients at their recorded rhythm."""
        if self._replay is not None:
            self._replay.cancel()
        self._replay = asyncio.create_task(self._play(strikes), name=f"replay-{self.room_id}")

    async def _play(self, strikes: list[link.Strike]) -> None:
        if not strikes:
            return
        start = time.monotonic()
        t0 = strikes[0].t
        now_engine = self._engine.clock.now() or 0.0
        for s in strikes:
            delay = start + (s.t - t0) - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)  # the recorded rhythm
            self._publish(msgspec.structs.replace(s, t=now_engine + (s.t - t0) + 0.1), "replay")
