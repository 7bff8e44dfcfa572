"""The one token bucket (``server.app.ratelimit.TokenBucket``) and the REST limiter built on it,
driven by a fake clock: no sleeps, exact values."""

from __future__ import annotations

import pytest
from fastapi import HTTPException
from starlette.requests import Request

from server.app.auth import Principal
from server.app.ratelimit import RestLimiter, TokenBucket


class Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_a_full_bucket_gives_its_burst_at_once_then_refuses() -> None:
    bucket = TokenBucket(rate=10.0, burst=5, now=0.0)
    assert [bucket.take(0.0) for _ in range(6)] == [True] * 5 + [False]
    assert bucket.level == pytest.approx(0.0)


def test_it_refills_at_the_rate_and_never_past_the_burst() -> None:
    bucket = TokenBucket(rate=10.0, burst=5, now=0.0)
    for _ in range(5):
        assert bucket.take(0.0)
    assert not bucket.take(0.05)  # half a token back
    assert bucket.take(0.1)  # one token back, taken
    assert not bucket.take(0.1)
    assert bucket.refill(100.0) == 5.0  # a long idle fills it to the burst, no further
    assert [bucket.take(100.0) for _ in range(6)] == [True] * 5 + [False]


def test_a_charge_goes_into_debt_and_the_refill_pays_it_back_first() -> None:
    bucket = TokenBucket(rate=4.0, burst=5, now=0.0)
    assert bucket.take(0.0)
    bucket.charge(9.0)  # 4 left, 9 charged: 5 in debt
    assert bucket.level == -5.0
    assert not bucket.take(0.0)
    assert bucket.retry_after(0.0) == 1.5  # 6 tokens to refill at 4 a second
    assert not bucket.take(1.25)  # the debt paid, not yet a token
    assert bucket.take(1.5)
    assert not bucket.take(1.5)


def test_retry_after_is_zero_while_a_token_is_there_and_takes_nothing() -> None:
    bucket = TokenBucket(rate=4.0, burst=2, now=0.0)
    assert bucket.retry_after(0.0) == 0.0
    assert bucket.level == 2.0
    assert bucket.take(0.0) and bucket.take(0.0)
    assert bucket.retry_after(0.0) == pytest.approx(0.25)
    assert bucket.retry_after(0.125) == pytest.approx(0.125)
    assert bucket.take(0.25)


def test_without_a_time_it_reads_its_clock() -> None:
    clock = Clock(5.0)
    bucket = TokenBucket(rate=1.0, burst=1, clock=clock)
    assert bucket.stamp == 5.0
    assert bucket.take() and not bucket.take()
    clock.t = 5.5
    assert bucket.retry_after() == pytest.approx(0.5)
    assert not bucket.full()
    clock.t = 6.0
    assert bucket.full() and bucket.take()


def test_full_does_not_move_the_bucket() -> None:
    bucket = TokenBucket(rate=2.0, burst=3, now=0.0)
    bucket.charge(3.0)
    assert not bucket.full(1.0) and bucket.full(1.5)
    assert (bucket.level, bucket.stamp) == (0.0, 0.0)


def _request(method: str, path: str) -> Request:
    return Request(
        {
            "type": "http",
            "method": method,
            "path": path,
            "query_string": b"",
            "headers": [],
            "scheme": "http",
            "server": ("test", 80),
            "root_path": "",
        }
    )


def _who(token_id: str) -> Principal:
    return Principal("editor", "main", token_id, expires_at=1e12)


def test_the_rest_limiter_answers_429_with_a_whole_second_retry_after() -> None:
    clock = Clock()
    limiter = RestLimiter(general=(2.0, 3), costly=(0.5, 1), clock=clock)
    get = _request("GET", "/api/rooms/main")
    for _ in range(3):
        limiter.check(_who("a"), get)
    with pytest.raises(HTTPException) as refused:
        limiter.check(_who("a"), get)
    assert refused.value.status_code == 429
    assert refused.value.headers == {"Retry-After": "1"}  # 0.5 s, rounded up to a second
    assert refused.value.detail == (
        "rate limit: at most 2 requests a second per token (bursts of 3); retry in 0.5 s"
    )
    limiter.check(_who("b"), get)  # another token has its own bucket
    clock.t += 0.5
    limiter.check(_who("a"), get)
    assert limiter.refused == 1


def test_costly_routes_take_from_both_buckets() -> None:
    clock = Clock()
    limiter = RestLimiter(general=(100.0, 100), costly=(0.5, 1), clock=clock)
    simulate = _request("POST", "/api/profiles/canberra/simulate/sweep")
    limiter.check(_who("a"), simulate)
    with pytest.raises(HTTPException) as refused:
        limiter.check(_who("a"), simulate)
    assert refused.value.headers == {"Retry-After": "2"}
    assert "costly requests" in refused.value.detail
    limiter.check(_who("a"), _request("GET", "/api/profiles"))  # reads go on
    clock.t += 2.0
    limiter.check(_who("a"), simulate)


def test_the_limiter_forgets_refilled_buckets_past_its_bound(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from server.app import ratelimit

    monkeypatch.setattr(ratelimit, "MAX_TRACKED", 4)
    clock = Clock()
    limiter = RestLimiter(general=(1.0, 2), clock=clock)
    get = _request("GET", "/api/rooms/main")
    for name in "abcd":
        limiter.check(_who(name), get)
    clock.t += 0.5  # none refilled yet: the oldest half go
    limiter.check(_who("e"), get)
    assert sorted(k[0] for k in limiter._buckets) == ["c", "d", "e"]
    clock.t += 0.25
    limiter.check(_who("f"), get)  # 4 tracked again
    clock.t += 0.75  # c, d and e refilled; f not
    limiter.check(_who("g"), get)
    assert sorted(k[0] for k in limiter._buckets) == ["f", "g"]
