"""``Cluster``: this server process's part in a cluster sharing its rooms through Redis (the
``Sharing`` of ``RoomManager``): its connection, its id, and each of its rooms' ``RoomShare``."""

from __future__ import annotations

import redis.asyncio as aioredis

from server.app.cluster.connect import connect
from server.app.cluster.keys import process_id
from server.app.cluster.share import RoomShare
from server.app.rooms import Room


class Cluster:
    def __init__(self, client: aioredis.Redis, lease_s: float) -> None:
        self.client = client
        self.lease_s = lease_s
        self.me = process_id()
        self.shares: dict[str, RoomShare] = {}

    @classmethod
    async def open(cls, url: str, lease_s: float) -> Cluster:
        """Connected to the Redis at ``url`` (``RedisUnreachable`` if it does not answer)."""
        return cls(await connect(url), lease_s)

    async def attach(self, room: Room) -> None:
        """The room, opened here, joins the cluster: owned here (its engine started) if no
        other process owns it."""
        share = RoomShare(self.client, room, self.me, self.lease_s)
        self.shares[room.id] = share
        await share.start()

    async def detach(self, room: Room) -> None:
        share = self.shares.pop(room.id, None)
        if share is not None:
            await share.stop()

    async def close(self) -> None:
        for room_id in list(self.shares):
            await self.shares.pop(room_id).stop()
        await self.client.aclose()
