"""``Revocations``: the invite revocations of every process of the cluster, in Redis.

``carillon:revoked`` is a hash: an invite's ``Principal.key`` and the time it expires anyway
(Unix s; empty: not known, an invite revoked by id). A revocation is added to it and published
on ``carillon:revocations`` by one script, which also drops the entries past their expiry. Every
process asks the hash on each connect and REST request (``Authority.confirm``: refused at once,
whatever it has heard so far), and listens to the channel to close its own connections of the
token (``Authority.revoked_elsewhere``); on every (re)subscription it reads the whole hash again
(what was published while it was not listening). The revoking process also keeps its
``revoked.json`` as a single process does; the others keep what they hear in memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

import redis.asyncio as aioredis
from redis.exceptions import RedisError

from server.app.auth import Authority

REVOKED = "carillon:revoked"
CHANNEL = "carillon:revocations"
LISTEN_TIMEOUT_S = 1.0
RETRY_S = 1.0
STOP_TIMEOUT_S = 2.0
ASK_TIMEOUT_S = 1.0  # a request waits at most this for the cluster's answer (then: what is heard)
log = logging.getLogger("carillon.cluster")

# KEYS: the hash, the channel; ARGV: the key, its expiry ('' unknown), now, the message.
# 1 if it was not revoked before.
REVOKE = """
local now = tonumber(ARGV[3])
local all = redis.call('hgetall', KEYS[1])
for i = 1, #all, 2 do
  local exp = tonumber(all[i + 1])
  if exp ~= nil and exp < now then
    redis.call('hdel', KEYS[1], all[i])
  end
end
local new = redis.call('hset', KEYS[1], ARGV[1], ARGV[2])
redis.call('publish', KEYS[2], ARGV[4])
return new
"""


def _expiry(raw: Any) -> float | None:
    text = raw.decode() if isinstance(raw, bytes) else str(raw)
    return float(text) if text else None


class Revocations:
    """The cluster's revocations, for the ``Authority`` of this process (``Authority.shared``)."""

    def __init__(self, client: aioredis.Redis, authority: Authority) -> None:
        self.client = client
        self.authority = authority
        self._revoke = client.register_script(REVOKE)
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self.listening = asyncio.Event()  # subscribed (and the hash read since)

    async def start(self) -> None:
        """What is revoked already, then listen for what is revoked from now on."""
        await self._load()
        self._task = asyncio.create_task(self._listen(), name="revocations")
        self.authority.shared = self

    async def stop(self) -> None:
        self._stopping = True
        self.authority.shared = None
        if self._task is not None:
            self._task.cancel()
            await asyncio.wait([self._task], timeout=STOP_TIMEOUT_S)

    async def revoke(self, key: str, expires_at: float | None) -> bool:
        message = json.dumps({"key": key, "exp": expires_at})
        exp = "" if expires_at is None else repr(float(expires_at))
        try:
            new = await self._revoke(keys=[REVOKED, CHANNEL], args=[key, exp, time.time(), message])
        except RedisError as e:  # (as a file that could not be written: not made)
            raise OSError(f"Redis: {e}") from e
        return bool(new)

    async def is_revoked(self, key: str) -> bool | None:
        try:
            return bool(await asyncio.wait_for(self.client.hexists(REVOKED, key), ASK_TIMEOUT_S))
        except (RedisError, OSError, TimeoutError) as e:
            log.warning("revocations: Redis: %s; what this process has heard meanwhile", e)
            return None

    async def _load(self) -> None:
        every: Any = await self.client.hgetall(REVOKED)
        for raw_key, raw_exp in every.items():
            key = raw_key.decode() if isinstance(raw_key, bytes) else str(raw_key)
            self.authority.revoked_elsewhere(key, _expiry(raw_exp))

    async def _listen(self) -> None:
        while not self._stopping:
            try:
                async with self.client.pubsub() as channel:
                    await channel.subscribe(CHANNEL)
                    await self._load()  # what was revoked while this was not listening
                    self.listening.set()
                    while not self._stopping:
                        msg: Any = await channel.get_message(
                            ignore_subscribe_messages=True, timeout=LISTEN_TIMEOUT_S
                        )
                        if msg is None:
                            continue
                        with contextlib.suppress(ValueError, KeyError, TypeError):
                            told = json.loads(msg["data"])
                            exp = told["exp"]
                            self.authority.revoked_elsewhere(
                                str(told["key"]), None if exp is None else float(exp)
                            )
            except (RedisError, OSError) as e:
                self.listening.clear()
                log.warning("revocations: Redis: %s", e)
                await asyncio.sleep(RETRY_S)
