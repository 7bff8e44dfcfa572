"""``carillon bench loop``: the real-time loop under a real set-up, idle and under load.

Each run starts three processes on this machine, all on loopback: ``carillon device-sim`` (a
simulated actuator on a UDP port, its virtual finger playing strokes on four batons), ``carillon
engine`` (the instrument's engine driving that device, linked to this process's link server),
and, for the loaded runs, a WebSocket load (a broadcast server and ``clients`` clients receiving
60 frames a second each). Runs: SCHED_FIFO idle and loaded, then the normal scheduler idle and
loaded. Figures: the engine's tick lateness (p50/p99/p99.9/max, µs), missed ticks, and the
latency (ms) from a force step at the device to the strike reaching the link's client: the
strike's arrival time minus (the stroke's start on the device's clock + the time the model
alone takes from that force to the strike). Everything is bounded in count and time.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from server.link.protocol import Strike

BELLS = (28, 20, 12, 40)
STROKES_PER_S = 4.0
PEAK = {28: 14.0, 20: 18.0, 12: 40.0, 40: 10.0}
PRESS_S = {28: 0.1, 20: 0.12, 12: 0.15, 40: 0.08}


def _script(seconds: float) -> list[dict[str, float]]:
    """Strokes on the four batons in turn, ``STROKES_PER_S`` a second, from 0.5 s."""
    strokes = []
    t = 0.5
    k = 0
    while t < seconds - 0.6:
        baton = k % len(BELLS)
        bell = BELLS[baton]
        strokes.append(
            {"baton": baton, "start_s": round(t, 4), "peak_n": PEAK[bell], "press_s": PRESS_S[bell]}
        )
        t += 1.0 / STROKES_PER_S
        k += 1
    return strokes


def _model_delay_s(params: np.ndarray, column: int, peak: float, press: float) -> float:
    """From the start of a stroke to the strike, in the model driven by the force alone (s)."""
    from dynamics import analysis as A
    from hw_bridge.finger import Finger, Stroke

    finger = Finger([Stroke(0, 0.0, peak, press)])
    action = A.at_rest(np.ascontiguousarray(params[:, column : column + 1]))
    for k in range(int(1.0 / A.TICK_S)):
        action.press(finger.force_n(0, (k + 0.5) * A.TICK_S))
        strikes = action.advance(A.TICK_S)
        if strikes:
            return strikes[0].time_s
    raise RuntimeError(f"bell column {column}: the bench's stroke does not sound")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "server.cli", *args]


def _read_until(proc: subprocess.Popen[str], word: str, timeout_s: float) -> list[str]:
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"{proc.args!r}: exited before '{word}': {' / '.join(lines)}")
        lines.append(line.strip())
        if line.strip() == word:
            return lines
    raise RuntimeError(f"no '{word}' within {timeout_s} s")


def run_once(seconds: float, realtime: bool, clients: int) -> dict[str, Any]:
    """One run; returns its figures."""
    import profiles
    from server.app.link_server import ThreadedLinkServer

    inst = profiles.load("canberra")
    params = inst.params()
    strokes = _script(seconds)
    delay = {b: _model_delay_s(params, inst.bell_index(b), PEAK[b], PRESS_S[b]) for b in BELLS}
    token = os.urandom(8).hex()
    procs: list[subprocess.Popen[str]] = []
    with tempfile.TemporaryDirectory() as tmp, ThreadedLinkServer(token) as server:
        script = Path(tmp) / "finger.json"
        script.write_text(json.dumps(strokes))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        try:
            if clients:
                load = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "server.bench.loop",
                        "--load",
                        str(clients),
                        "--seconds",
                        str(seconds + 20),
                    ],
                    stdout=subprocess.PIPE,
                    text=True,
                )
                procs.append(load)
                _read_until(load, "ready", 30.0)
            engine_args = [
                "engine",
                "--profile",
                "canberra",
                "--device",
                f"udp://127.0.0.1:{port}",
                "--device-bells",
                ",".join(str(b) for b in BELLS),
                "--server",
                server.url,
                "--seconds",
                str(seconds + 1.0),
            ]
            if not realtime:
                engine_args.append("--no-realtime")
            env = dict(os.environ, CARILLON_LINK_TOKEN=token)
            # the engine first (it says hello until the device answers), then the device,
            # whose finger starts playing half a second after it is up
            eng = subprocess.Popen(_cli(*engine_args), stdout=subprocess.PIPE, text=True, env=env)
            procs.append(eng)
            _read_until(eng, "ready", 60.0)
            dev = subprocess.Popen(
                _cli(
                    "device-sim",
                    "--udp",
                    str(port),
                    "--batons",
                    str(len(BELLS)),
                    "--script",
                    str(script),
                    "--seconds",
                    str(seconds + 10),
                ),
                stdout=subprocess.PIPE,
                text=True,
            )
            procs.append(dev)
            lines = _read_until(dev, "ready", 30.0)
            origin = float(next(x.split()[1] for x in lines if x.startswith("origin:")))
            try:
                out, _ = eng.communicate(timeout=seconds + 60)
            except subprocess.TimeoutExpired:
                # what it is stuck in: its threads' stacks, on its stderr (faulthandler)
                eng.send_signal(signal.SIGUSR1)
                raise RuntimeError(
                    f"the engine (pid {eng.pid}) was still running "
                    f"{seconds + 60:.0f} s after its {seconds + 1:.0f} s run; "
                    "its threads' stacks are on its stderr"
                ) from None
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                try:
                    p.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.communicate()
        summary = next(json.loads(x) for x in out.splitlines() if x.startswith('{"type": "summ'))
        latencies = _latencies(server.strikes, strokes, origin, delay)
    return {
        "sched": summary["sched"],
        "load_clients": clients,
        "lateness_us": summary["lateness_us"],
        "missed_ticks": summary["missed_ticks"],
        "step_us": summary["step_us"],
        "strikes": len(server.strikes),
        "strokes": len(strokes),
        "strike_latency_ms": _pcts(latencies),
    }


def _latencies(
    strikes: list[tuple[Strike, float]],
    strokes: list[dict[str, float]],
    origin: float,
    delay: dict[int, float],
) -> np.ndarray:
    """Each strike's arrival minus when the model alone would have struck for its stroke."""
    out = []
    for msg, arrived in strikes:
        bell = msg.bell
        if bell not in BELLS:
            continue
        baton = BELLS.index(bell)
        starts = [
            s["start_s"]
            for s in strokes
            if s["baton"] == baton and origin + s["start_s"] <= arrived
        ]
        if starts:
            out.append((arrived - (origin + starts[-1] + delay[bell])) * 1e3)
    return np.array(out)


def _pcts(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(values.max()), "n": int(values.size)}


def bare_loop(seconds: float) -> dict[str, Any]:
    """The peer: the same fixed-rate loop with an empty tick, SCHED_FIFO where allowed. Its
    lateness is the machine's own scheduling noise (a shared VM's vCPU can be descheduled)."""
    import threading

    from server.engine.rtloop import FixedRateLoop

    summary = FixedRateLoop(1e-3, realtime=True).run(lambda n: None, threading.Event(), seconds)
    return {
        "sched": summary.sched,
        "lateness_us": summary.lateness_us,
        "missed_ticks": summary.missed_ticks,
    }


def bench_loop(seconds: float = 10.0, clients: int = 200) -> dict[str, Any]:
    """The four runs and the bare-loop peer; the top-level figures are those of the loaded run
    with SCHED_FIFO (or with the normal scheduler, where FIFO is refused)."""
    bare = bare_loop(seconds)
    runs = []
    for realtime in (True, False):
        for load in (0, clients):
            runs.append(run_once(seconds, realtime, load))
    main = next((r for r in runs if r["sched"] == "fifo" and r["load_clients"]), runs[1])
    return {
        "lateness_us": main["lateness_us"],
        "missed_ticks": main["missed_ticks"],
        "strike_latency_ms": {k: main["strike_latency_ms"][k] for k in ("p50", "p99")},
        "sched": main["sched"],
        "seconds": seconds,
        "runs": runs,
        "peers": {"bare_loop": bare},
        "machine": f"{os.cpu_count()} cpu; {os.uname().release}",
    }


# --- the WebSocket load, run as a child process --------------------------------------------
async def _load(clients: int, seconds: float) -> None:
    from websockets.asyncio.client import connect
    from websockets.asyncio.server import broadcast, serve

    payload = os.urandom(512).hex()  # 1 KB text frames
    received = 0
    async with serve(lambda ws: ws.wait_closed(), "127.0.0.1", 0, compression=None) as srv:
        port = srv.sockets[0].getsockname()[1]

        async def client() -> None:
            nonlocal received
            async with connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
                async for _ in ws:
                    received += 1

        tasks = [asyncio.create_task(client()) for _ in range(clients)]
        while len(srv.connections) < clients:
            await asyncio.sleep(0.01)
        print("ready", flush=True)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            broadcast(srv.connections, payload)
            await asyncio.sleep(1 / 60)
        srv.close()
        for t in tasks:
            t.cancel()
    print(json.dumps({"received": received}), flush=True)


def _main() -> None:
    p = argparse.ArgumentParser(prog="python -m server.bench.loop")
    p.add_argument("--load", type=int, required=True, help="WebSocket clients")
    p.add_argument("--seconds", type=float, required=True)
    a = p.parse_args()
    if not (1 <= a.load <= 2000 and 0 < a.seconds <= 600):
        p.error("--load 1..2000 clients, --seconds up to 600")
    asyncio.run(_load(a.load, a.seconds))


if __name__ == "__main__":
    _main()
