"""``RoomShare``: one room of a cluster of server processes, as this process takes part in it.

Every process has the room and its own clients. The owner (the holder of the room's lease)
runs the engine: it numbers each strike and delivers it to its own clients at once, as one
process does, then adds it to the room's stream through a script that first checks it still
holds the lease and that nobody numbered past it (a process that lost the room while stalled
or cut off numbers nothing more into it); it publishes state frames and the room's broadcasts
and plays the commands other processes' players send. Every other process reads the stream
and delivers each strike to its own clients, framed once, and keeps its resync ring as the
stream is, so a ``resync`` answers the same everywhere. A process that does not own the room
tries to take the lease every third of its time; one that took it continues the numbering
from the stream's last strike and starts the engine from the room's profile; one that finds
it lost stops its engine.

Redis lost while running: every process keeps its own clients going (the owner numbers and
delivers as long as its lease could still be valid, and keeps what it numbered to add to the
stream when Redis is back), says so in each ``health`` to its players (``redis``), logs once
per outage, retries with a backoff (0.1 s doubling to 5 s) and catches up from the stream
where it was. Strikes the owner delivered that the stream then refused (another process owns
the room and numbers them) are retracted: its clients are closed with 4410 and resync.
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
from server.app.cluster.recording import SharedRecording
from server.app.rooms import Room
from server.app.rooms.room import PLAYERS

ENGINE_CHANGED = '{"type":"engine",'  # (M.EngineChanged as M.dumps writes it)
log = logging.getLogger("carillon.cluster")

# the stream's length, about (MAXLEN ~): a strike and its end are two entries, and a process
# starting late seeds its resync ring from the tail
STREAM_KEPT = 2 * M.RESYNC_KEPT + 1000
READ_BLOCK_MS = 1000
READ_COUNT = 512
STOP_TIMEOUT_S = 2.0
BACKOFF_FIRST_S = 0.1  # a loop's wait after a Redis error, doubled at each until
BACKOFF_MAX_S = 5.0
BATCH = 512  # stream entries added in one round trip at most
REREAD = 4096  # stream entries read again at most after a retraction
HEALTH = '{"type":"health",'
RECORDING_KEPT = 20  # leases a running recording is kept in Redis without an owner renewing it

# the fenced add: nothing if another process holds the lease (-1), or if the batch's first
# strike has a number given already (-2: another owner numbered past it meanwhile); a lease
# that is nobody's (a Redis restarted empty) is taken again; the highest number added is kept
# (KEYS[3]); returns {status, that number}
PUBLISH = """
local holder = redis.call('get', KEYS[1])
if holder == false then
  redis.call('set', KEYS[1], ARGV[1], 'PX', ARGV[3])
elseif holder ~= ARGV[1] then
  return {-1, 0}
end
local top = tonumber(redis.call('get', KEYS[3]) or '0')
for i = 4, #ARGV, 4 do
  if ARGV[i] == 'strike' then
    if tonumber(ARGV[i + 1]) <= top then
      return {-2, top}
    end
    break
  end
end
local n = 0
for i = 4, #ARGV, 4 do
  if ARGV[i] == 'end' then
    redis.call('xadd', KEYS[2], 'MAXLEN', '~', ARGV[2], '*', 'kind', ARGV[i],
      'seq', ARGV[i + 1], 'text', ARGV[i + 2], 'whole', ARGV[i + 3], 'by', ARGV[1])
  else
    redis.call('xadd', KEYS[2], 'MAXLEN', '~', ARGV[2], '*', 'kind', ARGV[i],
      'seq', ARGV[i + 1], 'text', ARGV[i + 2], 'by', ARGV[1])
    top = tonumber(ARGV[i + 1])
  end
  n = n + 1
end
redis.call('set', KEYS[3], top)
return {n, top}
"""


class Backoff:
    """A loop's wait after each Redis error: 0.1 s, doubled each time, at most 5 s."""

    def __init__(self) -> None:
        self.delay_s = BACKOFF_FIRST_S

    async def wait(self) -> None:
        await asyncio.sleep(self.delay_s)
        self.delay_s = min(self.delay_s * 2, BACKOFF_MAX_S)

    def reset(self) -> None:
        self.delay_s = BACKOFF_FIRST_S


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
        self.recording = SharedRecording(room, self.keys.recording)
        self.owning = False
        self._stopping = False
        # the lease is surely this process's until then (monotonic: the latest renewal's
        # request sent, plus the lease): it numbers strikes only before it
        self._valid_until = 0.0
        self._hold_off_until = 0.0  # a process back from an outage lets the owner come back
        self._last_id = b"0-0"  # the latest stream entry read
        self._remote: dict[str, Any] = {"connected": False, "t": None, "sched": None}
        self._last_health: dict[str, Any] | None = None  # the owner's, as relayed here
        # this process's link to Redis, as ``health`` tells it
        self.redis_connected = True
        self.redis_since = time.time()
        self.redis_lost_count = 0
        self.retracted = 0  # strikes delivered here, then refused by the stream
        # what the owner has yet to add to the stream, in order (delivered here already: kept
        # through an outage, and while it could be added still), the events, the newest state
        self._queue: list[entries.Entry] = []
        self._queue_gen = 0  # changed by a retraction (a flush in flight adds to nothing)
        self._reread_from: int | None = None  # after a retraction: deliver the stream from it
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
        self.room.redis_status = self.redis_status
        self.room.recorder.shared = self.recording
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
            with contextlib.suppress(RedisError, OSError, TimeoutError):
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

    # -- this process's link to Redis ---------------------------------------------------------
    def redis_status(self) -> dict[str, Any]:
        """``health.redis``: ``connected``, ``since`` (wall-clock time of the latest change, or
        of the start), ``lost_count`` (outages so far)."""
        return {
            "connected": self.redis_connected,
            "since": self.redis_since,
            "lost_count": self.redis_lost_count,
        }

    def _trouble(self, e: BaseException) -> None:
        """A Redis call failed: the first since it answered starts an outage (logged once,
        told to this process's players)."""
        if not self.redis_connected:
            return
        self.redis_connected = False
        self.redis_since = time.time()
        self.redis_lost_count += 1
        log.warning(
            "room %s: Redis lost (%s): this process keeps its own clients going and retries",
            self.room.id,
            e or type(e).__name__,
        )
        self._tell_health()

    async def _failed(self, e: BaseException, backoff: Backoff) -> None:
        """A loop's Redis call failed: told (``_trouble``), then the loop's next wait."""
        self._trouble(e)
        await backoff.wait()

    def _answered(self, backoff: Backoff) -> None:
        """A loop's Redis call answered: its waits start short again (``_fine``)."""
        backoff.reset()
        self._fine()

    def _fine(self) -> None:
        """A Redis call answered: an outage, if one was on, is over (logged, told)."""
        if self.redis_connected:
            return
        lasted = time.time() - self.redis_since
        self.redis_connected = True
        self.redis_since = time.time()
        self._hold_off_until = time.monotonic() + self.lease_s
        log.warning("room %s: Redis back after %.1f s", self.room.id, lasted)
        self._tell_health()
        self._pending.set()  # what the owner numbered meanwhile goes now

    def _tell_health(self) -> None:
        """The latest health again to this process's players, with the link as it is now."""
        health: Any = self.room.engine_link.health if self.owning else self._last_health
        if health is not None:
            self.room.fanout.send_event(M.dumps(self.room.with_redis(health)), PLAYERS)

    # -- the lease ------------------------------------------------------------------------------
    async def _keep(self) -> None:
        while not self._stopping:
            await asyncio.sleep(self.period_s)  # the lease's rhythm: a third of its time
            await self._tick()

    def numbering(self) -> bool:
        """``Relay.numbering``: only while the lease could not have run out (it cannot know
        better while Redis does not answer)."""
        return self.owning and time.monotonic() < self._valid_until

    async def _tick(self) -> None:
        sent = time.monotonic()
        try:
            if self.owning:
                # renewed; or taken again where Redis lost it (restarted empty) and nobody
                # else took it meanwhile (the fence of the stream checks the numbers)
                if await self.lease.take():
                    self._valid_until = sent + self.lease_s
                    self._fine()
                    await self._put_status()
                else:
                    self._fine()
                    log.warning("room %s: another process owns it now", self.room.id)
                    await self._step_down()
                    self._retract(0, "another process owns the room")
                return
            await self._get_status()
            self._fine()
            # back from an outage, a process lets the owner take its room back first (unless
            # it was the owner: it has strikes to add)
            if not self._queue and time.monotonic() < self._hold_off_until:
                return
            if await self.lease.take():
                self._valid_until = sent + self.lease_s
                await self._take_over()
            elif self._queue:
                self._retract(0, "another process owns the room")
        except (RedisError, OSError) as e:
            self._trouble(e)
            if self.owning and time.monotonic() >= self._valid_until:
                log.warning(
                    "room %s: its lease could have run out: the engine stops here; "
                    "%d stream entries kept for when Redis is back",
                    self.room.id,
                    len(self._queue),
                )
                await self._step_down()

    async def _take_over(self) -> None:
        """Own the room: number on from the stream's last strike, drop commands sent to an
        owner that is gone (a late note is worse than none), start the engine. What this
        process numbered before and could not add yet goes first, unless another numbered
        past it."""
        room = self.room
        newest: Any = await self.client.xrevrange(self.keys.strikes, count=2)
        top = await self.client.get(self.keys.numbered)
        last = max([entries.Entry.read(fields).seq for _id, fields in newest] + [int(top or 0)])
        first = self._first_queued()
        if first is not None and last >= first:
            self._retract(last, "another process numbered strikes meanwhile")
        room.fanout.numbered = max(room.fanout.numbered, room.fanout.seq, last)
        await self.client.delete(self.keys.input)
        await self.recording.adopt(self.client, self.keys.strikes, last)  # (one running)
        self.owning = True
        room.elsewhere = None
        room.owner = self.me
        room.fanout.relay = self
        log.info("room %s: owned by this process (%s) from seq %d", room.id, self.me, last)
        self._owner_tasks = [
            asyncio.create_task(self._send(), name=f"publish-{room.id}"),
            asyncio.create_task(self._commands(), name=f"commands-{room.id}"),
        ]
        self._pending.set()
        if room.engine_link.spawns:
            room.start_engine()
        await self._put_status()

    def _stop_owning(self) -> None:
        self.room.recorder.let_go()  # (the next owner records on into it)
        self.recording.ops.clear()
        self.owning = False
        self._valid_until = 0.0
        self.room.fanout.relay = None
        self.room.elsewhere = self
        self.room.owner = None
        self._events.clear()
        self._state = None
        for task in self._owner_tasks:
            task.cancel()

    async def _step_down(self) -> None:
        self._stop_owning()
        await self.room.stop_engine()

    # -- retraction --------------------------------------------------------------------------
    def _first_queued(self) -> int | None:
        return next((e.seq for e in self._queue if e.kind == "strike"), None)

    def _retract(self, top: int, why: str) -> None:
        """What this process numbered and delivered that the stream will never have (another
        process owns the room and numbers those strikes): withdrawn here, this process's
        clients closed with ``retracted`` (reconnected, they resync from the welcome's
        ``last_seq``), and the stream read again from there."""
        first = self._first_queued()
        self._queue.clear()
        self._queue_gen += 1
        if first is None:
            return
        n = self.room.fanout.retract(
            first - 1, top, f"strikes after {first - 1} were retracted ({why}): resync"
        )
        self.retracted += n
        self._reread_from = first - 1
        log.warning(
            "room %s: %s: %d strikes from %d delivered here retracted",
            self.room.id,
            why,
            n,
            first,
        )

    # -- the engine's account, for the other processes ---------------------------------------
    async def _put_status(self) -> None:
        status = self.room.engine_status()
        async with self.client.pipeline(transaction=False) as pipe:
            pipe.set(self.keys.engine, json.dumps(status), px=self.lease.ms * 2)
            pipe.pexpire(self.keys.recording, self.lease.ms * RECORDING_KEPT)
            await pipe.execute()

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
        backoff = Backoff()
        while self.owning and not self._stopping:
            try:
                item: Any = await self.client.blpop([self.keys.input], timeout=self.period_s)
            except (RedisError, OSError) as e:
                await self._failed(e, backoff)
                continue
            self._answered(backoff)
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
        self._queue.append(entries.Entry("strike", seq, text))
        self._pending.set()

    def strike_end(self, seq: int, text: str, whole: str) -> None:
        self._queue.append(entries.Entry("end", seq, text, whole))
        self._pending.set()

    def state(self, raw: bytes) -> None:
        self._state = raw
        self._pending.set()

    def event(self, text: str, roles: tuple[str, ...] | None) -> None:
        self._events.append(entries.event(text, roles))
        self._pending.set()

    async def _send(self) -> None:
        backoff = Backoff()
        while self.owning and not self._stopping:
            await self._pending.wait()
            self._pending.clear()
            try:
                await self._flush()
            except (RedisError, OSError) as e:
                await self._failed(e, backoff)
                self._pending.set()  # what is queued is kept: again, later
                continue
            self._answered(backoff)
            if self._queue:
                self._pending.set()

    async def _flush(self) -> None:
        """What is queued, in one round trip: the strikes through the fenced script (none
        added if this process no longer holds the lease, or if another numbered past them),
        the events, the newest state. Events and state frames are not kept through an
        outage (what is missed of them is missed); the strikes are, until added or
        retracted."""
        batch, gen = self._queue[:BATCH], self._queue_gen
        events, self._events = self._events, []
        state, self._state = self._state, None
        async with self.client.pipeline(transaction=False) as pipe:
            if batch:
                args: list[str | int] = [self.me, STREAM_KEPT, self.lease.ms]
                for entry in batch:
                    args += entry.args()
                await self._publish(
                    keys=[self.keys.owner, self.keys.strikes, self.keys.numbered],
                    args=args,
                    client=pipe,
                )
            for data in events:
                pipe.publish(self.keys.events, data)
            if events:  # an engine connected or gone, told to the others' welcomes
                pipe.set(
                    self.keys.engine, json.dumps(self.room.engine_status()), px=self.lease.ms * 2
                )
            if state is not None:
                pipe.publish(self.keys.state, state)
            recording = self.recording.write(pipe, self.lease.ms * RECORDING_KEPT)
            try:
                results = await pipe.execute()
            except BaseException:
                self.recording.ops[:0] = recording  # (again, with the next flush)
                raise
        if not batch or gen != self._queue_gen:
            return
        status, top = (int(x) for x in results[0])
        if status >= 0:
            del self._queue[: len(batch)]
            return
        why = "lost its lease" if status == -1 else "another process numbered them"
        log.warning("room %s: %s: strikes not added to the stream", self.room.id, why)
        self._valid_until = 0.0
        self._retract(top, why)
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

    async def _reread(self) -> None:
        """After a retraction: what the stream holds after the point retracted to, delivered
        (the new owner's strikes under the numbers this process had given), in order."""
        after = self._reread_from
        assert after is not None
        newest: Any = await self.client.xrevrange(self.keys.strikes, count=REREAD)
        self._reread_from = None
        for _id, fields in reversed(newest):
            entry = entries.Entry.read(fields)
            if entry.seq > after:
                self._deliver(entry)
        if newest:
            self._last_id = newest[0][0]

    async def _read_strikes(self) -> None:
        """The stream, from where this process was (after an outage too): what another
        process added, to this process's clients (what it added itself, they have)."""
        backoff = Backoff()
        while not self._stopping:
            try:
                if self._reread_from is not None:
                    await self._reread()
                got: Any = await self.client.xread(
                    {self.keys.strikes: self._last_id}, count=READ_COUNT, block=READ_BLOCK_MS
                )
                if self._reread_from is not None:  # (a retraction meanwhile: read again)
                    continue
            except (RedisError, OSError) as e:
                await self._failed(e, backoff)
                continue
            self._answered(backoff)
            for _stream, items in got or ():
                for entry_id, fields in items:
                    self._last_id = entry_id
                    entry = entries.Entry.read(fields)
                    if entry.by != self.me:
                        self._deliver(entry)

    async def _listen(self) -> None:
        """State frames and broadcasts of the owner, to this process's clients (the owner's
        own have them already); each health with this process's link to Redis."""
        fanout = self.room.fanout
        backoff = Backoff()
        while not self._stopping:
            try:
                async with self.client.pubsub() as channels:
                    await channels.subscribe(self.keys.state, self.keys.events)
                    backoff.reset()
                    self._fine()
                    while not self._stopping:
                        msg: Any = await channels.get_message(
                            ignore_subscribe_messages=True, timeout=READ_BLOCK_MS / 1000
                        )
                        if msg is None or self.owning:
                            continue
                        if msg["channel"] == self.keys.state.encode():
                            fanout.state(msg["data"])
                            continue
                        text, roles = entries.read_event(msg["data"])
                        if text.startswith(ENGINE_CHANGED):
                            self._engine_changed(json.loads(text))
                        elif text.startswith(HEALTH):
                            self._last_health = json.loads(text)
                            text = M.dumps(self.room.with_redis(self._last_health))
                        fanout.send_event(text, roles)
            except (RedisError, OSError) as e:
                await self._failed(e, backoff)
