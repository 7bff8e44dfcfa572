"""``carillon bench soak``: a long scripted performance, with listeners and a teacher, checked.

One run starts ``carillon serve`` (``--no-viser`` unless ``viser=True``) on loopback, the
listeners as load processes (``bench fanout``'s, started by ``server.bench.children``: the same
sans-I/O clients, the same tally by ``seq``), a teacher in this process (the state stream on,
every ``health`` message kept) and a performer in this process playing
``server.bench.children.performance`` (``rate`` notes a second, across the whole clavier) for
``minutes``. Every ``sample_s`` the resident memory (``VmRSS`` of
``/proc/PID/status``) and CPU time of the server and of its engine child are read.

What it checks and reports: every listener (and the teacher) got exactly the room's strikes,
none missing, none twice; memory at the start and end, its growth and its slope (MB/min, a
least-squares line through the samples after ``warmup_s``); the engine loop's lateness from its
``health`` messages (each one's ``loop.recent``: the ~0.5 s of ticks since the previous one),
window by window (``window_s``, a minute by default), first window against last; CPU per
window. Bounded: at most 2000 listeners, 120 minutes, 50 notes a second; loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.children import (
    DRAIN_TIMEOUT_S,
    connect_as,
    performance,
    performing,
    serving,
    start_loads,
)

# The fan-out bench's load processes and bookkeeping, reused as they are.
from server.bench.fanout import CLIENTS, MAX_LISTENERS, MAX_RATE, _pcts, cpu_s, machine

MAX_MINUTES = 120.0


def rss_mb(pid: int) -> float:
    """Resident memory of a process (``VmRSS``), MB (10^6 bytes)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024 / 1e6
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


def slope_per_min(t_s: list[float], values: list[float]) -> float:
    """The least-squares slope of ``values`` against ``t_s`` (s), per minute; nan if fewer than
    three points."""
    if len(t_s) < 3:
        return math.nan
    return float(np.polyfit(np.asarray(t_s) / 60.0, np.asarray(values), 1)[0])


@dataclass
class _Sample:
    t: float  # monotonic, s
    rss: dict[str, float]  # MB
    cpu: dict[str, float]  # CPU seconds so far


@dataclass
class _Teacher:
    """The teacher's connection: its strikes, state frames and health messages."""

    baseline: int = 0
    seqs: list[int] = field(default_factory=list)
    arrivals: list[float] = field(default_factory=list)  # monotonic, one per strike
    frames: int = 0
    health: list[tuple[float, dict[str, Any]]] = field(default_factory=list)  # (monotonic, loop)
    last_seq: int = 0

    async def listen(self, ws: Any) -> None:
        async for raw in ws:
            if isinstance(raw, bytes):
                self.frames += 1
                continue
            msg = json.loads(raw)
            kind = msg["type"]
            if kind == "strike":
                self.seqs.append(int(msg["seq"]))
                self.arrivals.append(time.monotonic())
                self.last_seq = max(self.last_seq, int(msg["seq"]))
            elif kind == "health":
                self.health.append((time.monotonic(), msg["loop"]))


def bench_soak(
    minutes: float = 10.0,
    listeners: int = 200,
    rate: float = 6.0,
    viser: bool = False,
    client: str = "light",
    sample_s: float = 5.0,
    warmup_s: float = 60.0,
    window_s: float = 60.0,
    progress: Any = None,
) -> dict[str, Any]:
    """One soak; returns its figures (memory in MB, lateness in µs, CPU in % of one core, times
    in s). ``progress``, if given, is called with a line of text once a window."""
    if client not in CLIENTS:
        raise ValueError(f"client {client!r}: one of {', '.join(CLIENTS)}")
    if not (
        0 < minutes <= MAX_MINUTES and 1 <= listeners <= MAX_LISTENERS and 0 < rate <= MAX_RATE
    ):
        raise ValueError(
            f"minutes up to {MAX_MINUTES:g}, listeners 1..{MAX_LISTENERS}, "
            f"rate up to {MAX_RATE:g} notes a second"
        )
    if not (0.2 <= sample_s <= 60.0 and warmup_s >= 0 and window_s >= 1.0):
        raise ValueError("sample_s 0.2..60 s, warmup_s >= 0, window_s >= 1 s")
    with serving(viser, listeners + 512) as server:
        result = asyncio.run(
            _drive(
                server,
                minutes * 60.0,
                listeners,
                rate,
                client,
                sample_s,
                warmup_s,
                window_s,
                progress,
            )
        )
    result.update(viser=viser, client=client, minutes=minutes, rate=rate)
    return result


async def _drive(
    server: Any,
    seconds: float,
    listeners: int,
    rate: float,
    client: str,
    sample_s: float,
    warmup_s: float,
    window_s: float,
    progress: Any,
) -> dict[str, Any]:
    import httpx

    samples: list[_Sample] = []
    async with start_loads(server, listeners, 0, client) as loads:
        async with performing(server) as performer, connect_as(server, "teacher") as teacher_ws:
            baseline = performer.baseline
            performer.hear()
            t_welcome = json.loads(await teacher_ws.recv())
            assert t_welcome["type"] == "welcome", t_welcome
            teacher = _Teacher(
                baseline=int(t_welcome["last_seq"]), last_seq=int(t_welcome["last_seq"])
            )
            await teacher_ws.send(json.dumps({"type": "subscribe", "state": True}))
            watching = asyncio.create_task(teacher.listen(teacher_ws))

            async with httpx.AsyncClient(
                base_url=server.base_url,
                headers={"Authorization": f"Bearer {server.token('listener')}"},
            ) as http:
                room0 = (await http.get("/api/rooms/main")).json()
            engine_pid = int(room0["engine"]["pid"] or performer.welcome["engine"]["pid"])
            pids = {"server": server.proc.pid, "engine": engine_pid}

            connect_s = await loads.connect()
            load_pids = loads.pids()
            load0 = {k: cpu_s(p) for k, p in load_pids.items()}

            def sample() -> None:
                samples.append(
                    _Sample(
                        time.monotonic(),
                        {k: rss_mb(p) for k, p in pids.items()},
                        {k: cpu_s(p) for k, p in pids.items()},
                    )
                )

            async def sampling() -> None:
                while True:
                    await asyncio.sleep(sample_s)  # the sampling period, not a wait for a state
                    sample()

            notes = performance(performer.keys, seconds, rate)
            sample()
            t0 = samples[0].t
            sampler = asyncio.create_task(sampling())
            next_report = t0 + window_s

            def report() -> None:
                nonlocal next_report
                if progress is not None and time.monotonic() >= next_report:
                    next_report += window_s
                    s = samples[-1]
                    progress(
                        f"{s.t - t0:6.0f} s: {performer.last_seq - baseline} strikes, RSS "
                        f"server {s.rss['server']:.1f} MB, engine {s.rss['engine']:.1f} MB"
                    )

            await performer.play(notes, t0, report)
            sampler.cancel()
            sample()
            t1 = samples[-1].t
            load1 = {k: cpu_s(p) for k, p in load_pids.items()}
            final = performer.last_seq
            await performer.stop_hearing()
            end = time.monotonic() + DRAIN_TIMEOUT_S
            while teacher.last_seq < final and time.monotonic() < end:
                await asyncio.sleep(0.05)  # bounded: the teacher's last strike
            watching.cancel()
            async with httpx.AsyncClient(
                base_url=server.base_url,
                headers={"Authorization": f"Bearer {server.token('listener')}"},
            ) as http:
                room1 = (await http.get("/api/rooms/main")).json()
        reports = await loads.results(final, t0, t1)

    strikes = final - baseline
    got = set(teacher.seqs)
    teacher_lost = len(set(range(teacher.baseline + 1, final + 1)) - got)
    lat = np.asarray([x for r in reports for x in r["latency_ms"]], float)
    out: dict[str, Any] = {
        "listeners": listeners,
        "notes": len(notes),
        "strikes": strikes,
        "delivered": sum(int(r["delivered"]) for r in reports),
        "lost": sum(int(r["lost"]) for r in reports),
        "duplicated": sum(int(r["duplicated"]) for r in reports),
        "closed_early": sum(int(r["closed_early"]) for r in reports),
        "latency_ms": _pcts(lat),
        "teacher": {
            "delivered": len(got),
            "lost": teacher_lost,
            "duplicated": len(teacher.seqs) - len(got),
            "frames_hz": teacher.frames / (t1 - t0),
            "health": len(teacher.health),
        },
        "room_strikes": int(room1["strikes"]) - int(room0["strikes"]),
        "engine_pid": engine_pid,
        "engine_starts": int(room1["engine"]["starts"]),
        "engine_restarted": room1["engine"]["pid"] != engine_pid
        or room1["engine"]["starts"] != room0["engine"]["starts"],
        "sched": teacher.health[-1][1].get("sched") if teacher.health else None,
        "memory_mb": _memory(samples, t0, warmup_s),
        "cpu_pct": {k: 100.0 * (samples[-1].cpu[k] - samples[0].cpu[k]) / (t1 - t0) for k in pids},
        "clients_cpu_pct": sum(100.0 * (load1[k] - load0[k]) / (t1 - t0) for k in load_pids),
        "client_processes": len(loads),
        "connect_s": connect_s,
        "performance_s": t1 - t0,
        "sample_s": sample_s,
        "warmup_s": warmup_s,
        "window_s": window_s,
        "machine": machine(),
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
    out["windows"] = _windows(samples, teacher, t0, t1, window_s)
    ws = out["windows"]
    out["lateness_us"] = {
        "first": _late_of(ws[0]) if ws else None,
        "last": _late_of(ws[-1]) if ws else None,
        "p99_worst": max((w["late_p99_worst_us"] for w in ws), default=math.nan),
        "max": max((w["late_max_us"] for w in ws), default=math.nan),
        "missed_ticks": sum(w["missed_ticks"] for w in ws),
    }
    out["ok"] = (
        out["lost"] == 0
        and out["duplicated"] == 0
        and out["closed_early"] == 0
        and out["delivered"] == listeners * strikes
        and out["teacher"]["lost"] == 0
        and out["teacher"]["duplicated"] == 0
        and out["room_strikes"] == strikes
        and strikes > 0
    )
    return out


def _late_of(w: dict[str, Any]) -> dict[str, float]:
    return {"p99": w["late_p99_us"], "p99_worst": w["late_p99_worst_us"], "max": w["late_max_us"]}


def _memory(samples: list[_Sample], t0: float, warmup_s: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in samples[0].rss:
        late = [s for s in samples if s.t - t0 >= warmup_s]
        start, end = samples[0].rss[k], samples[-1].rss[k]
        out[k] = {
            "start": start,
            "end": end,
            "growth": end - start,
            "peak": max(s.rss[k] for s in samples),
            "after_warmup": late[0].rss[k] if late else math.nan,
            "slope_mb_min": slope_per_min([s.t - t0 for s in late], [s.rss[k] for s in late]),
        }
    return out


def _windows(
    samples: list[_Sample], teacher: _Teacher, t0: float, t1: float, window_s: float
) -> list[dict[str, Any]]:
    """Window by window: strikes (as the teacher got them), memory at its end, CPU over it, the
    loop's lateness (the median and the worst of its health messages' ~0.5 s p99s, the max)."""
    n = max(1, math.floor((t1 - t0) / window_s + 1e-9))  # the last one takes the remainder
    out = []
    for i in range(n):
        a, b = t0 + i * window_s, (t1 if i == n - 1 else t0 + (i + 1) * window_s)
        inside = [s for s in samples if a <= s.t <= b + 1e-6]
        first = max((s for s in samples if s.t <= a + 1e-6), key=lambda s: s.t, default=samples[0])
        last = inside[-1] if inside else first
        dt = max(last.t - first.t, 1e-9)
        recents = [loop["recent"] for t, loop in teacher.health if a <= t < b and "recent" in loop]
        p99s = [float(r["lateness_us"]["p99"]) for r in recents]
        out.append(
            {
                "start_s": a - t0,
                "end_s": b - t0,
                "strikes": sum(
                    1 for t in teacher.arrivals if a <= t < b or (i == n - 1 and t >= b)
                ),
                "server_rss_mb": last.rss["server"],
                "engine_rss_mb": last.rss["engine"],
                "server_cpu_pct": 100.0 * (last.cpu["server"] - first.cpu["server"]) / dt,
                "engine_cpu_pct": 100.0 * (last.cpu["engine"] - first.cpu["engine"]) / dt,
                "health": len(recents),
                "late_p99_us": float(np.median(p99s)) if p99s else math.nan,
                "late_p99_worst_us": max(p99s, default=math.nan),
                "late_max_us": max(
                    (float(r["lateness_us"]["max"]) for r in recents), default=math.nan
                ),
                "missed_ticks": sum(int(r["missed_ticks"]) for r in recents),
            }
        )
    return out


def run(args: argparse.Namespace) -> int:
    """``carillon bench soak`` (wired in ``server.cli.command``): the table, then one JSON line;
    exit 1 if any strike was lost or duplicated at any client."""
    import sys

    from server.link.protocol import jsonable
    from server.tools.report import CommandError, table

    if not 0 < args.minutes <= MAX_MINUTES:
        raise CommandError(f"--minutes must be within (0, {MAX_MINUTES:g}], got {args.minutes}")
    if not 1 <= args.listeners <= MAX_LISTENERS:
        raise CommandError(f"--listeners must be within 1..{MAX_LISTENERS}, got {args.listeners}")
    if args.rate > MAX_RATE:
        raise CommandError(f"--rate at most {MAX_RATE:g} notes a second, got {args.rate:g}")
    if not 0.2 <= args.sample_s <= 60.0:
        raise CommandError(f"--sample-s must be within 0.2..60, got {args.sample_s:g}")
    warmup = 60.0 if args.warmup_s is None else args.warmup_s
    window = 60.0 if args.window_s is None else args.window_s
    if warmup < 0 or window < 1.0:
        raise CommandError("--warmup-s must be >= 0 and --window-s >= 1")

    def say(line: str) -> None:
        print(f"soak: {line}", file=sys.stderr, flush=True)

    r = bench_soak(
        args.minutes,
        args.listeners,
        args.rate,
        viser=args.viser,
        client=args.client,
        sample_s=args.sample_s,
        warmup_s=warmup,
        window_s=window,
        progress=None if args.json else say,
    )
    line = json.dumps(jsonable(r), allow_nan=False)
    if not args.json:

        def f(x: float | None, fmt: str = ".0f") -> str:
            return "-" if x is None or not math.isfinite(x) else format(x, fmt)

        print(
            f"bench soak: {r['strikes']} strikes from {r['notes']} notes in "
            f"{r['performance_s']:.0f} s ({r['rate']:g} a second), {r['listeners']} listeners "
            f"in {r['client_processes']} processes + a teacher (state on), viser "
            f"{'on' if r['viser'] else 'off'}, loop sched {r['sched']}"
        )
        rows = [
            (
                f"{w['start_s']:.0f}-{w['end_s']:.0f}",
                w["strikes"],
                f(w["server_rss_mb"], ".1f"),
                f(w["engine_rss_mb"], ".1f"),
                f(w["server_cpu_pct"]),
                f(w["engine_cpu_pct"]),
                f(w["late_p99_us"]),
                f(w["late_p99_worst_us"]),
                f(w["late_max_us"]),
                w["missed_ticks"],
            )
            for w in r["windows"]
        ]
        print(
            table(
                [
                    "window s",
                    "strikes",
                    "server MB",
                    "engine MB",
                    "server CPU %",
                    "engine CPU %",
                    "late p99 µs",
                    "worst 0.5 s p99",
                    "late max µs",
                    "missed ticks",
                ],
                rows,
            )
        )
        for k in ("server", "engine"):
            m = r["memory_mb"][k]
            print(
                f"{k} RSS: {m['start']:.1f} -> {m['end']:.1f} MB (growth {m['growth']:+.1f}, "
                f"peak {m['peak']:.1f}); slope after {r['warmup_s']:g} s: "
                f"{f(m['slope_mb_min'], '+.3f')} MB/min"
            )
        t = r["teacher"]
        print(
            f"listeners: {r['delivered']} delivered, {r['lost']} lost, {r['duplicated']} "
            f"duplicated, {r['closed_early']} closed early; latency ms p50 "
            f"{f(r['latency_ms']['p50'], '.1f')} p99 {f(r['latency_ms']['p99'], '.1f')} max "
            f"{f(r['latency_ms']['max'], '.1f')}"
        )
        print(
            f"teacher: {t['delivered']} delivered, {t['lost']} lost, {t['duplicated']} "
            f"duplicated; {t['frames_hz']:.1f} state frames/s, {t['health']} health messages"
        )
        print(
            f"CPU, % of one core: server {r['cpu_pct']['server']:.0f}, engine "
            f"{r['cpu_pct']['engine']:.0f}, load generators {r['clients_cpu_pct']:.0f}; "
            f"engine restarted: {r['engine_restarted']}"
        )
        print(f"machine: {r['machine']}; {r['date']}")
        print("soak: " + ("ok" if r["ok"] else "FAILED: strikes lost, duplicated or cut off"))
    print(line)
    return 0 if r["ok"] else 1
