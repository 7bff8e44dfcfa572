"""``carillon serve --workers 2 --redis``: two real server processes listening on one port
(``server/cli/workers.py``), sharing the room through a ``redis-server`` of the test's own.
Listeners land on both workers and hear every strike once, in order; the worker that owns the
room is SIGKILLed, the other takes the room, a new worker is started in its place, the listeners
that were cut reconnect and resync with nothing lost or doubled; SIGTERM stops them all."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import redis

from server.app.cluster.keys import RoomKeys
from server.bench.fanout import server_pids
from server.tools.serve_process import ServeProcess

from .serving import SECRET, peer, play, tracebacks
from .test_cluster import eventually, heard, resync_seqs, strike_seqs
from .wsclient import Peer

MAX_LISTENERS = 40  # connections tried until both workers hold one (the kernel spreads them)


def established(pid: int, port: int) -> int:
    """The TCP connections on local ``port`` that process ``pid`` holds, established."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    count = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for row in Path(table).read_text().splitlines()[1:]:
            f = row.split()
            if int(f[1].rsplit(":", 1)[1], 16) == port and f[3] == "01" and f[9] in inodes:
                count += 1
    return count


def struck(bell: int) -> Callable[[dict[str, Any]], bool]:
    return lambda m: bool(m["bell"] == bell)


def test_two_workers_share_the_port_and_the_room_and_a_dead_one_is_replaced(
    tmp_path: Path, redis_url: str
) -> None:
    flags = ("--no-realtime", "--no-viser", "--redis", redis_url, "--redis-lease-s", "1.5")
    with ServeProcess(tmp_path / "data", *flags, "--workers", "2", secret=SECRET) as server:
        port = int(server.base_url.rsplit(":", 1)[1])
        workers = server_pids(server.proc.pid)
        assert len(workers) == 2 and server.proc.pid not in workers
        listeners: list[Peer] = []
        try:
            while not all(established(w, port) for w in workers):
                assert len(listeners) < MAX_LISTENERS, "every connection went to one worker"
                listeners.append(peer(server, "listener"))
                listeners[-1].wait_for("welcome")
            on = {w: established(w, port) for w in workers}
            performer = peer(server, "performer")
            welcome = performer.wait_for("welcome")
            base = welcome["last_seq"]
            assert welcome["engine"]["connected"], welcome["engine"]
            owner = welcome["engine"]["owner"]
            owner_pid = int(owner.split(":")[1])
            assert owner_pid in workers, (owner, workers)
            for bell in (4, 10, 20):
                play(performer, bell)
                performer.wait_for("strike", struck(bell), 30.0)
            first = performer.of("strike")[-1]["seq"]
            for listener in listeners:  # on either worker: every strike, once, in order
                assert listener.wait(heard(listener, first), 10.0)
                assert strike_seqs(listener) == list(range(base + 1, first + 1))
            performer.close()

            # the owner's worker dies: its listeners are cut, the other worker takes the room
            client = redis.Redis.from_url(redis_url)
            os.kill(owner_pid, signal.SIGKILL)
            eventually(lambda: sum(p.closed.is_set() for p in listeners) >= on[owner_pid])
            cut = [p for p in listeners if p.closed.is_set()]
            kept = [p for p in listeners if not p.closed.is_set()]
            assert len(cut) == on[owner_pid] and len(kept) == len(listeners) - len(cut), on
            eventually(lambda: client.get(RoomKeys("main").owner) not in (None, owner.encode()))
            performer = peer(server, "performer")
            performer.wait_for("engine", lambda m: bool(m["connected"]), timeout_s=60.0)
            play(performer, 30)
            last = performer.wait_for("strike", lambda m: m["bell"] == 30, 30.0)["seq"]
            assert last == first + 1  # numbered on from the stream: none given twice
            performer.close()
            for listener in kept:
                assert listener.wait(heard(listener, last), 10.0)
                assert strike_seqs(listener) == list(range(base + 1, last + 1))
            for listener in cut:  # back on whichever worker the kernel gives: resync
                gone = strike_seqs(listener)
                assert gone == list(range(base + 1, base + 1 + len(gone)))
                again = peer(server, "listener")
                listeners.append(again)
                assert again.wait_for("welcome")["last_seq"] == last
                missed = resync_seqs(again, base + 1 + len(gone))
                assert gone + missed == list(range(base + 1, last + 1))

            # the supervisor started another worker in the dead one's place
            eventually(lambda: len(server_pids(server.proc.pid)) == 2, 60.0)
            assert owner_pid not in server_pids(server.proc.pid)
            assert any("starting another" in line for line in server.stderr_lines)
        finally:
            for listener in listeners:
                listener.close()
        alive = server_pids(server.proc.pid)
        assert server.stop(30.0) == 0  # SIGTERM: every worker stopped, status 0
    for pid in alive:  # no worker outlives the command
        assert (
            not Path(f"/proc/{pid}").exists()
            or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
        ), pid
    assert not tracebacks(server), server.stderr_lines[-40:]
