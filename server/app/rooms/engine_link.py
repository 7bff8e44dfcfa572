"""A room's engine: the child process (``EngineProcess``), the ``LinkServer`` on a private
loopback port it dials, and the engine's clock as the server estimates it."""

from __future__ import annotations

import asyncio
import collections
import secrets
import time
from pathlib import Path
from typing import Any

from server.app.engine_process import EngineProcess, EngineSpec
from server.app.link_server import LinkServer, LinkSink
from server.link import protocol as link

CLOCK_PINGS_S = 1.0


class EngineClock:
    """Engine time from the server's monotonic clock, from ping/pong with the engine: the
    offset of the exchange with the shortest round trip among the last few."""

    def __init__(self) -> None:
        self._sent: dict[int, float] = {}
        self._samples: collections.deque[tuple[float, float]] = collections.deque(maxlen=8)
        self._next_id = 0
        self.offset_s: float | None = None
        self.round_trip_s: float | None = None

    def ping(self) -> link.Ping:
        self._next_id += 1
        self._sent[self._next_id] = time.monotonic()
        if len(self._sent) > 16:
            self._sent.pop(next(iter(self._sent)))
        return link.Ping(id=self._next_id)

    def pong(self, msg: link.Pong, now: float) -> None:
        msg_id, t = msg.get("id"), msg.get("t")
        sent = self._sent.pop(msg_id, None) if isinstance(msg_id, int) else None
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


class EngineLink:
    """The engine of one room, seen from the server: whether it is connected (``up``), its
    hello and latest health, the engine time of the latest state frame, and the clock. What
    arrives goes to ``sink`` (the room); the room tells this link of connections, frames,
    pongs and health reports through the ``on_*`` methods. ``spawn``: start the engine as a
    child process (else one is expected to dial ``link.url`` on its own, or none at all)."""

    def __init__(
        self,
        room_id: str,
        sink: LinkSink,
        spawn: bool = True,
        device: str | None = None,
        device_bells: str = "1,4,28,55",
        realtime: bool = True,
    ) -> None:
        self.room_id = room_id
        self.link = LinkServer(secrets.token_urlsafe(24), sink)
        self.clock = EngineClock()
        self.up = asyncio.Event()
        self.connected = False
        self.hello: dict[str, Any] | None = None
        self.health: link.Health | None = None
        self.latest_frame_t: float | None = None  # engine time of the latest state frame (s)
        self.process: EngineProcess | None = None
        self.spawns = spawn
        self._spec_extra = (device, device_bells, realtime)
        self._tasks: list[asyncio.Task[Any]] = []

    # -- life ---------------------------------------------------------------------------------
    async def listen(self) -> None:
        await self.link.start()

    def start(self, profile_path: Path) -> None:
        """Start the engine child process on ``profile_path`` (if this link spawns one), and
        the clock's pings."""
        if self.spawns:
            device, device_bells, realtime = self._spec_extra
            self.process = EngineProcess(
                self.room_id,
                EngineSpec(
                    profile_path, self.link.url, self.link.token, device, device_bells, realtime
                ),
            )
            self.process.start()
        self._tasks.append(asyncio.create_task(self._clock_pings(), name=f"clock-{self.room_id}"))

    async def wait_spawned(self) -> None:
        """Until the engine's process exists (at once if this link spawns none)."""
        if self.process is not None:
            await self.process.spawned.wait()

    async def wait_ready(self, timeout_s: float) -> None:
        """Until the engine is connected over the link (and so answers)."""
        try:
            await asyncio.wait_for(self.up.wait(), timeout_s)
        except TimeoutError:
            raise TimeoutError(
                f"room {self.room_id}: the engine did not connect within {timeout_s:g} s"
            ) from None

    async def restart(self) -> None:
        assert self.process is not None
        await self.process.restart()

    async def stop(self) -> None:
        """The pings, then the engine child process."""
        for t in self._tasks:
            t.cancel()
        self._tasks.clear()
        if self.process is not None:
            await self.process.stop()

    async def close(self) -> None:
        await self.link.stop()

    async def send(self, msg: link.Message) -> None:
        await self.link.send(msg)

    async def _clock_pings(self) -> None:
        while True:
            if self.connected:
                await self.link.send(self.clock.ping())
            await asyncio.sleep(CLOCK_PINGS_S)  # the clock-sync period

    def _task(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.append(task)
        task.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)

    # -- from the engine ------------------------------------------------------------------------
    def on_connected(self, hello: link.Hello) -> None:
        self.connected = True
        self.up.set()
        self.hello = {k: v for k, v in hello.items() if k != "token"}
        self.clock.reset()
        self.latest_frame_t = None  # a new engine, a new time base
        self._task(self.link.send(self.clock.ping()))

    def on_disconnected(self) -> None:
        self.connected = False
        self.up.clear()

    def on_frame(self, engine_t: float, now: float) -> None:
        self.clock.observe_frame(engine_t, now)
        self.latest_frame_t = engine_t

    def on_health(self, msg: link.Health) -> None:
        self.health = msg
        loop = msg.get("loop")
        if (
            self.hello is not None and isinstance(loop, dict) and isinstance(loop.get("sched"), str)
        ):  # the loop's own word: its hello may precede it
            self.hello["sched"] = loop["sched"]

    def status(self) -> dict[str, Any]:
        return {
            "connected": self.connected,
            "t": self.clock.now(),
            "sched": (self.hello or {}).get("sched"),
            "pid": self.process.pid if self.process else None,
            "starts": self.process.starts if self.process else 0,
        }
