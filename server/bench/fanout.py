"""``carillon bench fanout``: strikes from one performer to many listeners, through the server.

One run starts ``carillon serve`` (its engine, and its viser scene unless ``viser=False``) on
loopback, then load generators as child processes (``python -m server.bench.fanout``): the
listeners, at most 500 a process, and the state viewers (teacher role, which gets the ~60 Hz
binary state stream) in one more. Once every client is welcomed, a performer in this process
plays a deterministic performance (``rate`` note-ons a second for ``seconds``, stepping through
the clavier with a stride coprime to its size, so no bell is struck twice in a row).

The clients are ``light`` (the default: websockets' sans-I/O protocol for the handshake and the
pongs, the server's frames read in ``data_received``, no task per connection) or ``asyncio``
(the websockets asyncio client, a task per connection, about twice the CPU a message). The
machine is shared: what a client spends is taken from the server it measures.

Every strike at every client is timed: its arrival on the client's ``time.monotonic()`` minus
its ``server_t`` (the server's ``time.monotonic()`` when it fanned the strike out; the clock is
shared by every process on the machine), so the latency is the fan-out's own: queues, sends,
the kernel's loopback, the client's receive. Each client checks its strikes by ``seq``: none may
be missing, none twice. CPU is read from ``/proc/<pid>/stat`` over the performance for the
server, the engine and the load generators (% of one core). Everything is bounded: at most
2000 listeners, 100 viewers, 120 s, loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from server.bench.children import (
    DRAIN_TIMEOUT_S,
    performance,
    performing,
    raise_open_files,
    serving,
    start_loads,
)

if TYPE_CHECKING:
    from server.tools.serve_process import ServeProcess

MAX_LISTENERS = 2000
MAX_VIEWERS = 100
MAX_SECONDS = 120.0
MAX_RATE = 50.0  # note-ons a second (the server's per-connection rate limit is 200)
CONNECT_CONCURRENCY = 64  # handshakes in flight per load process


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process (all its threads) so far, s."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine() -> str:
    """CPUs, CPU model, kernel and Python, for the record."""
    model = "unknown CPU"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.partition(":")[2].strip()
                break
    return (
        f"{os.cpu_count()} cpu, {model}; Linux {os.uname().release}; "
        f"Python {platform.python_version()}"
    )


def _pcts(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(values.max())}


def bench_fanout(
    listeners: int = 1000,
    viewers: int = 10,
    seconds: float = 20.0,
    rate: float = 8.0,
    viser: bool = True,
    client: str = "light",
    workers: int = 1,
    redis: str | None = None,
) -> dict[str, Any]:
    """One run: ``listeners`` and ``viewers`` connections, ``rate`` notes a second for
    ``seconds`` (s), the server with or without its viser scene, ``client`` one of
    ``CLIENTS``. Returns the figures: latencies in ms, CPU in % of one core, times in s.

    With ``redis`` (a URL), the server is ``workers`` processes sharing the room through it,
    and the same load is first run against one process without Redis, the peer measured in
    the same run: its figures are ``single_process``, and ``p99_ratio`` is the workers' p99
    over its."""

    if client not in CLIENTS:
        raise ValueError(f"client {client!r}: one of {', '.join(CLIENTS)}")
    if not (
        1 <= listeners <= MAX_LISTENERS
        and 0 <= viewers <= MAX_VIEWERS
        and 0 < seconds <= MAX_SECONDS
        and 0 < rate <= MAX_RATE
    ):
        raise ValueError(
            f"listeners 1..{MAX_LISTENERS}, viewers 0..{MAX_VIEWERS}, seconds "
            f"up to {MAX_SECONDS:g}, rate up to {MAX_RATE:g} notes a second"
        )
    if workers != 1 and redis is None:
        raise ValueError("workers above 1 share the room through Redis: give its URL")
    need = listeners + viewers + 512  # sockets, plus the server's own files and viser's
    single = None
    if redis is not None:
        with serving(viser, need) as server:
            single = asyncio.run(_drive(server, listeners, viewers, seconds, rate, client))
    with serving(viser, need, workers, redis) as server:
        result = asyncio.run(_drive(server, listeners, viewers, seconds, rate, client))
    result["viser"] = viser
    result["client"] = client
    result["workers"] = workers
    if single is not None:
        result["single_process"] = {k: single[k] for k in _PEER_KEYS}
        result["p99_ratio"] = result["latency_ms"]["p99"] / single["latency_ms"]["p99"]
    return result


# the peer's figures a run with workers reports beside its own
_PEER_KEYS = ("strikes", "delivered", "lost", "duplicated", "latency_ms", "server_cpu_pct")


def server_pids(pid: int) -> list[int]:
    """The server's processes: ``pid``, or with ``--workers`` its workers (its children that
    are ``carillon serve`` themselves; their engines are counted apart)."""
    kids = []
    for tid in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(k) for k in (tid / "children").read_text().split()]
    workers = [k for k in kids if b"serve" in Path(f"/proc/{k}/cmdline").read_bytes().split(b"\0")]
    return workers or [pid]


async def _drive(
    server: ServeProcess, listeners: int, viewers: int, seconds: float, rate: float, client: str
) -> dict[str, Any]:
    async with start_loads(server, listeners, viewers, client) as loads:
        async with performing(server) as performer:
            baseline = performer.baseline
            engine_pid = performer.welcome["engine"]["pid"]
            performer.hear()
            connect_s = await loads.connect()

            workers = {f"server{i}": p for i, p in enumerate(server_pids(server.proc.pid))}
            pids = {**workers, "engine": engine_pid, **loads.pids()}
            cpu0 = {k: cpu_s(p) for k, p in pids.items()}
            notes = performance(performer.keys, seconds, rate)
            t0 = await performer.play(notes)
            t1 = time.monotonic()
            cpu1 = {k: cpu_s(p) for k, p in pids.items()}
            final = performer.last_seq
        reports = await loads.results(final, t0, t1)
    cpu = {k: 100.0 * (cpu1[k] - cpu0[k]) / (t1 - t0) for k in pids}
    listen = [r for r in reports if r["role"] == "listener"]
    watch = [r for r in reports if r["role"] == "teacher"]

    def total(rs: list[dict[str, Any]], key: str) -> int:
        return sum(int(r[key]) for r in rs)

    def latencies(rs: list[dict[str, Any]]) -> np.ndarray:
        return np.asarray([x for r in rs for x in r["latency_ms"]], float)

    hz = [h for r in watch for h in r["frames_hz"]]
    return {
        "listeners": listeners,
        "viewers": viewers,
        "seconds": seconds,
        "rate": rate,
        "notes": len(notes),
        "strikes": final - baseline,
        "delivered": total(listen, "delivered"),
        "lost": total(listen, "lost"),
        "duplicated": total(listen, "duplicated"),
        "latency_ms": _pcts(latencies(listen)),
        "viewer_delivered": total(watch, "delivered"),
        "viewer_lost": total(watch, "lost"),
        "viewer_duplicated": total(watch, "duplicated"),
        "viewer_latency_ms": _pcts(latencies(watch)),
        "viewer_frames_hz": float(np.mean(hz)) if hz else math.nan,
        "viewer_frames_hz_min": float(np.min(hz)) if hz else math.nan,
        "closed_early": total(reports, "closed_early"),
        "server_cpu_pct": sum(cpu[k] for k in workers),
        "server_cpu_pct_each": [cpu[k] for k in workers],
        "engine_cpu_pct": cpu["engine"],
        "clients_cpu_pct": sum(v for k, v in cpu.items() if k.startswith("client")),
        "client_processes": len(loads),
        "connect_s": connect_s,
        "performance_s": t1 - t0,
        "machine": machine(),
    }


# --- the load, run as a child process ---------------------------------------------------------
class _Client:
    """One connection's tally: strike numbers and latencies, state-frame arrivals."""

    def __init__(self) -> None:
        self.baseline: int | None = None  # the welcome's last_seq
        self.welcomed = asyncio.Event()
        self.seqs: list[int] = []
        self.latency_ms: list[float] = []
        self.frames: list[float] = []
        self.closed_early = False
        self.caught_up = asyncio.Event()
        self.final = sys.maxsize

    def text(self, raw: bytes, now: float) -> None:
        if raw.startswith(b'{"type":"strike"'):  # (``messages.dumps``: compact, in order)
            i = raw.index(b',"seq":') + 7
            j = raw.index(b',"server_t":', i)
            seq = int(raw[i:j])
            server_t = float(raw[j + 12 : raw.index(b",", j + 12)])
            self.seqs.append(seq)
            self.latency_ms.append((now - server_t) * 1e3)
            if seq >= self.final:
                self.caught_up.set()
            return
        msg = json.loads(raw)
        kind = msg["type"]
        if kind == "strike":
            seq = msg["seq"]
            self.seqs.append(seq)
            self.latency_ms.append((now - msg["server_t"]) * 1e3)
            if seq >= self.final:
                self.caught_up.set()
        elif kind == "welcome":
            self.baseline = int(msg["last_seq"])
            self.welcomed.set()

    def ended(self, stopping: bool) -> None:
        if not stopping:
            self.closed_early = True
        self.welcomed.set()
        self.caught_up.set()

    def report(self, final: int, t0: float, t1: float) -> tuple[int, int, int, float]:
        """(delivered, lost, duplicated, state frames a second over [t0, t1])."""
        got = set(self.seqs)
        first = final if self.baseline is None else self.baseline
        lost = len(set(range(first + 1, final + 1)) - got)
        frames = sum(1 for t in self.frames if t0 <= t <= t1)
        return len(got), lost, len(self.seqs) - len(got), frames / (t1 - t0)


async def _asyncio_client(url: str, origin: str, tally: _Client, stop: asyncio.Event) -> None:
    """A connection through the ``websockets`` asyncio client (a task per connection)."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed
    from websockets.typing import Origin

    monotonic = time.monotonic
    try:
        async with connect(
            url,
            origin=Origin(origin),
            compression=None,
            proxy=None,
            max_size=1 << 22,
            ping_interval=None,
            open_timeout=120,
            close_timeout=2,
        ) as ws:
            while True:
                raw = await ws.recv(decode=False)  # (text stays bytes, as in the other client)
                now = monotonic()
                if raw.startswith(b"{"):
                    tally.text(raw, now)
                else:
                    tally.frames.append(now)
    except (ConnectionClosed, OSError):
        pass
    finally:
        tally.ended(stop.is_set())


class _LightClient(asyncio.Protocol):
    """A lighter stand-in for a browser: the ``websockets`` sans-I/O protocol writes the
    handshake request and checks the response (and masks the pongs), and the server's frames
    (unmasked, unfragmented: RFC 6455 section 5.2) are read here, in ``data_received``, with no
    task to wake. The machine is shared with the server: a cheaper client measures it better."""

    def __init__(self, url: str, origin: str, tally: _Client, stop: asyncio.Event) -> None:
        from websockets.client import ClientProtocol
        from websockets.typing import Origin
        from websockets.uri import parse_uri

        self.ws = ClientProtocol(parse_uri(url), origin=Origin(origin), max_size=1 << 22)
        self.tally = tally
        self.stop = stop
        self.transport: asyncio.Transport | None = None
        self.head = b""  # the handshake response, until it is whole
        self.open = False
        self.rest = b""  # the start of a frame not yet whole

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # (uvloop's is no subclass)
        self.ws.send_request(self.ws.connect())
        self.transport.write(b"".join(self.ws.data_to_send()))

    def data_received(self, data: bytes) -> None:
        now = time.monotonic()
        if not self.open:
            self.head += data
            end = self.head.find(b"\r\n\r\n")
            if end < 0:
                return
            self.ws.receive_data(self.head[: end + 4])
            self.ws.events_received()
            if self.ws.handshake_exc is not None:
                self._fail()
                return
            self.open, data, self.head = True, self.head[end + 4 :], b""
        buf = self.rest + data if self.rest else data
        pos, n = 0, len(buf)
        while n - pos >= 2:
            first, length, start = buf[pos], buf[pos + 1], pos + 2
            if length & 0x80 or not first & 0x80:  # masked or fragmented: not from a server
                self._fail()
                return
            if length == 126:
                length, start = int.from_bytes(buf[pos + 2 : pos + 4]), pos + 4
            elif length == 127:
                length, start = int.from_bytes(buf[pos + 2 : pos + 10]), pos + 10
            if start + length > n:
                break
            opcode, payload = first & 0x0F, buf[start : start + length]
            if opcode == 1:
                self.tally.text(payload, now)
            elif opcode == 2:
                self.tally.frames.append(now)
            elif opcode == 9:
                self.ws.send_pong(payload)
                self._flush()
            elif opcode == 8:
                self._fail()
                return
            pos = start + length
        self.rest = buf[pos:]

    def _flush(self) -> None:
        out = self.ws.data_to_send()
        if out and self.transport is not None:
            self.transport.write(b"".join(out))

    def _fail(self) -> None:
        if self.transport is not None:
            self.transport.close()
        self.tally.ended(self.stop.is_set())

    def connection_lost(self, exc: Exception | None) -> None:
        self.tally.ended(self.stop.is_set())


async def _light_client(url: str, origin: str, tally: _Client, stop: asyncio.Event) -> None:
    from urllib.parse import urlparse

    u = urlparse(url)
    loop = asyncio.get_running_loop()
    try:
        await loop.create_connection(
            lambda: _LightClient(url, origin, tally, stop), u.hostname or "127.0.0.1", u.port or 80
        )
    except OSError:
        tally.ended(False)


CLIENTS = {"light": _light_client, "asyncio": _asyncio_client}


async def _load(role: str, count: int, url: str, origin: str, kind: str) -> None:
    loop = asyncio.get_running_loop()

    async def line() -> list[str]:
        text: str = await loop.run_in_executor(None, sys.stdin.readline)
        return text.split()

    print("started", flush=True)
    if await line() != ["connect"]:
        return
    tallies = [_Client() for _ in range(count)]
    gate = asyncio.Semaphore(CONNECT_CONCURRENCY)
    stop = asyncio.Event()
    client = CLIENTS[kind]

    async def one(tally: _Client) -> None:
        async with gate:
            opening = asyncio.ensure_future(client(url, origin, tally, stop))
            await tally.welcomed.wait()
        await opening

    started = time.monotonic()
    tasks = [asyncio.create_task(one(t)) for t in tallies]
    await asyncio.wait_for(asyncio.gather(*(t.welcomed.wait() for t in tallies)), 300.0)
    gc.freeze()  # what the connections hold is old now: keep collections short
    print(f"ready {time.monotonic() - started:.3f}", flush=True)
    word, final, t0, t1 = await line()
    assert word == "stop"
    for t in tallies:
        t.final = int(final)
        if t.baseline is None or t.baseline >= t.final or (t.seqs and max(t.seqs) >= t.final):
            t.caught_up.set()
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(
            asyncio.gather(*(t.caught_up.wait() for t in tallies)), DRAIN_TIMEOUT_S
        )
    stop.set()
    figures = [t.report(int(final), float(t0), float(t1)) for t in tallies]
    result = {
        "role": role,
        "clients": count,
        "delivered": sum(f[0] for f in figures),
        "lost": sum(f[1] for f in figures),
        "duplicated": sum(f[2] for f in figures),
        "closed_early": sum(t.closed_early for t in tallies),
        "frames_hz": [round(f[3], 3) for f in figures],
        "latency_ms": [round(x, 4) for t in tallies for x in t.latency_ms],
    }
    print("result " + json.dumps(result), flush=True)
    for task in tasks:
        task.cancel()


def _main() -> None:
    p = argparse.ArgumentParser(
        prog="python -m server.bench.fanout", description="the load of `carillon bench fanout`"
    )
    p.add_argument("--clients", type=int, required=True)
    p.add_argument("--role", choices=("listener", "teacher"), required=True)
    p.add_argument("--url", required=True, help="ws://127.0.0.1:PORT/ws/ROOM?token=T")
    p.add_argument("--origin", required=True)
    p.add_argument("--client", choices=tuple(CLIENTS), default="asyncio")
    a = p.parse_args()
    if not 1 <= a.clients <= MAX_LISTENERS:
        p.error(f"--clients 1..{MAX_LISTENERS}")
    if not a.url.startswith("ws://127.0.0.1:"):
        p.error("loopback only: --url ws://127.0.0.1:PORT/...")
    raise_open_files(a.clients + 256)
    try:
        import uvloop  # a lighter load generator leaves more of the machine to the server
    except ImportError:
        asyncio.run(_load(a.role, a.clients, a.url, a.origin, a.client))
    else:
        uvloop.run(_load(a.role, a.clients, a.url, a.origin, a.client))
    sys.stdout.flush()
    os._exit(0)  # no orderly close of every connection: the figures are out


if __name__ == "__main__":
    _main()
