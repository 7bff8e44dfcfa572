"""``RoomShare``: one room of a cluster of server processes, as this process takes part in it.

Every process has the room and its own clients. The owner (the holder of the room's lease)
runs the engine: it numbers each strike, adds it to the room's stream through a script that
first checks it still holds the lease (a process that lost the room while stalled numbers
nothing more), publishes state frames and the room's broadcasts, and plays the commands other
processes' players send. Every process, the owner too, reads the stream and delivers each
strike to its own clients, framed once, and keeps its resync ring as the stream is, so a
``resync`` answers the same everywhere. A process that does not own the room tries to take the
lease every third of its time; one that took it continues the numbering from the stream's last
strike and starts the engine from the room's profile; one that finds it lost stops its engine.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from typing import Any

import redis.asyncio as aioredis
from redis.exceptions import RedisError

from server.app import messages as M
from server.app.auth import Principal
from server.app.cluster import entries
from server.app.cluster.keys import RoomKeys
from server.app.cluster.lease import Lease
from server.app.rooms import Room

ENGINE_CHANGED = '{"type":"engine",'  # (M.EngineChanged as M.dumps writes it)
log = logging.getLogger("carillon.cluster")

# the stream's length, about (MAXLEN ~): a strike and its end are two entries, and a process
# starting late seeds its resync ring from the tail
STREAM_KEPT = 2 * M.RESYNC_KEPT + 1000
READ_BLOCK_MS = 1000
READ_COUNT = 512
STOP_TIMEOUT_S = 2.0

PUBLISH = """
if redis.call('get', KEYS[1]) ~= ARGV[1] then
  return -1
end
local n = 0
for i = 3, #ARGV, 4 do
  if ARGV[i] == 'end' then
    redis.call('xadd', KEYS[2], 'MAXLEN', '~', ARGV[2], '*',
      'kind', ARGV[i], 'seq', ARGV[i + 1], 'text', ARGV[i + 2], 'whole', ARGV[i + 3])
  else
    redis.call('xadd', KEYS[2], 'MAXLEN', '~', ARGV[2], '*',
      'kind', ARGV[i], 'seq', ARGV[i + 1], 'text', ARGV[i + 2])
  end
  n = n + 1
end
return n
"""


class RoomShare:
    """The room ``room`` in the cluster, for the process ``me`` (``Cluster.attach``)."""

    def __init__(self, client: aioredis.Redis, room: Room, me: str, lease_s: float) -> None:
        self.client = client
        self.room = room
        self.me = me
        self.keys = RoomKeys(room.id)
        self.lease_s = lease_s
        self.period_s = lease_s / 3
        self.lease = Lease(client, self.keys.owner, me, max(1, round(lease_s * 1000)))
        self._publish = client.register_script(PUBLISH)
        self.owning = False
        self._stopping = False
        self._renewed = 0.0  # monotonic time of the latest renewal
        self._last_id = b"0-0"  # the latest stream entry read
        self._remote: dict[str, Any] = {"connected": False, "t": None, "sched": None}
        # what the owner has yet to send: stream entries and events in order, the newest state
        self._entries: list[entries.Entry] = []
        self._events: list[bytes] = []
        self._state: bytes | None = None
        self._pending = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._owner_tasks: list[asyncio.Task[None]] = []

    # -- life ---------------------------------------------------------------------------------
    async def start(self) -> None:
        """Seed the resync ring from the stream's tail, make a first attempt at the lease (the
        first process up owns the room before it serves), then keep at it, read the stream and
        listen to the room's channels."""
        await self._seed()
        self.room.elsewhere = self
        await self._tick()
        for name, coro in (
            ("lease", self._keep()),
            ("strikes", self._read_strikes()),
            ("channels", self._listen()),
        ):
            self._tasks.append(asyncio.create_task(coro, name=f"{name}-{self.room.id}"))

    async def stop(self) -> None:
        """A clean stop: what is still to publish goes, the lease is released at once (the
        next process takes the room without waiting for it to expire), the tasks end."""
        self._stopping = True
        for task in self._tasks:
            task.cancel()
        if self.owning:
            with contextlib.suppress(RedisError, OSError):
                await asyncio.wait_for(self._flush(), STOP_TIMEOUT_S)
                await asyncio.wait_for(self.lease.release(), STOP_TIMEOUT_S)
        self._stop_owning()
        tasks = [*self._tasks, *self._owner_tasks]
        for task in tasks:
            task.cancel()
        if tasks:  # (a Redis call cancelled may end as a connection error: the loops see
            # ``_stopping`` and end; none is waited for longer than this)
            await asyncio.wait(tasks, timeout=STOP_TIMEOUT_S)
        self._tasks.clear()
        self._owner_tasks.clear()

    # -- the lease ------------------------------------------------------------------------------
    async def _keep(self) -> None:
        while not self._stopping:
            await asyncio.sleep(self.period_s)  # the lease's rhythm: a third of its time
            await self._tick()

    async def _tick(self) -> None:
        try:
            if self.owning:
                if await self.lease.renew():
                    self._renewed = time.monotonic()
                    await self._put_status()
                else:
                    log.warning("room %s: another process owns it now", self.room.id)
                    await self._step_down()
            elif await self.lease.take():
                self._renewed = time.monotonic()
                await self._take_over()
            else:
                await self._get_status()
        except (RedisError, OSError) as e:
            log.warning("room %s: Redis: %s", self.room.id, e)
            if self.owning and time.monotonic() - self._renewed > self.lease_s:
                await self._step_down()  # the lease has run out: another may own the room

    async def _take_over(self) -> None:
        """Own the room: number on from the stream's last strike, drop commands sent to an
        owner that is gone (a late note is worse than none), start the engine."""
        room = self.room
        newest: Any = await self.client.xrevrange(self.keys.strikes, count=2)
        last = max((entries.Entry.read(fields).seq for _id, fields in newest), default=0)
        room.fanout.numbered = max(room.fanout.numbered, room.fanout.seq, last)
        await self.client.delete(self.keys.input)
        self.owning = True
        room.elsewhere = None
        room.owner = self.me
        room.fanout.relay = self
        log.info("room %s: owned by this process (%s) from seq %d", room.id, self.me, last)
        self._owner_tasks = [
            asyncio.create_task(self._send(), name=f"publish-{room.id}"),
            asyncio.create_task(self._commands(), name=f"commands-{room.id}"),
        ]
        if room.engine_link.spawns:
            room.start_engine()
        await self._put_status()

    def _stop_owning(self) -> None:
        self.owning = False
        self.room.fanout.relay = None
        self.room.elsewhere = self
        self.room.owner = None
        self._entries.clear()
        self._events.clear()
        self._state = None
        for task in self._owner_tasks:
            task.cancel()

    async def _step_down(self) -> None:
        self._stop_owning()
        await self.room.stop_engine()

    # -- the engine's account, for the other processes ---------------------------------------
    async def _put_status(self) -> None:
        status = self.room.engine_status()
        await self.client.set(self.keys.engine, json.dumps(status), px=self.lease.ms * 2)

    async def _get_status(self) -> None:
        raw = await self.client.get(self.keys.engine)
        self._remote = (
            json.loads(raw) if raw is not None else {"connected": False, "t": None, "sched": None}
        )

    def engine_status(self) -> dict[str, Any]:
        return dict(self._remote)

    def _engine_changed(self, msg: dict[str, Any]) -> None:
        """The owner's engine came or went: this process's welcomes say so from now on (its
        account is otherwise read again only every lease/3, and a client welcomed between
        the two would be told of an engine gone that is there, and never told again)."""
        self._remote = {**self._remote, "connected": bool(msg["connected"]), "sched": msg["sched"]}

    async def engine_connected(self) -> bool:
        """Whether the owner's engine is connected (asked again if it was not, last seen)."""
        if not self._remote.get("connected"):
            with contextlib.suppress(RedisError, OSError):
                await self._get_status()
        return bool(self._remote.get("connected"))

    async def command(self, role: str, text: str) -> None:
        """A player's command for the owner's engine."""
        async with self.client.pipeline(transaction=False) as pipe:
            pipe.rpush(self.keys.input, entries.command(role, text))
            pipe.pexpire(self.keys.input, self.lease.ms * 3)
            await pipe.execute()

    async def _commands(self) -> None:
        """The owner plays what other processes' players sent, as its own clients'."""
        room = self.room
        while self.owning and not self._stopping:
            try:
                item: Any = await self.client.blpop([self.keys.input], timeout=self.period_s)
            except (RedisError, OSError) as e:
                log.warning("room %s: Redis: %s", room.id, e)
                await asyncio.sleep(self.period_s)
                continue
            if item is None:
                continue
            role, text = entries.read_command(item[1])
            try:
                msg = M.parse(text, role)
                who = Principal(role, room.id, "cluster", math.inf, room.instance)
                reply = await room.command(who, msg)
            except Exception:
                log.exception("room %s: a command from another process failed", room.id)
                continue
            if reply is not None:
                log.info("room %s: a command from another process: %s", room.id, reply)

    # -- the owner's relay (``Clients.relay``) --------------------------------------------------
    def strike(self, seq: int, text: str) -> None:
        self._entries.append(entries.Entry("strike", seq, text))
        self._pending.set()

    def strike_end(self, seq: int, text: str, whole: str) -> None:
        self._entries.append(entries.Entry("end", seq, text, whole))
        self._pending.set()

    def state(self, raw: bytes) -> None:
        self._state = raw
        self._pending.set()

    def event(self, text: str, roles: tuple[str, ...] | None) -> None:
        self._events.append(entries.event(text, roles))
        self._pending.set()

    async def _send(self) -> None:
        while self.owning and not self._stopping:
            await self._pending.wait()
            self._pending.clear()
            try:
                await self._flush()
            except (RedisError, OSError) as e:
                log.warning("room %s: Redis: %s", self.room.id, e)

    async def _flush(self) -> None:
        """Everything queued, in one round trip: the strikes through the fenced script (none
        added if this process no longer holds the lease), the events, the newest state."""
        batch, self._entries = self._entries, []
        events, self._events = self._events, []
        state, self._state = self._state, None
        async with self.client.pipeline(transaction=False) as pipe:
            if batch:
                args: list[str | int] = [self.me, STREAM_KEPT]
                for entry in batch:
                    args += entry.args()
                await self._publish(
                    keys=[self.keys.owner, self.keys.strikes], args=args, client=pipe
                )
            for data in events:
                pipe.publish(self.keys.events, data)
            if events:  # an engine connected or gone, told to the others' welcomes
                pipe.set(
                    self.keys.engine, json.dumps(self.room.engine_status()), px=self.lease.ms * 2
                )
            if state is not None:
                pipe.publish(self.keys.state, state)
            results = await pipe.execute()
        if batch and results and results[0] == -1:
            log.warning(
                "room %s: lost its lease: %d strikes not published", self.room.id, len(batch)
            )
            self._renewed = 0.0
            if self.owning:  # (from the task that sends, which stepping down cancels)
                self._tasks.append(asyncio.create_task(self._step_down(), name="step-down"))

    # -- every process: the stream and the channels ----------------------------------------------
    async def _seed(self) -> None:
        """The resync ring from the stream's tail (a process starting late answers ``resync``
        as the others do), and where to read on from."""
        tail: Any = await self.client.xrevrange(self.keys.strikes, count=STREAM_KEPT)
        for entry_id, fields in reversed(tail):
            self._deliver(entries.Entry.read(fields))
            self._last_id = entry_id
        self.room.fanout.numbered = max(self.room.fanout.numbered, self.room.fanout.seq)

    def _deliver(self, entry: entries.Entry) -> None:
        if entry.kind == "strike":
            self.room.fanout.deliver_strike(entry.seq, entry.text)
        elif entry.kind == "end":
            self.room.fanout.deliver_end(entry.seq, entry.text, entry.whole)

    async def _read_strikes(self) -> None:
        while not self._stopping:
            try:
                got: Any = await self.client.xread(
                    {self.keys.strikes: self._last_id}, count=READ_COUNT, block=READ_BLOCK_MS
                )
            except (RedisError, OSError) as e:
                log.warning("room %s: Redis: %s", self.room.id, e)
                await asyncio.sleep(self.period_s)
                continue
            for _stream, items in got or ():
                for entry_id, fields in items:
                    self._last_id = entry_id
                    self._deliver(entries.Entry.read(fields))

    async def _listen(self) -> None:
        """State frames and broadcasts of the owner, to this process's clients (the owner's
        own have them already)."""
        fanout = self.room.fanout
        while not self._stopping:
            try:
                async with self.client.pubsub() as channels:
                    await channels.subscribe(self.keys.state, self.keys.events)
                    while not self._stopping:
                        msg: Any = await channels.get_message(
                            ignore_subscribe_messages=True, timeout=READ_BLOCK_MS / 1000
                        )
                        if msg is None or self.owning:
                            continue
                        if msg["channel"] == self.keys.state.encode():
                            fanout.state(msg["data"])
                        else:
                            text, roles = entries.read_event(msg["data"])
                            if text.startswith(ENGINE_CHANGED):
                                self._engine_changed(json.loads(text))
                            fanout.send_event(text, roles)
            except (RedisError, OSError) as e:
                log.warning("room %s: Redis: %s", self.room.id, e)
                await asyncio.sleep(self.period_s)
