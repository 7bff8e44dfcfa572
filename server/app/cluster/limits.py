"""``SharedLimiter``: the REST rate limit of ``server.app.ratelimit`` with its buckets in Redis,
so that a client spreading its requests over the cluster's processes has one allowance, not one
per process.

A bucket is a hash ``carillon:limit:{token_id}:{kind}`` (``level``, ``stamp``), refilled and
taken from by one script (atomic: two processes cannot both take its last token), on Redis's
own clock (``TIME``: the processes' clocks need not agree), kept until it would have refilled
anyway (``PEXPIRE``: an idle token costs nothing). A Redis that does not answer leaves each
process its own buckets meanwhile (``RestLimiter.check``), logged.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from typing import Any

import redis.asyncio as aioredis
from redis.exceptions import RedisError
from starlette.requests import HTTPConnection

from server.app.auth import Principal
from server.app.ratelimit import COSTLY, GENERAL, RestLimiter

PREFIX = "carillon:limit"
ASK_TIMEOUT_S = 1.0  # a request waits at most this for the cluster's buckets (then: its own)
log = logging.getLogger("carillon.cluster")

# KEYS: the buckets; ARGV[1]: now in s ('' for Redis's TIME), then rate and burst per bucket.
# Each bucket refills up to its burst and gives a token if it has one: its wait is '0', else
# the seconds until it would have one (strings: a Lua number would reach the client truncated).
TAKE = """
local now = tonumber(ARGV[1])
if now == nil then
  local t = redis.call('time')
  now = tonumber(t[1]) + tonumber(t[2]) / 1000000
end
local waits = {}
for i, key in ipairs(KEYS) do
  local rate = tonumber(ARGV[2 * i])
  local burst = tonumber(ARGV[2 * i + 1])
  local got = redis.call('hmget', key, 'level', 'stamp')
  local level = tonumber(got[1]) or burst
  local stamp = tonumber(got[2]) or now
  level = math.min(burst, level + math.max(0, now - stamp) * rate)
  if level >= 1 then
    level = level - 1
    waits[i] = '0'
  else
    waits[i] = string.format('%.6f', (1 - level) / rate)
  end
  redis.call('hset', key, 'level', string.format('%.9f', level), 'stamp',
    string.format('%.6f', now))
  redis.call('pexpire', key, math.ceil((burst - level) / rate * 1000) + 1000)
end
return waits
"""


class SharedLimiter(RestLimiter):
    """``RestLimiter`` whose buckets are the cluster's. ``shared_clock``: the time to pass to
    Redis instead of its own (a test's stopped clock)."""

    def __init__(
        self,
        client: aioredis.Redis,
        general: tuple[float, int] = GENERAL,
        costly: tuple[float, int] = COSTLY,
        shared_clock: Callable[[], float] | None = None,
    ) -> None:
        super().__init__(general, costly)
        self.client = client
        self.shared_clock = shared_clock
        self._take = client.register_script(TAKE)

    async def acquire(self, who: Principal, conn: HTTPConnection) -> None:
        kinds = self.kinds(conn)
        args: list[str | float] = [
            "" if self.shared_clock is None else repr(float(self.shared_clock()))
        ]
        for kind in kinds:
            args += self.limits[kind]
        try:
            got: Any = await asyncio.wait_for(
                self._take(keys=[f"{PREFIX}:{who.token_id}:{kind}" for kind in kinds], args=args),
                ASK_TIMEOUT_S,
            )
        except (RedisError, OSError, TimeoutError) as e:
            log.warning("rate limits: Redis: %s; this process's own buckets meanwhile", e)
            self.check(who, conn)
            return
        waits = [float(w) for w in got]
        self.refuse(
            [(k, w if math.isfinite(w) else 1.0) for k, w in zip(kinds, waits, strict=True)]
        )
