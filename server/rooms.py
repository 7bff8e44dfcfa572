"""Rooms: one instrument, its engine, its clients, its recording and its 3D scene.

A ``Room`` owns a ``LinkServer`` on a private loopback port that its engine (a child process,
``EngineProcess``) dials. What arrives from the engine is fanned out at once: a strike is
numbered by the room (``seq`` runs on across engine restarts and replays, so a gap seen by a
client always means a missed strike), serialised once and appended to every client's outbox;
a state frame is offered to every client that wants it (the newest replaces an unsent older
one). Nothing here awaits a client's socket. ``RoomManager`` holds the rooms.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import math
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import profiles

from . import messages as M
from . import wire
from .auth import Authority, Principal
from .engine_process import EngineProcess, EngineSpec
from .fanout import Outbox
from .link_protocol import StateFrame
from .link_server import LinkServer, LinkSink

if TYPE_CHECKING:
    from .recordings import RecordingStore
    from .scene import RoomScene

log = logging.getLogger("carillon.room")

ROOM_ID = r"^[a-z0-9][a-z0-9_-]{0,31}$"
CLOCK_PINGS_S = 1.0
PROFILE_APPLY_TIMEOUT_S = 5.0


@dataclass(eq=False)  # by identity: a set of connections
class Client:
    who: Principal
    outbox: Outbox
    joined: float = field(default_factory=time.monotonic)


class EngineClock:
    """Engine time from the server's monotonic clock, from ping/pong with the engine: the
    offset of the exchange with the shortest round trip among the last few."""

    def __init__(self) -> None:
        self._sent: dict[int, float] = {}
        self._samples: collections.deque[tuple[float, float]] = collections.deque(maxlen=8)
        self._next_id = 0
        self.offset_s: float | None = None
        self.round_trip_s: float | None = None

    def ping(self) -> dict[str, Any]:
        self._next_id += 1
        self._sent[self._next_id] = time.monotonic()
        if len(self._sent) > 16:
            self._sent.pop(next(iter(self._sent)))
        return {"type": "ping", "id": self._next_id}

    def pong(self, msg: dict[str, Any], now: float) -> None:
        sent = self._sent.pop(msg.get("id"), None)  # type: ignore[arg-type]
        t = msg.get("t")
        if sent is None or not isinstance(t, float | int):
            return
        rtt = now - sent
        self._samples.append((rtt, float(t) - (sent + rtt / 2)))
        self.round_trip_s, self.offset_s = min(self._samples)

    def observe_frame(self, engine_t: float, now: float) -> None:
        """Before any pong, a state frame gives a first (slightly late) estimate."""
        if self.offset_s is None:
            self.offset_s = engine_t - now

    def reset(self) -> None:
        self._samples.clear()
        self.offset_s = None

    def now(self) -> float | None:
        return None if self.offset_s is None else time.monotonic() + self.offset_s


def hold_forces(instrument: profiles.Instrument) -> dict[int, float]:
    """Each bell's static force at the baton tip to hold it at full stroke (N): what a page
    scales its presses by. ~40 ms for 55 bells once compiled."""
    from dynamics.analysis import static_curve

    params = profiles.to_params(instrument)
    return {b.bell: float(static_curve(params, i, n_points=2).hold_force_n)
            for i, b in enumerate(instrument.bells)}


def describe(instrument: profiles.Instrument, hold_force_n: dict[int, float]
             ) -> dict[str, Any]:
    """The instrument as pages see it (``welcome`` and ``profile_applied``)."""
    keys = {k["bell"]: k for k in profiles.keyboard(instrument)}
    return {"id": instrument.id, "name": instrument.name, "place": instrument.place,
            "transposition_semitones": instrument.keyboard.transposition_semitones,
            "bells": [{"bell": b.bell, "note": b.note, "midi": b.midi,
                       "key": keys[b.bell]["key"], "key_midi": keys[b.bell]["key_midi"],
                       "sharp": keys[b.bell]["sharp"], "weight_kg": b.weight_kg,
                       "diameter_m": b.diameter_m, "hold_force_n": hold_force_n.get(b.bell)}
                      for b in instrument.bells]}


class Room:
    def __init__(self, room_id: str, instrument: profiles.Instrument, data_dir: Path,
                 outbox_events: int = 4096, recordings: RecordingStore | None = None,
                 scene_factory: Callable[[profiles.Instrument], RoomScene] | None = None,
                 device: str | None = None, device_bells: str = "1,4,28,55",
                 realtime: bool = True, spawn_engine: bool = True,
                 outbox_bytes: int = 2 * 1024 * 1024) -> None:
        self.id = room_id
        self.instance = ""  # the Authority's instance of this name (RoomManager.create)
        self.instrument = instrument
        self.data_dir = data_dir
        self.outbox_events = outbox_events
        self.outbox_bytes = outbox_bytes
        self.recordings = recordings
        self.scene_factory = scene_factory
        self.scene: RoomScene | None = None
        self.clients: set[Client] = set()
        self.hold_force_n: dict[int, float] = {}  # per bell, the force to hold full stroke
        self._keys_of: profiles.Instrument | None = None
        self._key_set: frozenset[int] = frozenset()
        self.events_sent = 0  # to clients that have left, and of those as shared frames
        self.events_sent_raw = 0
        self.seq = 0
        # the texts of the latest strikes, numbered self.seq - len + 1 … self.seq
        self.recent: collections.deque[str] = collections.deque(maxlen=M.RESYNC_KEPT)
        self.latest_state: bytes | None = None
        self.latest_frame_t: float | None = None  # engine time of the latest state frame (s)
        self.health: dict[str, Any] | None = None
        self.clock = EngineClock()
        self.recording: dict[str, Any] | None = None
        self.engine_connected = False
        self.engine_hello: dict[str, Any] | None = None
        self._pending_profile: asyncio.Future[dict[str, Any]] | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._replay: asyncio.Task[None] | None = None
        self.link = LinkServer(secrets.token_urlsafe(24), LinkSink(
            strike=self._on_strike, state=self._on_state, message=self._on_message,
            connected=self._on_connected, disconnected=self._on_disconnected,
            raw_state=self._on_raw_state))
        self.engine_up = asyncio.Event()
        self.engine: EngineProcess | None = None
        self._spawn = spawn_engine
        self._spec_extra = (device, device_bells, realtime)

    # -- life ---------------------------------------------------------------------------------
    @property
    def profile_path(self) -> Path:
        return self.data_dir / "rooms" / f"{self.id}.json"

    async def start(self) -> None:
        self.profile_path.parent.mkdir(parents=True, exist_ok=True)
        await self.link.start()
        self.hold_force_n = await asyncio.to_thread(hold_forces, self.instrument)
        if self.scene_factory is not None:
            self.scene = await asyncio.to_thread(self.scene_factory, self.instrument)
            loop = asyncio.get_running_loop()

            def selected(bell: int) -> None:  # on viser's thread
                loop.call_soon_threadsafe(self.select, bell)

            self.scene.on_select = selected
        if self._spawn:
            await asyncio.to_thread(profiles.save, self.instrument, self.profile_path)
            device, device_bells, realtime = self._spec_extra
            self.engine = EngineProcess(self.id, EngineSpec(
                self.profile_path, self.link.url, self.link.token, device, device_bells,
                realtime))
            self.engine.start()
        self._tasks.append(asyncio.create_task(self._clock_pings(), name=f"clock-{self.id}"))

    async def wait_ready(self, timeout_s: float) -> None:
        """Until the engine is connected over the link (and so answers)."""
        try:
            await asyncio.wait_for(self.engine_up.wait(), timeout_s)
        except TimeoutError:
            raise TimeoutError(f"room {self.id}: the engine did not connect within "
                               f"{timeout_s:g} s") from None

    async def stop(self) -> None:
        if self._replay is not None:
            self._replay.cancel()
        for t in self._tasks:
            t.cancel()
        if self.recording is not None and self.recordings is not None:
            self.stop_recording("shutdown")
        if self.engine is not None:
            await self.engine.stop()
        for c in list(self.clients):
            c.outbox.close()
        await self.link.stop()
        if self.scene is not None:
            await asyncio.to_thread(self.scene.close)

    async def _clock_pings(self) -> None:
        while True:
            if self.engine_connected:
                await self.link.send(self.clock.ping())
            await asyncio.sleep(CLOCK_PINGS_S)  # the clock-sync period

    # -- from the engine ------------------------------------------------------------------------
    def _on_connected(self, hello: dict[str, Any]) -> None:
        self.engine_connected = True
        self.engine_up.set()
        self.engine_hello = {k: v for k, v in hello.items() if k != "token"}
        self.clock.reset()
        self.latest_frame_t = None  # a new engine, a new time base
        self._task(self.link.send(self.clock.ping()))
        self.broadcast({"type": "engine", "connected": True, "sched": hello.get("sched")})

    def _on_disconnected(self) -> None:
        self.engine_connected = False
        self.engine_up.clear()
        self.broadcast({"type": "engine", "connected": False, "sched": None})

    def _on_strike(self, msg: dict[str, Any], now: float) -> None:
        self.publish_strike(msg, "engine")

    def publish_strike(self, engine_msg: dict[str, Any], source: str) -> None:
        self.seq += 1
        out = M.strike(self.id, self.seq, engine_msg, time.monotonic(), source)
        text = M.dumps(out)
        frame = wire.text_frame(text)  # framed once, the same bytes for every client
        self.recent.append(text)
        for c in self.clients:
            c.outbox.event(text, frame)
        if self.recording is not None and self.recordings is not None and source == "engine":
            self.recordings.add_strike(self.recording["id"], out)
        if self.scene is not None:
            self.scene.strike(int(out["bell"]), float(out["velocity_m_s"]))

    def _on_raw_state(self, raw: bytes, now: float) -> None:
        self.latest_state = raw
        for c in self.clients:
            c.outbox.state(raw)

    def _on_state(self, frame: StateFrame, now: float) -> None:
        self.clock.observe_frame(frame.time_s, now)
        self.latest_frame_t = frame.time_s
        if self.scene is not None:
            self.scene.update(frame)
        if self.recording is not None and self.recordings is not None:
            self.recordings.add_state(self.recording["id"], frame)

    def _on_message(self, msg: dict[str, Any], now: float) -> None:
        kind = msg["type"]
        if kind == "pong":
            self.clock.pong(msg, now)
        elif kind == "health":
            self.health = msg
            loop = msg.get("loop")
            if self.engine_hello is not None and isinstance(loop, dict) and isinstance(
                    loop.get("sched"), str):  # the loop's own word: its hello may precede it
                self.engine_hello["sched"] = loop["sched"]
            self.broadcast(msg, roles=("performer", "teacher"))
        elif kind in ("fault", "cue"):
            self.broadcast(msg, roles=("performer", "teacher") if kind == "fault" else None)
            t = msg.get("t")
            if (kind == "cue" and self.recording is not None and self.recordings is not None
                    and isinstance(t, (int, float)) and math.isfinite(t)):
                self.recordings.add_input(self.recording["id"], t, "beat", msg)
        elif kind in ("profile_applied", "error"):
            if kind == "error":
                self.broadcast(M.error(f"engine: {msg.get('message')}", msg.get("command")),
                               roles=("performer", "teacher", "editor"))
            fut = self._pending_profile
            if fut is not None and not fut.done() and (
                    kind == "profile_applied" or msg.get("command") == "profile"):
                fut.set_result(msg)
            if kind == "profile_applied":
                self.broadcast(msg)

    def broadcast(self, msg: dict[str, Any], roles: tuple[str, ...] | None = None) -> None:
        text = M.dumps(msg)
        for c in self.clients:
            if roles is None or c.who.role in roles:
                c.outbox.event(text)

    def select(self, bell: int) -> None:
        """A bell clicked in the 3D view: every page of the room selects it."""
        self.broadcast(M.select(bell, self.clock.now()))

    # -- clients --------------------------------------------------------------------------------
    def join(self, who: Principal, outbox: Outbox) -> Client:
        """Add a client: its welcome first, then the current state (a late joiner sees the
        batons where they are at once)."""
        client = Client(who, outbox)
        outbox.event(M.dumps(M.welcome(
            who.role, self.id, self.describe(), self.seq, self.engine_status(),
            self.recording, outbox.wants_state, self.limits())))
        if self.latest_state is not None:
            outbox.state(self.latest_state)
        self.clients.add(client)
        return client

    def leave(self, client: Client) -> None:
        self.clients.discard(client)
        client.outbox.close()
        self.events_sent += client.outbox.sent_events
        self.events_sent_raw += client.outbox.sent_raw

    def limits(self) -> dict[str, Any]:
        return {"max_message_bytes": M.MAX_MESSAGE_BYTES, "outbox_events": self.outbox_events,
                "outbox_bytes": self.outbox_bytes, "resync_kept": M.RESYNC_KEPT,
                "resync_page": M.RESYNC_PAGE}

    def describe(self) -> dict[str, Any]:
        return describe(self.instrument, self.hold_force_n)

    def _keys(self) -> frozenset[int]:
        """The clavier's written keys (kept per instrument: a performer sends many notes)."""
        if self._keys_of is not self.instrument:
            self._keys_of = self.instrument
            self._key_set = frozenset(k["key_midi"] for k in profiles.keyboard(self.instrument))
        return self._key_set

    def engine_status(self) -> dict[str, Any]:
        return {"connected": self.engine_connected, "t": self.clock.now(),
                "sched": (self.engine_hello or {}).get("sched"),
                "pid": self.engine.pid if self.engine else None,
                "starts": self.engine.starts if self.engine else 0}

    def resync(self, from_seq: int) -> tuple[str, int]:
        """One page of the strikes from ``from_seq`` still held, as a ``strikes`` message
        (its text, and how many strikes it holds): at most ``M.RESYNC_PAGE`` strikes, made of
        the texts the fan-out sent (nothing is encoded again), continued from ``next_seq``."""
        first = self.seq - len(self.recent) + 1
        start = max(from_seq, first)
        stop = min(start + M.RESYNC_PAGE, self.seq + 1)
        texts = list(itertools.islice(self.recent, start - first, stop - first)) \
            if start <= self.seq else []
        next_seq = stop if stop <= self.seq else None
        return M.strikes_page(from_seq, first, next_seq, self.seq, texts), len(texts)

    async def command(self, who: Principal, msg: Any) -> dict[str, Any] | None:
        """A validated client message; returns a reply for the sender, if any."""
        kind = msg.type
        if kind == "ping":
            return M.pong(msg.id, msg.client_t, time.monotonic(), self.clock.now())
        if kind == "recording":
            if msg.action == "start":
                return self.start_recording(who.role, msg.title)
            return self.stop_recording(who.role)
        if kind in ("force", "stroke") and all(b.bell != msg.bell
                                               for b in self.instrument.bells):
            return M.error(f"{kind}: there is no bell {msg.bell} in {self.instrument.id}", kind)
        if kind == "note" and msg.key not in self._keys():
            return M.error(f"note: key {msg.key} is not on the clavier of "
                           f"{self.instrument.id}", kind)
        engine_msg = msg.model_dump()
        if not self.engine_connected:
            return M.error(f"{kind}: the engine is not connected (it is starting)", kind)
        await self.link.send(engine_msg)
        if kind == "cue":
            self.broadcast({"type": "cue", "kind": msg.kind, "bpm": msg.bpm,
                            "t": self.clock.now(), "by": who.role, "announce": True},
                           roles=("performer", "teacher"))
        if self.recording is not None and self.recordings is not None:
            self.recordings.add_input(self.recording["id"], self.clock.now() or 0.0, kind,
                                      engine_msg)
        return None

    # -- recording --------------------------------------------------------------------------------
    def start_recording(self, by: str, title: str | None = None) -> dict[str, Any] | None:
        if self.recordings is None:
            return M.error("recording: this server keeps no recordings", "recording")
        if self.recording is not None:
            return M.error(f"recording: number {self.recording['id']} is already running",
                           "recording")
        rec_id = self.recordings.start(self.id, self.instrument.id,
                                       profiles.store.to_document(self.instrument), by,
                                       self.recording_start_t(), title)
        self.recording = {"id": rec_id, "by": by, "title": title, "state": "recording"}
        self.broadcast({"type": "recording", **self.recording})
        return None

    def recording_start_t(self) -> float:
        """Engine time (s) a recording started now begins at: that of the latest state frame
        the room has received, so that the frames arriving from now on lie after it (a strike
        goes out before the frame of its tick). The clock's estimate of the engine's present
        runs ahead of the frames by the link's lag, which under load would leave the first
        frames and strikes before the recording's start. That estimate when no frame has
        come."""
        now = self.clock.now()
        if self.latest_frame_t is None:
            return now or 0.0
        return self.latest_frame_t if now is None else min(now, self.latest_frame_t)

    def stop_recording(self, by: str) -> dict[str, Any] | None:
        if self.recording is None or self.recordings is None:
            return M.error("recording: none is running", "recording")
        rec, self.recording = self.recording, None
        self.recordings.stop(rec["id"])
        self.broadcast({"type": "recording", **rec, "state": "stopped", "stopped_by": by})
        return None

    def replay(self, strikes: list[dict[str, Any]]) -> None:
        """Play recorded strikes to this room's clients at their recorded rhythm."""
        if self._replay is not None:
            self._replay.cancel()
        self._replay = asyncio.create_task(self._play(strikes), name=f"replay-{self.id}")

    async def _play(self, strikes: list[dict[str, Any]]) -> None:
        if not strikes:
            return
        start = time.monotonic()
        t0 = strikes[0]["t"]
        now_engine = self.clock.now() or 0.0
        for s in strikes:
            delay = start + (s["t"] - t0) - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)  # the recorded rhythm
            self.publish_strike({**s, "t": now_engine + (s["t"] - t0) + 0.1}, "replay")

    # -- profiles ----------------------------------------------------------------------------------
    async def apply_profile(self, instrument: profiles.Instrument) -> dict[str, Any]:
        """Give the running engine a new profile. The same bells: applied live, no restart;
        other bells (another instrument): the engine is restarted on it."""
        same_bells = [b.bell for b in instrument.bells] == [b.bell for b in
                                                             self.instrument.bells]
        await asyncio.to_thread(profiles.save, instrument, self.profile_path)
        if same_bells and self.engine_connected:
            loop = asyncio.get_running_loop()
            self._pending_profile = loop.create_future()
            await self.link.send({"type": "profile",
                                  "profile": profiles.store.to_document(instrument)})
            try:
                reply = await asyncio.wait_for(self._pending_profile,
                                               PROFILE_APPLY_TIMEOUT_S)
            finally:
                self._pending_profile = None
            if reply["type"] == "error":
                raise ValueError(f"the engine refused the profile: {reply.get('message')}")
            how = "live"
        elif self.engine is not None:
            await self.engine.restart()
            how = "restarted"
        else:
            how = "stored"
        self.instrument = instrument
        self.hold_force_n = await asyncio.to_thread(hold_forces, instrument)
        if self.scene is not None:
            await asyncio.to_thread(self.scene.set_instrument, instrument)
        self.broadcast({"type": "profile_applied", "t": self.clock.now(),
                        "profile": instrument.id, "how": how,
                        "instrument": self.describe()})
        return {"room": self.id, "profile": instrument.id, "how": how}

    def _task(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.append(task)
        task.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)

    def summary(self) -> dict[str, Any]:
        return {"id": self.id, "profile": self.instrument.id, "clients": len(self.clients),
                "roles": dict(collections.Counter(c.who.role for c in self.clients)),
                "strikes": self.seq, "engine": self.engine_status(),
                "events_sent": self.events_sent + sum(c.outbox.sent_events for c in self.clients),
                "events_sent_shared": self.events_sent_raw + sum(c.outbox.sent_raw
                                                                 for c in self.clients),
                "recording": self.recording}


class RoomManager:
    """The server's rooms by id. Each room opened is a new instance of its name in the
    ``Authority`` (its invites name it), closed again when the room is deleted."""

    def __init__(self, make_room: Callable[[str, profiles.Instrument], Room],
                 authority: Authority | None = None) -> None:
        self._make = make_room
        self._authority = authority
        self.rooms: dict[str, Room] = {}

    def get(self, room_id: str) -> Room | None:
        return self.rooms.get(room_id)

    async def create(self, room_id: str, instrument: profiles.Instrument,
                     first: bool = False) -> Room:
        """Open a room; ``first``: with the instance derived from the secret (the default
        room, whose invites outlive a restart)."""
        if room_id in self.rooms:
            raise ValueError(f"room {room_id!r} exists already")
        room = self._make(room_id, instrument)
        if self._authority is not None:
            room.instance = self._authority.open_room(room_id, first)
        self.rooms[room_id] = room
        try:
            await room.start()
        except Exception:
            self._forget(room_id)
            with contextlib.suppress(Exception):
                await room.stop()
            raise
        return room

    def _forget(self, room_id: str) -> None:
        del self.rooms[room_id]
        if self._authority is not None:
            self._authority.close_room(room_id)

    async def delete(self, room_id: str) -> None:
        room = self.rooms[room_id]
        self._forget(room_id)
        await room.stop()

    async def apply_profile(self, room_id: str, instrument: profiles.Instrument
                            ) -> dict[str, Any]:
        room = self.rooms.get(room_id)
        if room is None:
            raise KeyError(f"there is no room {room_id!r}")
        return await room.apply_profile(instrument)

    async def stop(self) -> None:
        for room_id in list(self.rooms):
            await self.delete(room_id)
