"""Rooms shared by two server processes through a real Redis (``server.app.cluster``): two
apps in this process (each its own uvicorn, loop and port, ``tests/server/inprocess.py``), one
``redis-server`` of the test's own. Listeners on both hear every strike of the owner's engine
once and in order; a performer on the other process plays the owner's engine; the owner stops
and the other takes the room, its engine starts there and nothing is lost or numbered twice;
a process whose lease is taken stops relaying; a Redis that does not answer stops
``carillon serve`` at start, naming it."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import httpx
import redis

from server.app.cluster.keys import RoomKeys
from server.tools.serve_process import ServeProcess

from .inprocess import Site, engine_strike, serve, serve_with_engine
from .redis_server import free_port
from .serving import SECRET, peer, play, tracebacks
from .wsclient import Peer

LEASE_S = 1.5  # a lease of a second and a half: a takeover in a few
ROOT = Path(__file__).resolve().parents[2]


def shared(redis_url: str) -> dict[str, Any]:
    return {"redis_url": redis_url, "redis_lease_s": LEASE_S}


def strike_seqs(peer: Peer) -> list[int]:
    return [m["seq"] for m in peer.of("strike")]


def heard(peer: Peer, seq: int) -> Callable[[], bool]:
    return lambda: seq in strike_seqs(peer)


def publish(site: Site, first: int, n: int) -> None:
    """``n`` strikes as the owner's engine link delivers them (engine seq from ``first``)."""

    def go() -> None:
        room = site.room()
        for i in range(first, first + n):
            room.publish_strike(engine_strike(1 + i % 55, 0.01 * i, i), "engine")

    site.call(go)


def eventually(check: Callable[[], bool], timeout_s: float = 15.0) -> None:
    """Until ``check()`` holds (a key set, a task's state seen): polled, bounded."""
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "not within the time given"
        time.sleep(0.02)


def resync_seqs(peer: Peer, from_seq: int = 1) -> list[int]:
    peer.send({"type": "resync", "from_seq": from_seq})
    page = peer.wait_for("strikes", lambda m: m["from_seq"] == from_seq)
    return [s["seq"] for s in page["strikes"]]


def test_listeners_on_two_processes_hear_every_strike_once_in_order(
    tmp_path: Path, redis_url: str
) -> None:
    with (
        serve(tmp_path / "a", **shared(redis_url)) as a,
        serve(tmp_path / "b", **shared(redis_url)) as b,
    ):
        owner = a.call(lambda: a.room().owner)
        assert owner is not None and b.call(lambda: b.room().owner) is None
        la, lb = a.peer("listener"), b.peer("listener")
        try:
            for p in (la, lb):
                assert p.wait_for("welcome")["engine"]["owner"] == owner
            publish(a, 1, 200)
            publish(a, 201, 1)  # the last: after it, nothing more is on its way
            for p in (la, lb):
                assert p.wait(heard(p, 201)), strike_seqs(p)[-5:]
                assert strike_seqs(p) == list(range(1, 202))
            assert la.of("strike") == lb.of("strike")  # the same texts everywhere
            # the resync rings are the stream's: the same answer on both
            assert resync_seqs(la) == resync_seqs(lb) == list(range(1, 202))[:256]
            # a listener of a process started late: the ring seeded from the stream's tail
            with serve(tmp_path / "c", **shared(redis_url)) as c:
                lc = c.peer("listener")
                try:
                    assert lc.wait_for("welcome")["last_seq"] == 201
                    assert resync_seqs(lc, 150) == list(range(150, 202))
                finally:
                    lc.close()
        finally:
            la.close()
            lb.close()


def test_a_performer_on_the_other_process_plays_the_owners_engine(
    tmp_path: Path, redis_url: str
) -> None:
    with (
        serve_with_engine(tmp_path / "a", **shared(redis_url)) as a,
        serve(tmp_path / "b", **shared(redis_url)) as b,
    ):
        assert a.call(lambda: a.room().owner) is not None
        listener_a = a.peer("listener")
        performer_b, teacher_b = b.peer("performer"), b.peer("teacher")
        try:
            welcome = performer_b.wait_for("welcome")
            assert welcome["engine"]["connected"] and welcome["engine"]["owner"] == a.call(
                lambda: a.room().owner
            )
            play(performer_b, 4)
            heard = listener_a.wait_for("strike", lambda m: m["bell"] == 4, timeout_s=30.0)
            assert heard["source"] == "engine" and heard["velocity_m_s"] > 0.3
            assert performer_b.wait_for("strike", lambda m: m["seq"] == heard["seq"]) == heard
            # the owner's state frames reach the other process's viewers, and its broadcasts
            assert teacher_b.wait(lambda: len(teacher_b.frames) >= 3)
            teacher_b.send({"type": "cue", "kind": "tick"})
            assert performer_b.wait_for("cue", lambda m: bool(m.get("announce")))["by"] == "teacher"
            assert performer_b.wait_for("cue", lambda m: not m.get("announce"))["t"] > 0
            # a refusal that needs no engine (a bell the profile lacks) is answered where it is sent
            performer_b.send({"type": "force", "bell": 99, "action": "press", "force_n": 10.0})
            assert performer_b.wait_for("error")["in_reply_to"] == "force"
        finally:
            for p in (listener_a, performer_b, teacher_b):
                p.close()


def test_the_owner_stops_and_the_other_process_takes_the_room(
    tmp_path: Path, redis_url: str
) -> None:
    with ExitStack() as stack:
        first = ExitStack()
        a = first.enter_context(serve(tmp_path / "a", **shared(redis_url)))
        stack.callback(first.close)
        b = stack.enter_context(serve(tmp_path / "b", spawn_engines=True, **shared(redis_url)))
        assert a.call(lambda: a.room().owner) is not None
        assert b.call(lambda: b.room().engine_link.process) is None  # no engine but the owner's
        listener = b.peer("listener")
        stack.callback(listener.close)
        listener.wait_for("welcome")
        publish(a, 1, 5)
        assert listener.wait(lambda: strike_seqs(listener) == [1, 2, 3, 4, 5])
        first.close()  # a clean stop: the lease is released
        # b takes the room and starts its engine, from the room's profile
        b.run(lambda: b.room().engine_link.wait_ready(60.0), timeout_s=70.0)
        me = b.call(lambda: b.room().owner)
        assert me is not None
        client = redis.Redis.from_url(redis_url)
        assert client.get(RoomKeys("main").owner) == me.encode()
        performer = b.peer("performer")
        stack.callback(performer.close)
        play(performer, 4)  # the new owner's engine numbers on: seq 6
        struck = listener.wait_for("strike", lambda m: m["seq"] == 6, timeout_s=30.0)
        assert struck["bell"] == 4 and struck["source"] == "engine"
        publish(b, 1000, 2)
        assert listener.wait(lambda: 8 in strike_seqs(listener))
        assert strike_seqs(listener) == list(range(1, 9))  # none lost, none twice
        assert resync_seqs(listener) == list(range(1, 9))
        engine = b.call(lambda: b.room().engine_link.process)
        assert engine is not None and b.call(lambda: (engine.starts, engine.exits)) == (1, [])


def test_a_process_whose_lease_is_taken_stops_its_engine(tmp_path: Path, redis_url: str) -> None:
    with (
        serve(tmp_path / "a", spawn_engines=True, **shared(redis_url)) as a,
        serve(tmp_path / "b", **shared(redis_url)) as b,
    ):
        engine = a.call(lambda: a.room().engine_link.process)
        assert engine is not None and engine.proc is not None  # a owns the room, its engine up
        listener = b.peer("listener")
        try:
            listener.wait_for("welcome")
            publish(a, 1, 3)
            assert listener.wait(lambda: strike_seqs(listener) == [1, 2, 3])
            # another holder (a stalled owner's lease expired and was taken): a finds it at its
            # next renewal, steps down and stops its engine
            client = redis.Redis.from_url(redis_url)
            client.set(RoomKeys("main").owner, "someone-else", px=60_000)
            eventually(lambda: a.call(lambda: a.room().owner) is None)
            assert a.call(lambda: a.room().fanout.relay) is None
            eventually(lambda: a.call(lambda: bool(engine.exits)))  # stopped, not restarted
            assert a.call(lambda: (engine.starts, engine._stopping)) == (1, True)
            # the holder goes: one of the two takes the room, and numbers on from 3
            client.delete(RoomKeys("main").owner)
            eventually(lambda: client.get(RoomKeys("main").owner) not in (None, b"someone-else"))
            owner = a if a.call(lambda: a.room().owner) is not None else b
            eventually(lambda: owner.call(lambda: owner.room().fanout.relay) is not None)
            publish(owner, 100, 2)
            assert listener.wait(lambda: strike_seqs(listener) == [1, 2, 3, 4, 5])
        finally:
            listener.close()


def test_fenced_publish_adds_nothing_without_the_lease(tmp_path: Path, redis_url: str) -> None:
    """Strikes a process queued before it lost the room are not added to the stream."""
    with serve(tmp_path / "a", **shared(redis_url)) as a:
        client = redis.Redis.from_url(redis_url)
        key = RoomKeys("main")
        share = a.app.state.cluster.shares["main"]

        def lose_and_publish() -> None:
            a.room().publish_strike(engine_strike(1, 0.0, 1), "engine")  # queued, not sent

        client.set(key.owner, "someone-else", px=60_000)
        a.call(lose_and_publish)
        eventually(lambda: a.call(lambda: a.room().owner) is None)
        assert client.xlen(key.strikes) == 0
        assert a.run(lambda: asyncio.sleep(0, result=share.owning)) is False


def test_sigkill_of_the_owning_process(tmp_path: Path, redis_url: str) -> None:
    """Two real ``carillon serve --redis``: the owner is killed mid-performance, the other
    owns the room within a few leases, its engine plays on, numbered on from the stream; the
    recording the owner was making goes on there under its id, and has both strikes."""
    flags = ("--no-realtime", "--no-viser", "--redis", redis_url, "--redis-lease-s", "2")
    with ServeProcess(tmp_path / "a", *flags, secret=SECRET) as a:
        with ServeProcess(tmp_path / "b", *flags, secret=SECRET) as b:
            client = redis.Redis.from_url(redis_url)
            listener = peer(b, "listener")
            player_a = peer(a, "performer")
            try:
                assert listener.wait_for("welcome")["engine"]["connected"]
                player_a.send({"type": "recording", "action": "start", "title": "killed"})
                rec = player_a.wait_for("recording", lambda m: m["state"] == "recording")
                eventually(lambda: client.exists(RoomKeys("main").recording) == 1)
                play(player_a, 4)
                assert listener.wait_for("strike", timeout_s=30.0)["seq"] == 1
                owner_a = client.get(RoomKeys("main").owner)
                a.kill()  # SIGKILL: no release, the lease runs out
                player_b = peer(b, "performer")
                try:  # once b owns the room and its engine is up, a note is heard
                    eventually(
                        lambda: client.get(RoomKeys("main").owner) not in (None, owner_a), 20.0
                    )
                    player_b.wait_for("engine", lambda m: bool(m["connected"]), timeout_s=60.0)
                    play(player_b, 10)
                    struck = listener.wait_for("strike", lambda m: m["bell"] == 10, 30.0)
                    player_b.send({"type": "recording", "action": "stop"})
                    stopped = player_b.wait_for("recording", lambda m: m["state"] == "stopped")
                    assert stopped["id"] == rec["id"]
                finally:
                    player_b.close()
                assert struck["seq"] == 2 and struck["source"] == "engine"
                assert strike_seqs(listener) == [1, 2]
                assert resync_seqs(listener) == [1, 2]
                auth = {"Authorization": f"Bearer {b.token('performer')}"}
                url = f"{b.base_url}/api/recordings/{rec['id']}"
                eventually(  # (committed by the writer thread within its interval)
                    lambda: httpx.get(url, headers=auth).json()["status"] == "stopped"
                )
                got = httpx.get(f"{url}/strikes", headers=auth).json()
                assert [(s["seq"], s["bell"]) for s in got] == [
                    (1, 4),
                    (2, 10),
                ]
            finally:
                listener.close()
                player_a.close()
        assert not tracebacks(b), b.stderr_lines[-40:]


def test_serve_exits_when_redis_does_not_answer(tmp_path: Path) -> None:
    url = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--redis", url, "--port", "0", "--no-viser"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, (done.returncode, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"carillon: error: cannot reach Redis at {url}: "
    ), lines
    assert not (tmp_path / "data").exists()  # nothing was started
