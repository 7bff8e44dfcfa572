"""A rate limit for REST: a token bucket per invite token (``Principal.token_id``).

Every route's ``server.app.auth.require`` takes one request from the caller's ``general`` bucket,
and one from its ``costly`` bucket too when the route computes a lot (a profile simulation, a
WAV render, a new room's engine). Past either, the answer is 429 with ``Retry-After`` (whole
seconds) and a detail naming the limit. The rates are generous for a person at a page (the
editor runs two or three debounced simulations per edit, a page load makes a handful of
requests) and stop a script hammering the server. Requests refused for their token never reach
a bucket (their cost is one HMAC). The WebSockets have their own per-connection buckets, of the
same ``TokenBucket`` (``server.app.streams``, ``server.app.viser_relay``).

With a Redis (``Settings.redis_url``) the REST buckets are the cluster's, kept there
(``server.app.cluster.limits.SharedLimiter``, the same rates and answers): a client spreading
its requests over several processes has one allowance, not one per process. A WebSocket's
buckets stay its process's (a connection lives on one).
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable

from fastapi import HTTPException
from starlette.requests import HTTPConnection

from server.app.auth import Principal

GENERAL = (50.0, 200)  # requests a second sustained, burst
COSTLY = (4.0, 30)
MAX_TRACKED = 10_000  # tokens tracked at once; the idlest (fullest) are forgotten past this
_COSTLY_ROUTES = (
    ("POST", re.compile(r"^/api/profiles/[^/]+/simulate/")),
    ("GET", re.compile(r"^/api/recordings/[^/]+/export\.wav$")),
    ("POST", re.compile(r"^/api/rooms/?$")),
    ("POST", re.compile(r"^/api/rooms/[^/]+/performances$")),  # a MIDI file read and mapped
)


class TokenBucket:
    """``rate`` tokens a second sustained, ``burst`` at once: the one token bucket of the server
    (REST per token, each WebSocket per connection).

    Time is the ``now`` passed to a method, else the ``clock`` given at construction
    (``time.monotonic`` by default), so a test drives it without sleeping. The level refills
    continuously up to ``burst``; ``charge`` may take it below zero (work done for a message
    beyond its own token), and the debt is paid back by the refill before the next token."""

    def __init__(
        self,
        rate: float,
        burst: float,
        now: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rate = float(rate)
        self.burst = float(burst)
        self.level = float(burst)
        self.clock = clock
        self.stamp = clock() if now is None else now

    def refill(self, now: float | None = None) -> float:
        """Bring the level up to ``now`` (never past ``burst``); the level."""
        now = self.clock() if now is None else now
        self.level = min(self.burst, self.level + (now - self.stamp) * self.rate)
        self.stamp = now
        return self.level

    def take(self, now: float | None = None) -> bool:
        """Take one token if there is one: true if the sender keeps within the rate."""
        if self.refill(now) >= 1.0:
            self.level -= 1.0
            return True
        return False

    def charge(self, cost: float) -> None:
        """Work done beyond a message's own token: the bucket may go into debt."""
        self.level -= cost

    def retry_after(self, now: float | None = None) -> float:
        """Seconds until a token may be taken (0 if one may now); takes nothing."""
        return max(0.0, (1.0 - self.refill(now)) / self.rate)

    def full(self, now: float | None = None) -> bool:
        """Whether the bucket has refilled by ``now`` (forgetting it would change nothing);
        does not move it."""
        now = self.clock() if now is None else now
        return self.level + (now - self.stamp) * self.rate >= self.burst


class RestLimiter:
    def __init__(
        self,
        general: tuple[float, int] = GENERAL,
        costly: tuple[float, int] = COSTLY,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.limits = {"general": general, "costly": costly}
        self.clock = clock
        self._buckets: dict[tuple[str, str], TokenBucket] = {}
        self.refused = 0
        self._lock = threading.Lock()  # sync routes' dependencies run on the thread pool

    async def acquire(self, who: Principal, conn: HTTPConnection) -> None:
        """``check``, as the route dependency calls it (a cluster's limiter asks its Redis)."""
        self.check(who, conn)

    @staticmethod
    def kinds(conn: HTTPConnection) -> list[str]:
        """The buckets a request takes from: ``general``, and ``costly`` for a costly route."""
        method = conn.scope.get("method", "GET")
        path = conn.url.path
        kinds = ["general"]
        if any(method == m and pattern.match(path) for m, pattern in _COSTLY_ROUTES):
            kinds.append("costly")
        return kinds

    def check(self, who: Principal, conn: HTTPConnection) -> None:
        """Take this request from ``who``'s buckets, or raise 429."""
        kinds = self.kinds(conn)
        with self._lock:
            now = self.clock()
            waits = [
                (kind, self._wait(self._bucket(who.token_id, kind, now), now)) for kind in kinds
            ]
        self.refuse(waits)

    def refuse(self, waits: list[tuple[str, float]]) -> None:
        """429 for the first bucket that had no token (its wait > 0), naming its limit."""
        for kind, wait in waits:
            if wait > 0.0:
                self.refused += 1
                rate, burst = self.limits[kind]
                what = (
                    "requests"
                    if kind == "general"
                    else "costly requests (simulations, renders, new rooms)"
                )
                raise HTTPException(
                    429,
                    f"rate limit: at most {rate:g} {what} a second per "
                    f"token (bursts of {burst}); retry in {wait:.1f} s",
                    headers={"Retry-After": str(max(1, math.ceil(wait)))},
                )

    @staticmethod
    def _wait(bucket: TokenBucket, now: float) -> float:
        """0 if a request may go now (its token taken), else the seconds until one may."""
        return 0.0 if bucket.take(now) else bucket.retry_after(now)

    def _bucket(self, token_id: str, kind: str, now: float) -> TokenBucket:
        key = (token_id, kind)
        bucket = self._buckets.get(key)
        if bucket is None:
            if len(self._buckets) >= MAX_TRACKED:
                self._forget_idle(now)
            rate, burst = self.limits[kind]
            bucket = self._buckets[key] = TokenBucket(rate, burst, now, self.clock)
        return bucket

    def _forget_idle(self, now: float) -> None:
        """Drop the buckets that have refilled (forgetting them changes nothing), or else the
        oldest half."""
        full = [k for k, b in self._buckets.items() if b.full(now)]
        if not full:
            full = sorted(self._buckets, key=lambda k: self._buckets[k].stamp)
            full = full[: len(full) // 2]
        for k in full:
            del self._buckets[k]
