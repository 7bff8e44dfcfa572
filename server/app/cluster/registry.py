"""``Registry``: the rooms created by REST, in Redis, so that every process of the cluster has
them (the default room is every process's from its settings, and is not in it).

``carillon:rooms`` is a hash: a room's id and ``{"profile", "instance", "instrument"}`` (the
instrument as it was opened, so that a process whose library lacks an edited profile opens the
same room, and the instance, so that the room's invites verify on every process), and the field
``~`` from its first room on: a hash without it is one Redis lost (restarted empty), and every
process registers its rooms again rather than closing them. A room is
claimed there (``HSETNX``: one creator, whichever process) before it opens on its creator, and
removed (only its own instance) after it closed there; either is then published on
``carillon:rooms:changes``. Every process reconciles its rooms with the hash when told, on every
(re)subscription and every few seconds (a message missed while Redis was away): it opens what
is registered and not open here (each room then shared as the default room is: one owner, its
lease, ``server.app.cluster.share``), and closes what is open here and no longer registered (its
clients are closed as the creator's were). Removing a room also deletes its stream, its input
list, its engine account, its fence (``numbered``) and its lease: a room made again under the
same name starts empty and numbers from 1.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

import redis.asyncio as aioredis
from redis.exceptions import RedisError

import profiles
from server.app.cluster.keys import RoomKeys
from server.app.rooms import RoomManager

ROOMS = "carillon:rooms"
SINCE = "~"  # a field in the hash from its first room on (no room id): absent, Redis lost it
CHANGES = "carillon:rooms:changes"
LISTEN_TIMEOUT_S = 1.0
RESCAN_S = 5.0
RETRY_S = 1.0
STOP_TIMEOUT_S = 2.0
ASK_TIMEOUT_S = 1.0  # a request naming an unknown room waits at most this for the registry
log = logging.getLogger("carillon.cluster")

# KEYS: the hash, the channel, then the room's keys to delete; ARGV: the room, its instance
REMOVE = """
local v = redis.call('hget', KEYS[1], ARGV[1])
if not v then
  return 0
end
if cjson.decode(v)['instance'] ~= ARGV[2] then
  return 0
end
redis.call('hdel', KEYS[1], ARGV[1])
for i = 3, #KEYS do
  redis.call('del', KEYS[i])
end
redis.call('publish', KEYS[2], ARGV[1])
return 1
"""


def _text(raw: Any) -> str:
    return raw.decode() if isinstance(raw, bytes) else str(raw)


class Registry:
    """The cluster's rooms, for this process's ``RoomManager`` (``RoomManager.registry``)."""

    def __init__(self, client: aioredis.Redis, rooms: RoomManager, rescan_s: float = RESCAN_S):
        self.client = client
        self.rooms = rooms
        self.rescan_s = rescan_s
        self._remove = client.register_script(REMOVE)
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self._changed = asyncio.Event()

    # -- the RoomManager's side -------------------------------------------------------------
    async def claim(self, room_id: str, instance: str, instrument: profiles.Instrument) -> bool:
        """The room is this instance, created here: False if another process has it already."""
        entry = json.dumps(
            {
                "profile": instrument.id,
                "instance": instance,
                "instrument": instrument.model_dump_json(),
            }
        )
        async with self.client.pipeline(transaction=True) as pipe:
            pipe.hsetnx(ROOMS, room_id, entry)
            pipe.hset(ROOMS, SINCE, "1")
            claimed, _ = await pipe.execute()
        return bool(claimed)

    async def announce(self, room_id: str) -> None:
        """The room claimed is open here: the others open it now."""
        await self.client.publish(CHANGES, room_id)

    async def remove(self, room_id: str, instance: str) -> None:
        """The room (this instance of it) is gone: the others close it, its keys go."""
        keys = RoomKeys(room_id)
        await self._remove(
            keys=[ROOMS, CHANGES, keys.strikes, keys.input, keys.engine, keys.numbered, keys.owner],
            args=[room_id, instance],
        )

    # -- every process: the rooms of the others -----------------------------------------------
    async def catch_up(self, room_id: str) -> None:
        try:
            if await asyncio.wait_for(self.client.hexists(ROOMS, room_id), ASK_TIMEOUT_S):
                await self.reconcile()
        except (RedisError, OSError, TimeoutError) as e:
            log.warning("rooms registry: Redis: %s", e)

    async def start(self) -> None:
        """Open what the others have opened, then keep up with them."""
        await self.reconcile()
        self._task = asyncio.create_task(self._watch(), name="registry")

    async def stop(self) -> None:
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
            await asyncio.wait([self._task], timeout=STOP_TIMEOUT_S)

    async def reconcile(self) -> None:
        """This process's rooms as the registry has them."""
        every: Any = await self.client.hgetall(ROOMS)
        if SINCE.encode() not in every and self.rooms.registered:
            await self._register_again()
            every = await self.client.hgetall(ROOMS)
        every.pop(SINCE.encode(), None)
        wanted: dict[str, dict[str, Any]] = {}
        for raw_id, raw in every.items():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                entry = json.loads(raw)
                wanted[_text(raw_id)] = entry
        rooms = self.rooms
        async with rooms.lock:
            for room_id in [r for r in rooms.rooms if r in rooms.registered]:
                entry = wanted.get(room_id)
                if entry is None or entry.get("instance") != rooms.rooms[room_id].instance:
                    log.info("room %s: closed by another process", room_id)
                    await rooms.close_here(room_id)
            for room_id, entry in wanted.items():
                if room_id in rooms.rooms:
                    continue  # (open here already; or the default room, every process's)
                try:
                    instrument = profiles.Instrument.model_validate_json(entry["instrument"])
                    await rooms.open_registered(room_id, instrument, str(entry["instance"]))
                except Exception:
                    log.exception("room %s: could not open it as another process made it", room_id)
                else:
                    log.info("room %s: opened here, as another process made it", room_id)

    async def _register_again(self) -> None:
        """The registry is gone (a Redis restarted empty), not its rooms: this process's go
        back in (as it opened them: instance, instrument), not closed everywhere."""
        for room_id in list(self.rooms.registered):
            room = self.rooms.get(room_id)
            if room is not None:
                await self.claim(room_id, room.instance, room.instrument)
        log.warning("rooms registry: lost by Redis; this process's rooms registered again")

    async def _watch(self) -> None:
        while not self._stopping:
            try:
                async with self.client.pubsub() as channel:
                    await channel.subscribe(CHANGES)
                    await self.reconcile()  # what changed while this was not listening
                    loop = asyncio.get_running_loop()
                    rescan = loop.time() + self.rescan_s
                    while not self._stopping:
                        msg: Any = await channel.get_message(
                            ignore_subscribe_messages=True, timeout=LISTEN_TIMEOUT_S
                        )
                        if msg is not None or loop.time() >= rescan:
                            rescan = loop.time() + self.rescan_s
                            await self.reconcile()
            except (RedisError, OSError) as e:
                log.warning("rooms registry: Redis: %s", e)
                await asyncio.sleep(RETRY_S)
