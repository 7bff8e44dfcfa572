"""The closed haptic loop: engine ↔ simulated actuator over a real link, against pure simulation.

The virtual finger presses the device's batons; the device estimates the force from its
current, the engine feeds it to the model and drives the batons where the model says. The
strikes must match the model driven directly by the finger's force profile.

That is asserted in lockstep (the device's clock advanced by the engine's commands, the engine
waiting each tick for the answer to the last): the model and the bridge, apart from the
scheduler. In real time, on the normal scheduler of this shared two-core VM, the device process,
the UDP link and the engine thread are not always scheduled in time; a stroke then reaches the
model late or in part (a stale moment zeroes the player's force, rightly), so the real-time run
asserts what the loop itself guarantees: it keeps time, hears the device, counts every
disturbance and raises no fault.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import profiles
from dynamics import analysis as A
from hw_bridge.finger import Finger, Stroke, dump_script
from hw_bridge.host import DeviceHost
from hw_bridge.messages import Fault
from server.engine.core import Engine, EngineConfig
from server.link.protocol import Strike

BELLS = [28, 4, 55, 12]  # the device's batons 0..3 play these bells
STROKES = [
    Stroke(0, 0.40, 12.0, 0.10),
    Stroke(1, 0.80, 80.0, 0.30),
    Stroke(2, 1.50, 8.0, 0.08),
    Stroke(3, 1.90, 35.0, 0.15),
    Stroke(0, 2.40, 20.0, 0.08),
]


def pure_first_strikes(
    params: np.ndarray, column: int, strokes: list[Stroke], duration_s: float
) -> list[float]:
    """The model alone, driven tick by tick by the finger's force on one baton."""
    finger = Finger(strokes)
    baton = strokes[0].baton
    action = A.at_rest(np.ascontiguousarray(params[:, column : column + 1]))
    velocities = []
    for k in range(int(duration_s / A.TICK_S)):
        action.press(finger.force_n(baton, (k + 0.5) * A.TICK_S))
        velocities += [s.impact_velocity_m_s for s in action.advance(A.TICK_S)]
    return velocities


@dataclass
class Loop:
    engine: Engine
    host: DeviceHost
    device: subprocess.Popen[str]
    strikes: list[Strike]
    thread: threading.Thread


@contextlib.contextmanager
def running_loop(
    canberra: profiles.Instrument, tmp_path: Path, lockstep: bool = False
) -> Iterator[Loop]:
    """The simulated actuator in its own process (as a device is its own machine), over UDP.
    The engine is warm before the device starts, whose finger begins 0.4 s later (in lockstep,
    0.4 s of the device's time)."""
    limits = Engine.limits_for(canberra, BELLS, max_force_n=120.0, max_velocity_m_s=3.5)
    script = tmp_path / "finger.json"
    script.write_text(dump_script(STROKES))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free port for the device
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # (in lockstep: the engine waits up to a second for each answer, the device's watchdog a
    # second of its own time)
    host = DeviceHost(
        f"udp://127.0.0.1:{port}",
        list(range(len(BELLS))),
        limits,
        watchdog_ms=1000 if lockstep else 5,
        lockstep_s=1.0 if lockstep else 0.0,
    )
    engine = Engine(canberra, EngineConfig(realtime=False), device=host, device_bells=BELLS)
    strikes: list[Strike] = []
    engine.strike_listeners.append(strikes.append)
    engine.warm_up()
    device = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "device-sim",
            "--udp",
            str(port),
            "--batons",
            str(len(BELLS)),
            "--script",
            str(script),
            "--seconds",
            "60",
            *(["--lockstep"] if lockstep else []),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert device.stdout is not None
    lines = [device.stdout.readline().strip() for _ in range(4 if lockstep else 3)]
    assert lines[0] == f"udp: 127.0.0.1:{port}" and lines[-1] == "ready", lines
    if lockstep:
        assert lines[1:3] == ["lockstep: one tick per command", "origin: 0.000000"], lines
    host.start()
    thread = threading.Thread(target=engine.run, kwargs={"duration_s": 3.0}, daemon=True)
    thread.start()
    try:
        yield Loop(engine, host, device, strikes, thread)
    finally:
        engine.stop()
        thread.join(10.0)
        host.stop()
        device.send_signal(signal.SIGINT)
        device.communicate(timeout=10)
    assert device.returncode == 0


def disagreements(loop: Loop, canberra: profiles.Instrument, rel: float) -> list[str]:
    """Where the played strikes differ from the model driven by the finger's force alone."""
    params = canberra.params()
    out = []
    for baton, bell in enumerate(BELLS):
        mine = [s for s in STROKES if s.baton == baton]
        pure = pure_first_strikes(params, canberra.bell_index(bell), mine, 3.0)
        assert pure, bell
        played = [s["velocity_m_s"] for s in loop.strikes if s["bell"] == bell]
        # within rel, or 1 mm/s for a clapper's soft rebound (the calibrated action bounces:
        # a 0.02 m/s touch moves by a few tenths of a mm/s with the device's force estimate)
        if len(played) != len(pure) or any(
            got != pytest.approx(want, rel=rel, abs=1e-3)
            for got, want in zip(played, pure, strict=True)
        ):
            out.append(f"bell {bell}: played {played}, the model {pure}")
    return out


def test_in_lockstep_the_strikes_agree_with_pure_simulation(
    canberra: profiles.Instrument, tmp_path: Path
) -> None:
    with running_loop(canberra, tmp_path, lockstep=True) as loop:
        loop.thread.join(60.0)
        assert not loop.thread.is_alive()
        health = dict(loop.host.health.__dict__)  # as it was while the engine ran
        summary = loop.engine.summary
        wrong = disagreements(loop, canberra, rel=0.01)
    assert not wrong, (wrong, health)
    # every tick read the device's answer to the tick before (but those before the device was
    # first heard, a few ms): none lost, none late, no gap
    assert summary is not None and health["states"] >= 0.99 * (summary.ticks + summary.missed_ticks)
    assert health["lost_states"] == 0 and health["late_states"] == 0
    assert health["stale_events"] == 0 and not health["stale"] and health["faults"] == 0


def test_in_real_time_the_loop_keeps_time_and_counts_what_disturbs_it(
    canberra: profiles.Instrument, tmp_path: Path
) -> None:
    with running_loop(canberra, tmp_path) as loop:
        loop.thread.join(10.0)
        assert not loop.thread.is_alive()
        health = dict(loop.host.health.__dict__)
        summary = loop.engine.summary
    # the loop kept time: every period of the 3 s ticked or counted as missed (and caught up;
    # 0.1-1 % on a quiet machine, a fifth in its slow phases, more with the cores busy)
    assert summary is not None and summary.ticks + summary.missed_ticks >= 2990
    # the device was heard all along: a state a tick but for the moments the machine took
    # (how many it takes is `bench loop`'s figure: 41 % of the states were heard with four test
    # workers on two cores), so at least one period in ten here
    assert health["states"] > 0.1 * (summary.ticks + summary.missed_ticks)
    assert health["lost_states"] < 0.01 * health["states"]
    # a stale moment (the host's thread unscheduled for more than the 5 ms threshold) is
    # counted (one may be under way as the loop ends; 27 in 3 s with two test suites at once on
    # two cores); a link that kept failing would count hundreds
    assert health["stale_events"] <= 100 and (health["stale_events"] or not health["stale"])
    # no over-force, over-travel or over-velocity: the model drove the batons within their
    # limits (a watchdog trip or a late device tick, the scheduler's doing, is counted and
    # cleared by the host)
    assert not Fault(health["faults"]) & ~(Fault.COMMUNICATION | Fault.TIMER), health
    # and the finger was felt: the batons' bells were struck (how hard depends on the moments
    # the machine took away; in lockstep above they agree with the model)
    assert {s["bell"] for s in loop.strikes} <= set(BELLS) and loop.strikes
