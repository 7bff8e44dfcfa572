"""``Room``: one instrument, its engine, its clients, its recording and its 3D view, each a
part of its own (``clients``, ``engine_link``, ``recording``, ``profile``, ``view``); the room
wires what arrives from the engine and from the clients to them."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import msgspec

import profiles
from server.app import messages as M
from server.app.auth import Principal
from server.app.fanout import Outbox
from server.app.link_server import LinkServer, LinkSink
from server.app.rooms.clients import Client, Clients
from server.app.rooms.engine_link import EngineClock, EngineLink
from server.app.rooms.performance import Performances
from server.app.rooms.profile import Profile
from server.app.rooms.recording import Recorder
from server.app.rooms.view import RoomView
from server.link.protocol import (
    EngineMessage,
    Health,
    Hello,
    Message,
    StateFrame,
    Strike,
    StrikeEnd,
)

if TYPE_CHECKING:
    import collections

    from server.app.recordings import RecordingStore
    from server.app.scene import RoomScene

PLAYERS = ("performer", "teacher")
OWNER_POLL_S = 0.05  # how often a room waiting for another process's engine asks Redis


class Owner(Protocol):
    """The room's owner when it is another process of a cluster (``server.app.cluster``):
    its engine's account, and the way a command goes to its engine."""

    def engine_status(self) -> dict[str, Any]: ...

    async def engine_connected(self) -> bool: ...

    async def command(self, role: str, text: str) -> None: ...


class Room:
    """Its parts: ``fanout`` (``Clients``), ``engine_link`` (``EngineLink``), ``profile``
    (``Profile``), ``recorder`` (``Recorder``) and ``view`` (``RoomView``). What the rest of
    the server reads of them is here too (``clients``, ``clock``, ``recording`` ...)."""

    def __init__(
        self,
        room_id: str,
        instrument: profiles.Instrument,
        data_dir: Path,
        outbox_events: int = 4096,
        recordings: RecordingStore | None = None,
        scene_factory: Callable[[profiles.Instrument], RoomScene] | None = None,
        device: str | None = None,
        device_bells: str = "1,4,28,55",
        realtime: bool = True,
        spawn_engine: bool = True,
        outbox_bytes: int = 2 * 1024 * 1024,
    ) -> None:
        self.id = room_id
        self.instance = ""  # the Authority's instance of this name (RoomManager.create)
        self.elsewhere: Owner | None = None  # in a cluster, another process runs the engine
        self.owner: str | None = None  # in a cluster, the process that runs it (its id)
        # in a cluster, this process's link to Redis, as each health to its players says it
        self.redis_status: Callable[[], dict[str, Any]] | None = None
        self.fanout = Clients(room_id, outbox_events, outbox_bytes)
        self._engine_run = ""  # the connected engine's hello name: a new one is a new run
        self.engine_link = EngineLink(
            room_id,
            LinkSink(
                strike=self._on_strike,
                strike_end=self._on_strike_end,
                state=self._on_state,
                message=self._on_message,
                connected=self._on_connected,
                disconnected=self._on_disconnected,
                raw_state=self._on_raw_state,
            ),
            spawn_engine,
            device,
            device_bells,
            realtime,
        )
        self.profile = Profile(room_id, instrument, data_dir)
        self.recorder = Recorder(
            room_id, recordings, self.engine_link, self.fanout.broadcast, self.publish_strike
        )
        self.view = RoomView(scene_factory)
        self.performances = Performances(
            room_id, self.engine_link, self._performance_told, self.engine_link.clock.now
        )

    # -- what the rest of the server reads ------------------------------------------------------
    @property
    def instrument(self) -> profiles.Instrument:
        return self.profile.instrument

    @property
    def clients(self) -> set[Client]:
        return self.fanout.members

    @property
    def recent(self) -> collections.deque[str]:
        return self.fanout.recent

    @property
    def latest_state(self) -> bytes | None:
        return self.fanout.latest_state

    @property
    def recording(self) -> dict[str, Any] | None:
        return self.recorder.current

    @property
    def link(self) -> LinkServer:
        return self.engine_link.link

    @property
    def clock(self) -> EngineClock:
        return self.engine_link.clock

    @property
    def latest_frame_t(self) -> float | None:
        return self.engine_link.latest_frame_t

    @property
    def health(self) -> Health | None:
        return self.engine_link.health

    @property
    def scene(self) -> RoomScene | None:
        return self.view.scene

    # -- life ---------------------------------------------------------------------------------
    async def start(self, engine: bool = True) -> None:
        """The link, then the engine's process (it takes seconds to start), then what the room
        works out for itself meanwhile: the holding forces (Numba loads its kernels) and the
        scene. ``engine`` False: the engine starts when this process owns the room
        (``start_engine``, in a cluster)."""
        await self.engine_link.listen()
        if self.engine_link.spawns:
            await self.profile.save()
        if engine:
            self.engine_link.start(self.profile.path)
        await self.profile.start()
        await self.view.start(self.instrument, self.select)

    async def wait_ready(self, timeout_s: float) -> None:
        """Until the engine is connected over the link (and so answers); where another
        process of the cluster runs it, until that process says its engine is connected (read
        again every ``OWNER_POLL_S``: a welcome here must not say it is gone when it is there),
        or this process owns the room and its own engine connects."""
        deadline = time.monotonic() + timeout_s
        while (other := self.elsewhere) is not None:
            if await other.engine_connected():
                return
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"room {self.id}: the engine of its owner, another process, did not "
                    f"connect within {timeout_s:g} s"
                )
            await asyncio.sleep(OWNER_POLL_S)
        await self.engine_link.wait_ready(max(0.0, deadline - time.monotonic()))

    def start_engine(self) -> None:
        """This process has taken the room (a cluster's lease): its engine starts here, from
        the room's profile."""
        self.engine_link.start(self.profile.path)

    async def stop_engine(self) -> None:
        """This process no longer owns the room: its engine stops (the new owner's runs)."""
        await self.engine_link.stop()

    async def stop(self) -> None:
        self.recorder.shutdown()
        await self.engine_link.stop()
        self.fanout.close()
        await self.engine_link.close()
        await self.view.close()

    # -- from the engine ------------------------------------------------------------------------
    def _on_connected(self, hello: Hello) -> None:
        if hello.engine != self._engine_run:  # another run numbers its strikes from 1 again
            self._engine_run = hello.engine
            self.fanout.engine_restarted()
        self.engine_link.on_connected(hello)
        self.fanout.broadcast(M.EngineChanged(connected=True, sched=hello.get("sched")))

    def _on_disconnected(self) -> None:
        self.engine_link.on_disconnected()
        self.fanout.broadcast(M.EngineChanged(connected=False, sched=None))
        self.performances.engine_gone()

    def _on_strike(self, msg: Strike, now: float) -> None:
        if self.elsewhere is not None:  # (an engine stopping here: the room is another's now)
            return
        self.publish_strike(msg, "engine")

    def publish_strike(self, engine_msg: Strike | Mapping[str, Any], source: str) -> None:
        out = self.fanout.strike(engine_msg, source)
        if out is None:  # not numbered: this process may no longer own the room (a cluster)
            return
        if source == "engine":
            self.recorder.strike(out)
        self.view.strike(out)

    def _on_strike_end(self, msg: StrikeEnd, now: float) -> None:
        done = self.fanout.strike_end(msg)
        if done is not None:
            self.recorder.strike_end(done[0])

    def _on_raw_state(self, raw: bytes, now: float) -> None:
        self.fanout.state(raw)

    def _on_state(self, frame: StateFrame, now: float) -> None:
        self.engine_link.on_frame(frame.time_s, now)
        self.view.update(frame)
        self.recorder.state(frame)

    def _on_message(self, msg: EngineMessage, now: float) -> None:
        # by type name, not class: a message read as its fields (tests hand over dicts too)
        kind = msg["type"]
        if kind == "pong":
            self.clock.pong(msg, now)  # type: ignore[arg-type]
        elif kind == "health":
            self.engine_link.on_health(msg)  # type: ignore[arg-type]
            self.fanout.broadcast(self.with_redis(msg), roles=PLAYERS)
        elif kind in ("fault", "cue"):
            self.fanout.broadcast(msg, roles=PLAYERS if kind == "fault" else None)
            if kind == "cue":
                self.recorder.beat(msg)  # type: ignore[arg-type]
        elif kind in ("profile_applied", "error"):
            if kind == "error":
                self.fanout.broadcast(
                    M.error(f"engine: {msg.get('message')}", msg.get("command")),
                    roles=(*PLAYERS, "editor"),
                )
            self.profile.engine_reply(msg)  # type: ignore[arg-type]
            if kind == "profile_applied":
                self.fanout.broadcast(msg)
            else:
                self.performances.engine_reply(msg)  # type: ignore[arg-type]
        elif kind == "performance":  # a piece started, finished or stopped (Performances)
            self.performances.engine_event(msg)  # type: ignore[arg-type]

    def with_redis(self, health: Any) -> Any:
        """A health message with this process's link to Redis (``redis``), in a cluster."""
        if self.redis_status is None:
            return health
        status = self.redis_status()
        if isinstance(health, Health):
            return msgspec.structs.replace(health, redis=status)
        return {**health, "redis": status}

    def _performance_told(self, msg: Message) -> None:
        """A performance started or ended: every client is told, and the recording keeps it
        (an input of kind ``performance``, its reference notes with it)."""
        self.fanout.broadcast(msg)
        t = msg.get("t")
        self.recorder.input(
            t if t is not None else self.clock.now() or 0.0, "performance", dict(msg)
        )

    def select(self, bell: int) -> None:
        """A bell clicked in the 3D view: every page of the room selects it."""
        self.fanout.broadcast(M.select(bell, self.clock.now()))

    # -- clients --------------------------------------------------------------------------------
    def join(self, who: Principal, outbox: Outbox) -> Client:
        """Add a client: its welcome first, then the current state (and a performance that
        plays, with its notes)."""
        client = self.fanout.join(
            who,
            outbox,
            M.welcome(
                who.role,
                self.id,
                self.describe(),
                self.fanout.seq,
                self.engine_status(),
                self.recording,
                outbox.wants_state,
                self.fanout.limits(),
            ),
        )
        self.performances.joined(outbox)
        return client

    def leave(self, client: Client) -> None:
        self.fanout.leave(client)

    def describe(self) -> dict[str, Any]:
        return self.profile.describe()

    def engine_status(self) -> dict[str, Any]:
        """The engine's account (``connected``, ``t``, ``sched``, ``pid``, ``starts``); in a
        cluster the owner's, with ``owner``, the process that runs it."""
        if self.elsewhere is not None:
            return self.elsewhere.engine_status()
        status = self.engine_link.status()
        if self.owner is not None:
            status["owner"] = self.owner
        return status

    def resync(self, from_seq: int) -> tuple[str, int]:
        """One page of the strikes from ``from_seq`` still held (``Clients.resync``)."""
        return self.fanout.resync(from_seq)

    async def command(self, who: Principal, msg: Any) -> Message | None:
        """A validated client message; returns a reply for the sender, if any."""
        kind = msg.type
        if kind == "ping":
            return M.pong(msg.id, msg.client_t, time.monotonic(), self.clock.now())
        if self.elsewhere is not None:
            return await self._to_owner(who, msg)
        if kind == "recording":
            if msg.action == "start":
                return self.start_recording(who.role, msg.title)
            return self.stop_recording(who.role)
        refused = self.profile.refusal(msg)
        if refused is not None:
            return refused
        if not self.engine_link.connected:
            return M.error(f"{kind}: the engine is not connected (it is starting)", kind)
        await self.engine_link.send(M.to_engine(msg))
        if kind == "cue":
            self.fanout.broadcast(
                M.CueAnnounce(kind=msg.kind, bpm=msg.bpm, t=self.clock.now(), by=who.role),
                roles=PLAYERS,
            )
        self.recorder.input(self.clock.now() or 0.0, kind, msg.model_dump())
        return None

    async def _to_owner(self, who: Principal, msg: Any) -> Message | None:
        """A command for the engine (or the recording) of another process: refusals that
        need no engine are answered here, the rest goes to the owner, which validates it
        again and plays it as its own clients' (``server.app.cluster``)."""
        assert self.elsewhere is not None
        kind = msg.type
        if kind != "recording":
            refused = self.profile.refusal(msg)
            if refused is not None:
                return refused
            if not await self.elsewhere.engine_connected():
                return M.error(f"{kind}: the engine is not connected (it is starting)", kind)
        await self.elsewhere.command(who.role, msg.model_dump_json())
        return None

    # -- recording --------------------------------------------------------------------------------
    def start_recording(self, by: str, title: str | None = None) -> M.Error | None:
        return self.recorder.start(by, title, self.instrument)

    def recording_start_t(self) -> float:
        """Engine time (s) a recording started now begins at (``Recorder.start_t``)."""
        return self.recorder.start_t()

    def stop_recording(self, by: str) -> M.Error | None:
        return self.recorder.stop(by)

    def replay(self, strikes: list[Strike]) -> None:
        """Play recorded strikes to this room's clients at their recorded rhythm."""
        self.recorder.replay(strikes)

    # -- profiles ----------------------------------------------------------------------------------
    async def apply_profile(self, instrument: profiles.Instrument) -> dict[str, Any]:
        """Give the running engine a new profile (``Profile.apply``), then the 3D view and
        every page."""
        how = await self.profile.apply(instrument, self.engine_link)
        await self.view.set_instrument(instrument)
        self.fanout.broadcast(
            M.ProfileApplied(
                t=self.clock.now(), profile=instrument.id, how=how, instrument=self.describe()
            )
        )
        return {"room": self.id, "profile": instrument.id, "how": how}

    def summary(self) -> dict[str, Any]:
        sent, shared = self.fanout.sent()
        return {
            "id": self.id,
            "profile": self.instrument.id,
            "clients": len(self.clients),
            "roles": self.fanout.roles(),
            "strikes": self.fanout.seq,
            "engine": self.engine_status(),
            "events_sent": sent,
            "events_sent_shared": shared,
            "recording": self.recording,
        }
