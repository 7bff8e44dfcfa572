"""Redis trouble in a room shared by two server processes (``server.app.cluster``, issue 17):
two apps in this process (``tests/server/inprocess.py``) and a real ``redis-server``.

* Redis SIGKILLed mid-performance and started again on the same port (empty: nothing saved):
  the owner's own listener hears every strike at once all along (the owner delivers before it
  relays), each process's players are told by ``health.redis`` that Redis was lost and is
  back, and the other process's listener ends with every strike once, in order, once the
  owner has added what it numbered meanwhile.
* An owner stalled past its lease while it had strikes queued: the other process takes the
  room and numbers them; nothing the stalled one numbered reaches the stream, its listener
  is closed with ``retracted`` (4410) and, reconnected, resyncs to the new owner's strikes."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, cast

import redis

from server.app import messages as M
from server.app.cluster.keys import RoomKeys

from .inprocess import engine_strike, serve, serve_with_engine
from .redis_server import RedisServer
from .test_cluster import eventually, heard, publish, resync_seqs, strike_seqs
from .wsclient import Peer


def link_of(health: dict[str, Any]) -> dict[str, Any]:
    redis_field: dict[str, Any] = health.get("redis") or {}
    return redis_field


def stream_of(url: str) -> list[tuple[int, str]]:
    """The room's stream: each entry's ``seq`` and the process that added it."""
    entries: Any = redis.Redis.from_url(url).xrange(RoomKeys("main").strikes)
    return [(int(f[b"seq"]), f[b"by"].decode()) for _id, f in entries]


def said(peer: Peer, connected: bool, lost_count: int, timeout_s: float = 15.0) -> dict[str, Any]:
    """The first ``health`` to ``peer`` saying Redis is (or is not) connected, after
    ``lost_count`` outages."""
    return peer.wait_for(
        "health",
        lambda m: (
            link_of(m).get("connected") is connected and link_of(m).get("lost_count") == lost_count
        ),
        timeout_s,
    )


def test_redis_killed_and_restarted_mid_performance(tmp_path: Path) -> None:
    folder = tmp_path / "redis"
    folder.mkdir()
    lease = {"redis_lease_s": 4.0}  # the outage is shorter than the lease: a owns on
    with (
        RedisServer(folder) as server,
        serve_with_engine(tmp_path / "a", redis_url=server.url, **lease) as a,
        serve(tmp_path / "b", redis_url=server.url, **lease) as b,
    ):
        assert a.call(lambda: a.room().owner) is not None
        la, lb = a.peer("listener"), b.peer("listener")
        pa, pb = a.peer("performer"), b.peer("performer")
        try:
            for p in (la, lb, pa, pb):
                p.wait_for("welcome")
            publish(a, 1, 10)
            for p in (la, lb):
                assert p.wait(heard(p, 10)), strike_seqs(p)
            said(pa, True, 0)  # the owner's engine's health, with each process's link
            said(pb, True, 0)

            server.kill()
            publish(a, 11, 20)  # numbered while Redis is down (the lease could be valid)
            assert la.wait(heard(la, 30)), strike_seqs(la)[-5:]
            assert strike_seqs(la) == list(range(1, 31))  # at once: not through Redis
            lost_a, lost_b = said(pa, False, 1), said(pb, False, 1)
            assert strike_seqs(lb) == list(range(1, 11))  # nothing reaches b meanwhile

            server.start()  # the same port, empty
            assert lb.wait(heard(lb, 30), 30.0), strike_seqs(lb)[-5:]
            assert strike_seqs(lb) == list(range(1, 31))  # every strike, once, in order
            assert la.of("strike") == lb.of("strike")  # the same texts
            back_a, back_b = said(pa, True, 1), said(pb, True, 1)
            assert link_of(back_a)["since"] >= link_of(lost_a)["since"]
            assert link_of(back_b)["since"] >= link_of(lost_b)["since"]
            assert server.starts == 2

            publish(a, 31, 2)  # and on it goes, through the new Redis
            for p in (la, lb):
                assert p.wait(heard(p, 32)), strike_seqs(p)[-5:]
                assert strike_seqs(p) == list(range(1, 33))
            assert resync_seqs(lb) == list(range(1, 33))
            # the stream restarted empty: what a added after, 11..32 (1..10 were lost with it)
            assert [seq for seq, _by in stream_of(server.url)] == list(range(11, 33))
            assert a.call(lambda: a.room().owner) is not None
        finally:
            for p in (la, lb, pa, pb):
                p.close()


def test_a_stalled_owner_whose_lease_was_taken_retracts(tmp_path: Path, redis_url: str) -> None:
    lease = {"redis_url": redis_url, "redis_lease_s": 1.5}
    with serve(tmp_path / "a", **lease) as a, serve(tmp_path / "b", **lease) as b:
        assert a.call(lambda: a.room().owner) is not None
        keys = RoomKeys("main")
        client = redis.Redis.from_url(redis_url)
        b_id = b.app.state.cluster.me
        la, lb = a.peer("listener"), b.peer("listener")
        try:
            for p in (la, lb):
                p.wait_for("welcome")
            publish(a, 1, 5)
            for p in (la, lb):
                assert p.wait(lambda p=p: strike_seqs(p) == [1, 2, 3, 4, 5])  # type: ignore[misc]

            def stall() -> None:
                """On a's loop: three strikes numbered (6, 7, 8, delivered to a's clients and
                queued for the stream), then the loop stalls until the lease has run out, b
                has taken the room and numbered 6, 7, 8 itself."""
                room = a.room()
                for i in range(100, 103):
                    room.publish_strike(engine_strike(1 + i % 55, 0.01 * i, i), "engine")
                deadline = time.monotonic() + 20.0
                while client.get(keys.owner) != b_id.encode():
                    assert time.monotonic() < deadline, "b did not take the room"
                    time.sleep(0.02)
                while b.call(lambda: b.room().fanout.relay) is None:
                    assert time.monotonic() < deadline, "b does not relay"
                    time.sleep(0.02)
                publish(b, 200, 3)
                while client.xlen(keys.strikes) < 8:
                    assert time.monotonic() < deadline, "b's strikes are not in the stream"
                    time.sleep(0.02)

            a.call(stall, timeout_s=30.0)
            # what a's listener saw: its own 6, 7, 8, then the close that retracts them
            assert la.wait_closed(15.0) == M.CLOSE_CODES["retracted"], la.close_reason
            assert strike_seqs(la) == list(range(1, 9))
            a_bells = [m["bell"] for m in la.of("strike")[5:]]
            assert a_bells == [1 + i % 55 for i in range(100, 103)]
            # b's listener: b's 6, 7, 8; the stream: a's 1..5, b's 6..8, none twice
            assert lb.wait(lambda: strike_seqs(lb) == list(range(1, 9)))
            b_strikes = lb.of("strike")[5:]
            assert [m["bell"] for m in b_strikes] == [1 + i % 55 for i in range(200, 203)]
            a_id = a.app.state.cluster.me
            assert stream_of(redis_url) == [(s, a_id) for s in range(1, 6)] + [
                (s, b_id) for s in range(6, 9)
            ]
            # a stepped down, its ring is the stream's again
            eventually(lambda: a.call(lambda: (a.room().owner, a.room().fanout.seq)) == (None, 8))
            share = a.app.state.cluster.shares["main"]
            assert a.call(lambda: share.retracted) == 3
            # a's listener reconnects: told the latest, it resyncs to the new owner's strikes
            la2 = a.peer("listener")
            try:
                assert la2.wait_for("welcome")["last_seq"] == 8
                la2.send({"type": "resync", "from_seq": 6})
                page = la2.wait_for("strikes", lambda m: m["from_seq"] == 6)
                assert page["strikes"] == b_strikes
                publish(b, 300, 1)
                for p in (la2, lb):
                    assert p.wait(heard(p, 9)), strike_seqs(p)
            finally:
                la2.close()
        finally:
            la.close()
            lb.close()


def test_an_outage_longer_than_the_lease(tmp_path: Path) -> None:
    """The owner numbers while its lease could be valid, then steps down and numbers nothing;
    Redis back, it takes the room first and adds what it had numbered."""
    folder = tmp_path / "redis"
    folder.mkdir()
    lease = {"redis_lease_s": 1.5}
    with (
        RedisServer(folder) as server,
        serve(tmp_path / "a", redis_url=server.url, **lease) as a,
        serve(tmp_path / "b", redis_url=server.url, **lease) as b,
    ):
        assert a.call(lambda: a.room().owner) is not None
        la, lb = a.peer("listener"), b.peer("listener")
        try:
            for p in (la, lb):
                p.wait_for("welcome")
            publish(a, 1, 3)
            for p in (la, lb):
                assert p.wait(heard(p, 3)), strike_seqs(p)

            def engine(first: int, n: int) -> int:
                """``n`` strikes from a's engine, as its link hands them over; a's number."""
                room = a.room()
                for i in range(first, first + n):
                    room._on_strike(cast(Any, engine_strike(1 + i % 55, 0.01 * i, i)), 0.0)
                return room.fanout.numbered

            server.kill()
            assert a.call(lambda: engine(10, 3)) == 6  # numbered: the lease could be valid
            assert la.wait(heard(la, 6)), strike_seqs(la)
            # past the lease: a steps down, and its engine's strikes are numbered no more
            eventually(lambda: a.call(lambda: a.room().fanout.relay) is None)
            assert a.call(lambda: a.room().owner) is None
            assert a.call(lambda: engine(20, 2)) == 6
            assert b.call(lambda: b.room().owner) is None  # b cannot take it: no Redis

            server.start()
            # a takes the room back first (b lets a lease pass) and adds 4, 5, 6
            assert lb.wait(heard(lb, 6), 30.0), strike_seqs(lb)
            assert strike_seqs(lb) == strike_seqs(la) == [1, 2, 3, 4, 5, 6]
            assert la.of("strike") == lb.of("strike")
            eventually(lambda: a.call(lambda: a.room().fanout.relay) is not None)
            assert b.call(lambda: b.room().owner) is None
            assert a.call(lambda: engine(30, 1)) == 7
            for p in (la, lb):
                assert p.wait(heard(p, 7)), strike_seqs(p)
                assert strike_seqs(p) == list(range(1, 8))
            assert la.close_code is None  # nothing retracted
        finally:
            la.close()
            lb.close()
