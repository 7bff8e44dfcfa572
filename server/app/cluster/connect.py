"""The connection to Redis, checked at start: a server told to share its rooms through a Redis
it cannot reach does not start alone (its listeners would hear a different carillon from the
other processes'), it says which URL failed."""

from __future__ import annotations

import asyncio

import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import RedisError

CONNECT_TIMEOUT_S = 2.0


class RedisUnreachable(Exception):
    """No Redis answered at the URL given (the message names it)."""


async def connect(url: str, timeout_s: float = CONNECT_TIMEOUT_S) -> aioredis.Redis:
    """A client of the Redis at ``url`` that has answered a PING; ``RedisUnreachable`` else."""
    try:
        # one retry at once (a pooled connection found broken, as after a Redis restart):
        # the loops of ``share`` back off themselves, and see an outage as it starts
        client = aioredis.from_url(
            url,
            socket_connect_timeout=timeout_s,
            health_check_interval=30,
            retry=Retry(NoBackoff(), 1),
        )
    except ValueError as e:  # not a redis:// URL
        raise RedisUnreachable(f"cannot reach Redis at {url}: {e}") from None
    try:
        await asyncio.wait_for(client.ping(), timeout_s * 2)
    except (RedisError, OSError, TimeoutError) as e:
        await client.aclose()
        raise RedisUnreachable(f"cannot reach Redis at {url}: {e or type(e).__name__}") from None
    return client


def check(url: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """``connect``, from outside any event loop (``carillon serve`` before it serves)."""

    async def ping() -> None:
        client = await connect(url, timeout_s)
        await client.aclose()

    asyncio.run(ping())
