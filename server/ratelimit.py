"""A rate limit for REST: a token bucket per invite token (``Principal.token_id``).

Every route's ``server.auth.require`` takes one request from the caller's ``general`` bucket,
and one from its ``costly`` bucket too when the route computes a lot (a profile simulation, a
WAV render, a new room's engine). Past either, the answer is 429 with ``Retry-After`` (whole
seconds) and a detail naming the limit. The rates are generous for a person at a page (the
editor runs two or three debounced simulations per edit, a page load makes a handful of
requests) and stop a script hammering the server. Requests refused for their token never reach
a bucket (their cost is one HMAC). The WebSockets have their own per-connection buckets.
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass

from fastapi import HTTPException
from starlette.requests import HTTPConnection

from .auth import Principal

GENERAL = (50.0, 200)  # requests a second sustained, burst
COSTLY = (4.0, 30)
MAX_TRACKED = 10_000  # tokens tracked at once; the idlest (fullest) are forgotten past this
_COSTLY_ROUTES = (("POST", re.compile(r"^/api/profiles/[^/]+/simulate/")),
                  ("GET", re.compile(r"^/api/recordings/[^/]+/export\.wav$")),
                  ("POST", re.compile(r"^/api/rooms/?$")))


@dataclass
class Bucket:
    rate: float
    burst: float
    level: float
    stamp: float

    def take(self, now: float) -> float:
        """0 if a request may go now, else the seconds until one may."""
        self.level = min(self.burst, self.level + (now - self.stamp) * self.rate)
        self.stamp = now
        if self.level >= 1.0:
            self.level -= 1.0
            return 0.0
        return (1.0 - self.level) / self.rate


class RestLimiter:
    def __init__(self, general: tuple[float, int] = GENERAL,
                 costly: tuple[float, int] = COSTLY) -> None:
        self.limits = {"general": general, "costly": costly}
        self._buckets: dict[tuple[str, str], Bucket] = {}
        self.refused = 0
        self._lock = threading.Lock()  # sync routes' dependencies run on the thread pool

    def check(self, who: Principal, conn: HTTPConnection) -> None:
        """Take this request from ``who``'s buckets, or raise 429."""
        method = conn.scope.get("method", "GET")
        path = conn.url.path
        kinds = ["general"]
        if any(method == m and pattern.match(path) for m, pattern in _COSTLY_ROUTES):
            kinds.append("costly")
        with self._lock:
            now = time.monotonic()
            waits = [(kind, self._bucket(who.token_id, kind, now).take(now)) for kind in kinds]
        for kind, wait in waits:
            if wait > 0.0:
                self.refused += 1
                rate, burst = self.limits[kind]
                what = "requests" if kind == "general" else "costly requests (simulations, " \
                                                              "renders, new rooms)"
                raise HTTPException(429, f"rate limit: at most {rate:g} {what} a second per "
                                         f"token (bursts of {burst}); retry in {wait:.1f} s",
                                    headers={"Retry-After": str(max(1, math.ceil(wait)))})

    def _bucket(self, token_id: str, kind: str, now: float) -> Bucket:
        key = (token_id, kind)
        bucket = self._buckets.get(key)
        if bucket is None:
            if len(self._buckets) >= MAX_TRACKED:
                self._forget_idle(now)
            rate, burst = self.limits[kind]
            bucket = self._buckets[key] = Bucket(rate, float(burst), float(burst), now)
        return bucket

    def _forget_idle(self, now: float) -> None:
        """Drop the buckets that have refilled (forgetting them changes nothing), or else the
        oldest half."""
        full = [k for k, b in self._buckets.items()
                if b.level + (now - b.stamp) * b.rate >= b.burst]
        if not full:
            full = sorted(self._buckets, key=lambda k: self._buckets[k].stamp)
            full = full[:len(full) // 2]
        for k in full:
            del self._buckets[k]
