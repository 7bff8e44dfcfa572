"""``carillon bench loop``: the real-time loop under a real set-up, idle and under load.

Each run starts three processes on this machine, all on loopback: ``carillon device-sim`` (a
simulated actuator on a UDP port, its virtual finger playing strokes on four batons), ``carillon
engine`` (the instrument's engine driving that device, linked to this process's link server),
and, for the loaded runs, a WebSocket load (a broadcast server and ``clients`` clients receiving
60 frames a second each). Runs: SCHED_FIFO idle and loaded, then the normal scheduler idle and
loaded. Figures: the engine's tick lateness (p50/p99/p99.9/max, µs), missed ticks, and the
latency (ms) from a force step at the device to the strike reaching the link's client: the
strike's arrival time minus (the stroke's start on the device's clock + the time the model
alone takes from that force to the strike); and from the impact (the engine's own time of it, on
the machine's monotonic clock) to the strike at the client: the chain after the model, without
the haptic loop's own differences of timing from the model driven by the force alone. Every
stroke of the finger must sound exactly once (``every_stroke_once``). Everything is bounded in
count and time.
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


def _stroke(baton: int, start_s: float, tip_mass_kg: float) -> dict[str, float]:
    """The finger's stroke of ``BELLS[baton]``: pressed, then followed back up as the engine's
    own strokes are (``server.engine.inputs``: a hand that takes the clapper's rebound, so
    that the bell sounds once)."""
    from server.engine.inputs import FOLLOW_RISE_M_S, FOLLOW_S, FOLLOW_TAU_S

    bell = BELLS[baton]
    return {
        "baton": baton,
        "start_s": round(start_s, 4),
        "peak_n": PEAK[bell],
        "press_s": PRESS_S[bell],
        "follow_s": FOLLOW_S,
        "follow_damping_n_s_m": tip_mass_kg / FOLLOW_TAU_S,
        "follow_rise_m_s": FOLLOW_RISE_M_S,
    }


def _script(seconds: float, tip_mass_kg: dict[int, float]) -> list[dict[str, float]]:
    """Strokes on the four batons in turn, ``STROKES_PER_S`` a second, from 0.5 s."""
    strokes = []
    t = 0.5
    k = 0
    while t < seconds - 0.6:
        baton = k % len(BELLS)
        strokes.append(_stroke(baton, t, tip_mass_kg[BELLS[baton]]))
        t += 1.0 / STROKES_PER_S
        k += 1
    return strokes


def _model_delay_s(params: np.ndarray, column: int, stroke: dict[str, float]) -> float:
    """From the start of ``stroke`` to its strike, in the model driven by the finger alone
    (s); RuntimeError if it does not sound exactly once."""
    from dynamics import analysis as A
    from dynamics import layout as L
    from hw_bridge.finger import Finger, Stroke

    finger = Finger([Stroke(**{**stroke, "baton": 0, "start_s": 0.0})])  # type: ignore[arg-type]
    action = A.at_rest(np.ascontiguousarray(params[:, column : column + 1]))
    tip = float(params[L.P_BATON_TIP_ARM, column])
    times = []
    for k in range(int(1.0 / A.TICK_S)):
        velocity = float(action.state[L.S_BATON_RATE, 0]) * tip
        action.press(finger.force_n(0, (k + 0.5) * A.TICK_S, velocity))
        times += [s.time_s for s in action.advance(A.TICK_S)]
    if len(times) != 1:
        raise RuntimeError(f"bell column {column}: the bench's stroke sounds {len(times)} times")
    return times[0]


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


def _end(procs: list[subprocess.Popen[str]]) -> None:
    """Stop the run's children (SIGTERM, then SIGKILL after 10 s) and reap them."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()


def run_once(seconds: float, realtime: bool, clients: int) -> dict[str, Any]:
    """One run; returns its figures."""
    import profiles
    from dynamics.analysis import tip_mass_kg
    from server.app.link_server import ThreadedLinkServer

    inst = profiles.load("canberra")
    params = inst.params()
    masses = {b: tip_mass_kg(params, inst.bell_index(b)) for b in BELLS}
    strokes = _script(seconds, masses)
    delay = {
        b: _model_delay_s(params, inst.bell_index(b), _stroke(BELLS.index(b), 0.0, masses[b]))
        for b in BELLS
    }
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
            _end(procs)
        summary = next(json.loads(x) for x in out.splitlines() if x.startswith('{"type": "summ'))
        latencies, made = _match(server.strikes, strokes, origin, delay)
        t0 = float(summary["monotonic_at_t0"])  # the engine's clock on this machine's
        from_impact = np.array([(arrived - (t0 + s.t)) * 1e3 for s, arrived in server.strikes])
    return {
        "sched": summary["sched"],
        "load_clients": clients,
        "lateness_us": summary["lateness_us"],
        "missed_ticks": summary["missed_ticks"],
        "step_us": summary["step_us"],
        "strikes": len(server.strikes),
        "strokes": len(strokes),
        "strike_latency_ms": _pcts(latencies),
        # the chain after the model: the clapper meets the bell → the strike at the client
        "impact_latency_ms": _pcts(from_impact),
        # every stroke of the finger sounds exactly once, or the run fails
        "strokes_sounded_once": made.count(1),
        "strokes_silent": made.count(0),
        "strokes_doubled": sum(1 for m in made if m > 1),
    }


def _match(
    strikes: list[tuple[Strike, float]],
    strokes: list[dict[str, float]],
    origin: float,
    delay: dict[int, float],
) -> tuple[np.ndarray, list[int]]:
    """Each strike's latency (ms: its arrival minus when the model alone would have struck for
    its stroke, the latest of its bell's before it), and how many strikes each stroke made."""
    out = []
    made = [0] * len(strokes)
    for msg, arrived in strikes:
        bell = msg.bell
        if bell not in BELLS:
            continue
        baton = BELLS.index(bell)
        before = [
            k
            for k, s in enumerate(strokes)
            if s["baton"] == baton and origin + s["start_s"] <= arrived
        ]
        if before:
            k = before[-1]
            made[k] += 1
            out.append((arrived - (origin + strokes[k]["start_s"] + delay[bell])) * 1e3)
    return np.array(out), made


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


def idle_cpu(seconds: float) -> dict[str, Any]:
    """The engine's CPU (% of a core) with nothing to play: linked to a server as a room's is,
    first with no device (every bell asleep, nobody pressing: it rests), then driving an idle
    ``carillon device-sim`` over UDP (set-points out and states in every 1 ms tick). Sampled
    from ``/proc`` over ``seconds`` each, after the engine says it is ready."""
    from server.app.link_server import ThreadedLinkServer
    from server.bench.fanout import cpu_s

    token = os.urandom(8).hex()
    env = dict(os.environ, CARILLON_LINK_TOKEN=token)
    out: dict[str, Any] = {"seconds": seconds, "device_hz": 1000.0}
    with ThreadedLinkServer(token) as server:
        for name, with_device in (("engine_cpu_percent", False), ("engine_with_device", True)):
            args = ["engine", "--profile", "canberra", "--server", server.url]
            args += ["--seconds", str(seconds + 30)]
            procs: list[subprocess.Popen[str]] = []
            try:
                if with_device:
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                        sock.bind(("127.0.0.1", 0))
                        port = sock.getsockname()[1]
                    args += ["--device", f"udp://127.0.0.1:{port}", "--device-bells", "28,20,12,40"]
                eng = subprocess.Popen(_cli(*args), stdout=subprocess.PIPE, text=True, env=env)
                procs.append(eng)
                _read_until(eng, "ready", 60.0)
                watched = [eng]
                if with_device:
                    dev = subprocess.Popen(
                        _cli("device-sim", "--udp", str(port), "--batons", "4"),
                        stdout=subprocess.PIPE,
                        text=True,
                    )
                    procs.append(dev)
                    _read_until(dev, "ready", 30.0)
                    watched.append(dev)
                time.sleep(0.5)  # (the device's session begins; the engine's first frame goes)
                c0, t0 = [cpu_s(p.pid) for p in watched], time.monotonic()
                time.sleep(seconds)  # the quantity measured is CPU over wall time
                c1, t1 = [cpu_s(p.pid) for p in watched], time.monotonic()
                pct = [100.0 * (b - a) / (t1 - t0) for a, b in zip(c0, c1, strict=True)]
                if with_device:
                    out["engine_with_device_cpu_percent"], out["device_sim_cpu_percent"] = pct
                else:
                    out[name] = pct[0]
            finally:
                _end(procs)
    return out


def bench_loop(seconds: float = 10.0, clients: int = 200) -> dict[str, Any]:
    """The four runs and the bare-loop peer; the top-level figures are those of the loaded run
    with SCHED_FIFO (or with the normal scheduler, where FIFO is refused)."""
    bare = bare_loop(seconds)
    runs = []
    for realtime in (True, False):
        for load in (0, clients):
            runs.append(run_once(seconds, realtime, load))
    main = next((r for r in runs if r["sched"] == "fifo" and r["load_clients"]), runs[1])
    idle = idle_cpu(min(seconds, 10.0))
    return {
        "idle": idle,
        "every_stroke_once": all(r["strokes_sounded_once"] == r["strokes"] for r in runs),
        "lateness_us": main["lateness_us"],
        "missed_ticks": main["missed_ticks"],
        "strike_latency_ms": {k: main["strike_latency_ms"][k] for k in ("p50", "p99")},
        "impact_latency_ms": {k: main["impact_latency_ms"][k] for k in ("p50", "p99")},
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
