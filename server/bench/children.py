"""What the load benchmarks share: start the children, wait until each is ready, play the
performance.

``serving`` starts ``carillon serve`` (``server.tools.serve_process.ServeProcess``) in a fresh
directory, allowed the open files the run needs. ``start_loads`` starts the load generators
(``python -m server.bench.fanout``: the listeners, at most ``LISTENERS_PER_PROCESS`` a process,
and the state viewers in one more), each spoken to in lines on its stdin and stdout: ``started``
once it runs, ``connect`` → ``ready`` once its clients are welcomed, ``stop`` → ``result`` (its
tally as JSON); they are stopped when the block ends. ``performing`` connects the performer of
this process (welcomed, its state stream off), which hears its own strikes and plays
``performance``: note-ons at their times, then the settle until no strike has come for
``QUIET_S`` (at most ``SETTLE_MAX_S``). Used by ``bench fanout``, ``bench soak`` and ``bench
sound``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import resource
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from websockets.asyncio.client import ClientConnection, connect

    from server.tools.serve_process import ServeProcess

LOAD_MODULE = "server.bench.fanout"  # the load generators' entry point (``_main``)
LISTENERS_PER_PROCESS = 500  # past this, a second load process (the machine has few cores)
STRIDE = 17  # steps through the clavier; coprime to the key counts of the shipped profiles
QUIET_S = 1.0  # after the last note: no new strike for this long ends the performance
SETTLE_MAX_S = 10.0
DRAIN_TIMEOUT_S = 20.0  # for every client to have the last strike once the performer has it
STARTED_TIMEOUT_S = 60.0
READY_TIMEOUT_S = 300.0


def performance(keys: list[int], seconds: float, rate: float) -> list[tuple[float, int, int]]:
    """The performer's note-ons: (time from the start, s; written key; velocity 40–119)."""
    stride = STRIDE if math.gcd(STRIDE, len(keys)) == 1 else 1
    return [
        (k / rate, keys[(k * stride) % len(keys)], 40 + (k * 37) % 80)
        for k in range(int(seconds * rate))
    ]


# --- carillon serve ---------------------------------------------------------------------------
def open_files_limit(pid: int) -> int:
    """A process's soft limit on open files."""
    for line in Path(f"/proc/{pid}/limits").read_text().splitlines():
        if line.startswith("Max open files"):
            soft = line.split()[3]
            return sys.maxsize if soft == "unlimited" else int(soft)
    raise RuntimeError(f"no open-file limit in /proc/{pid}/limits")


def raise_open_files(need: int) -> int:
    """Raise this process's soft open-file limit to ``need`` (children inherit it)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < need:
        if hard != resource.RLIM_INFINITY and hard < need:
            raise RuntimeError(f"{need} open files needed, the hard limit is {hard}")
        resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))
        soft = need
    return int(soft)


@contextlib.contextmanager
def serving(
    viser: bool = False, need: int = 0, workers: int = 1, redis: str | None = None
) -> Iterator[ServeProcess]:
    """A ``carillon serve --no-realtime`` (``--no-viser`` unless ``viser``; ``--workers``
    processes sharing rooms through ``--redis`` if given) in a fresh directory, ready; allowed
    ``need`` open files if given (this process's limit raised first: the server inherits it)."""
    from server.tools.serve_process import ServeProcess

    if need:
        raise_open_files(need)
    extra = ["--no-realtime", *(() if viser else ("--no-viser",))]
    if redis is not None:
        extra += ["--redis", redis, "--workers", str(workers)]
    with (
        tempfile.TemporaryDirectory() as tmp,
        ServeProcess(Path(tmp), *extra) as server,
    ):
        if need and open_files_limit(server.proc.pid) < need:
            raise RuntimeError(
                f"the server may open {open_files_limit(server.proc.pid)} files, {need} are needed"
            )
        yield server


# --- the load processes -----------------------------------------------------------------------
class LoadProcess:
    """A load process, spoken to in lines on its stdin and stdout."""

    def __init__(self, proc: asyncio.subprocess.Process, role: str, count: int) -> None:
        self.proc = proc
        self.role = role
        self.count = count

    @classmethod
    async def start(cls, role: str, count: int, url: str, origin: str, client: str) -> LoadProcess:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            LOAD_MODULE,
            "--clients",
            str(count),
            "--role",
            role,
            "--url",
            url,
            "--origin",
            origin,
            "--client",
            client,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            limit=1 << 28,
        )
        return cls(proc, role, count)

    def say(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"{line}\n".encode())

    async def expect(self, word: str, timeout_s: float) -> list[str]:
        assert self.proc.stdout is not None
        line = await asyncio.wait_for(self.proc.stdout.readline(), timeout_s)
        parts = line.decode().split(" ", 1)
        if parts[0].strip() != word:
            raise RuntimeError(
                f"load process ({self.role}): expected {word!r}, got "
                f"{line[:200]!r} (exit {self.proc.returncode})"
            )
        return [p.strip() for p in parts[1:]]

    async def stop(self) -> None:
        if self.proc.returncode is None:
            self.proc.kill()
        await self.proc.wait()


class Loads:
    """The load processes of one run, started (see ``start_loads``)."""

    def __init__(self, children: list[LoadProcess]) -> None:
        self.children = children

    def __len__(self) -> int:
        return len(self.children)

    def pids(self) -> dict[str, int]:
        """``client0``, ``client1``, ...: each load process's pid."""
        return {f"client{i}": c.proc.pid for i, c in enumerate(self.children)}

    async def connect(self) -> float:
        """Every load process connects its clients; the seconds until all are welcomed."""
        connecting = time.monotonic()
        for c in self.children:
            c.say("connect")
        for c in self.children:
            await c.expect("ready", READY_TIMEOUT_S)
        return time.monotonic() - connecting

    async def results(self, final: int, t0: float, t1: float) -> list[dict[str, Any]]:
        """Tell the load processes the last strike and the measured span; their reports."""
        for c in self.children:
            c.say(f"stop {final} {t0!r} {t1!r}")
        reports = []
        for c in self.children:
            (text,) = await c.expect("result", DRAIN_TIMEOUT_S + 60.0)
            reports.append(json.loads(text))
        for c in self.children:
            await asyncio.wait_for(c.proc.wait(), 30.0)
        return reports


def shares(listeners: int) -> list[int]:
    """The listeners of each load process: as even as may be, at most
    ``LISTENERS_PER_PROCESS`` each."""
    procs = max(1, math.ceil(listeners / LISTENERS_PER_PROCESS))
    return [listeners // procs + (1 if i < listeners % procs else 0) for i in range(procs)]


@contextlib.asynccontextmanager
async def start_loads(
    server: ServeProcess, listeners: int, viewers: int, client: str
) -> AsyncIterator[Loads]:
    """The load processes of ``listeners`` listeners and ``viewers`` viewers (teacher role)
    started, each said ``started``; killed when the block ends."""
    children: list[LoadProcess] = []
    try:
        for n in shares(listeners):
            children.append(
                await LoadProcess.start(
                    "listener", n, server.ws_url("listener"), server.origin, client
                )
            )
        if viewers:
            children.append(
                await LoadProcess.start(
                    "teacher", viewers, server.ws_url("teacher"), server.origin, client
                )
            )
        for c in children:
            await c.expect("started", STARTED_TIMEOUT_S)
        yield Loads(children)
    finally:
        for c in children:
            await c.stop()


# --- the performer ----------------------------------------------------------------------------
def connect_as(server: ServeProcess, role: str) -> connect:
    """A WebSocket to the server's room ``main`` as ``role`` (not yet opened: ``async
    with``)."""
    from websockets.asyncio.client import connect
    from websockets.typing import Origin

    return connect(
        server.ws_url(role),
        origin=Origin(server.origin),
        compression=None,
        proxy=None,
        max_size=1 << 22,
    )


class Performer:
    """The performer's connection: its welcome, the strikes it hears (how many, the newest
    number, when it came), the notes it plays."""

    def __init__(self, ws: ClientConnection, welcome: dict[str, Any]) -> None:
        self.ws = ws
        self.welcome = welcome
        self.baseline = int(welcome["last_seq"])
        self.keys: list[int] = [b["key_midi"] for b in welcome["instrument"]["bells"]]
        self.heard = 0
        self.last_seq = self.baseline
        self.last_at = time.monotonic()
        self._hearing: asyncio.Task[None] | None = None

    def hear(self) -> None:
        """From now on, every message to the performer is read here (its strikes tallied)."""
        self._hearing = asyncio.create_task(self._listen())

    async def _listen(self) -> None:
        async for raw in self.ws:
            if isinstance(raw, str) and raw.startswith('{"type":"strike"'):
                self.heard += 1
                self.last_seq = max(self.last_seq, int(json.loads(raw)["seq"]))
                self.last_at = time.monotonic()

    async def stop_hearing(self) -> None:
        if self._hearing is not None:
            self._hearing.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._hearing
            self._hearing = None

    async def play(
        self,
        notes: list[tuple[float, int, int]],
        t0: float | None = None,
        each: Callable[[], None] | None = None,
    ) -> float:
        """The notes at their times from ``t0`` (now if not given), ``each`` called after every
        one, then the settle: until no strike for ``QUIET_S``, at most ``SETTLE_MAX_S``. The
        start, ``t0``."""
        t0 = time.monotonic() if t0 is None else t0
        for at, key, velocity in notes:
            delay = t0 + at - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)  # the performance's rhythm
            await self.ws.send(json.dumps({"type": "note", "key": key, "velocity": velocity}))
            if each is not None:
                each()
        end = time.monotonic() + SETTLE_MAX_S
        while time.monotonic() < end and time.monotonic() - self.last_at < QUIET_S:
            await asyncio.sleep(0.05)  # a bench's poll, bounded by SETTLE_MAX_S
        return t0


@contextlib.asynccontextmanager
async def performing(server: ServeProcess) -> AsyncIterator[Performer]:
    """The performer connected and welcomed, its state stream off (it does not ``hear`` yet:
    what it reads first is the caller's)."""
    async with connect_as(server, "performer") as ws:
        welcome = json.loads(await ws.recv())
        if welcome.get("type") != "welcome":
            raise RuntimeError(f"expected a welcome, got {welcome}")
        await ws.send(json.dumps({"type": "subscribe", "state": False}))
        performer = Performer(ws, welcome)
        try:
            yield performer
        finally:
            await performer.stop_hearing()
