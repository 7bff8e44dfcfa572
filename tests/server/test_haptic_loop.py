"""The closed haptic loop: engine ↔ simulated actuator over a real link, against pure simulation.

The virtual finger presses the device's batons; the device estimates the force from its
current, the engine feeds it to the model and drives the batons where the model says. The
strikes must match the model driven directly by the finger's force profile.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

import profiles
from dynamics import analysis as A
from hw_bridge.channel import open_channel
from hw_bridge.device import SimulatedDevice
from hw_bridge.finger import Finger, Stroke
from server.device_host import DeviceHost
from server.engine import Engine, EngineConfig

BELLS = [28, 4, 55, 12]  # the device's batons 0..3 play these bells
STROKES = [Stroke(0, 0.30, 12.0, 0.10), Stroke(1, 0.70, 80.0, 0.30),
           Stroke(2, 1.40, 8.0, 0.08), Stroke(3, 1.80, 35.0, 0.15),
           Stroke(0, 2.40, 20.0, 0.08)]


def pure_first_strikes(params: np.ndarray, column: int, strokes: list[Stroke],
                       duration_s: float) -> list[float]:
    """The model alone, driven tick by tick by the finger's force on one baton."""
    finger = Finger(strokes)
    baton = strokes[0].baton
    action = A._at_rest(np.ascontiguousarray(params[:, column:column + 1]))
    velocities = []
    for k in range(int(duration_s / A.TICK_S)):
        action.press(finger.force_n(baton, (k + 0.5) * A.TICK_S))
        velocities += [s.impact_velocity_m_s for s in action.advance(A.TICK_S)]
    return velocities


@dataclass
class Loop:
    engine: Engine
    device: SimulatedDevice
    host: DeviceHost
    strikes: list[dict[str, Any]]
    events: list[dict[str, Any]]
    thread: threading.Thread


@pytest.fixture
def loop(canberra: profiles.Instrument, request: pytest.FixtureRequest) -> Iterator[Loop]:
    url = f"sim://haptic-{request.node.name}"
    device = SimulatedDevice(open_channel(url, role="device"), n_batons=len(BELLS),
                             finger=Finger(STROKES))
    limits = Engine.limits_for(canberra, BELLS, max_force_n=120.0, max_velocity_m_s=3.5)
    host = DeviceHost(url, list(range(len(BELLS))), limits)
    engine = Engine(canberra, EngineConfig(realtime=False), device=host, device_bells=BELLS)
    strikes: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    engine.strike_listeners.append(strikes.append)
    engine.event_listeners.append(events.append)
    engine.warm_up()
    host.start()
    device.start()  # the finger's clock starts now
    thread = threading.Thread(target=engine.run, kwargs={"duration_s": 3.2}, daemon=True)
    thread.start()
    yield Loop(engine, device, host, strikes, events, thread)
    engine.stop()
    thread.join(10.0)
    host.stop()
    device.stop()
    device.channel.close()


def test_virtual_finger_strikes_agree_with_pure_simulation(loop: Loop,
                                                           canberra: profiles.Instrument) -> None:
    loop.thread.join(10.0)
    assert not loop.thread.is_alive()
    health = dict(loop.host.health.__dict__)  # as they were while the engine ran
    device = dict(loop.device.counters.__dict__)
    params = canberra.params()
    for baton, bell in enumerate(BELLS):
        mine = [s for s in STROKES if s.baton == baton]
        pure = pure_first_strikes(params, canberra.bell_index(bell), mine, 3.2)
        played = [s["velocity_m_s"] for s in loop.strikes if s["bell"] == bell]
        assert pure, bell
        assert len(played) == len(pure), (bell, played, pure)
        for got, want in zip(played, pure, strict=True):
            assert got == pytest.approx(want, rel=0.05), (bell, played, pure)
    assert health["states"] > 2500 and health["lost_states"] == 0
    assert health["stale_events"] == 0
    assert device["watchdog_trips"] <= 1  # the one when the engine stops commanding
    assert device["over_velocity"] == 0 and device["over_force"] == 0
    assert loop.engine.summary is not None and loop.engine.summary.missed_ticks < 30
