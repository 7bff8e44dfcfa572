"""A room's ownership: a key holding the owner's process id, set only where there is none
(``SET NX PX``), renewed and released only by its holder (a compare in Lua: a process that
lost the room while it was stalled cannot take it back by renewing, nor free another's).
When the owner dies the key expires after ``ms`` and the first process to try takes it."""

from __future__ import annotations

import redis.asyncio as aioredis

RENEW = """
if redis.call('get', KEYS[1]) == ARGV[1] then
  return redis.call('pexpire', KEYS[1], ARGV[2])
end
return 0
"""
RELEASE = """
if redis.call('get', KEYS[1]) == ARGV[1] then
  return redis.call('del', KEYS[1])
end
return 0
"""


class Lease:
    def __init__(self, client: aioredis.Redis, key: str, holder: str, ms: int) -> None:
        self.client = client
        self.key = key
        self.holder = holder
        self.ms = ms
        self._renew = client.register_script(RENEW)
        self._release = client.register_script(RELEASE)

    async def take(self) -> bool:
        """Whether this process holds the lease now (taken, or it was held already)."""
        if await self.client.set(self.key, self.holder, nx=True, px=self.ms):
            return True
        return await self.renew()

    async def renew(self) -> bool:
        """Another ``ms`` for its holder; False if another process holds it (or nobody)."""
        return bool(await self._renew(keys=[self.key], args=[self.holder, self.ms]))

    async def release(self) -> bool:
        """Free the room for the next process at once (a clean stop), if still held."""
        return bool(await self._release(keys=[self.key], args=[self.holder]))

    async def holder_now(self) -> str | None:
        """Who holds the lease (None: nobody)."""
        value = await self.client.get(self.key)
        if value is None:
            return None
        return value.decode() if isinstance(value, bytes) else str(value)
