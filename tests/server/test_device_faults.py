"""Faults between the engine and its device: a cut cable, bad frames, a stalled host.

Each runs the real engine loop against the simulated actuator over an in-process link whose
device end is a ``FaultyChannel``, with the engine linked to a link server that checks strike
numbers. The device must go safe, the engine must say so, and both must recover by themselves.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

import profiles
from hw_bridge.channel import open_channel
from hw_bridge.device import SimulatedDevice
from hw_bridge.faults import FaultyChannel
from hw_bridge.finger import Finger, repeated
from hw_bridge.host import DeviceHost
from hw_bridge.messages import Fault, Status
from server.app.link_server import ThreadedLinkServer
from server.engine.core import Engine, EngineConfig, make_hello
from server.engine.link_client import LinkClient
from server.link.protocol import Message

BELLS = [28, 35]
TOKEN = "t"


@dataclass
class Rig:
    engine: Engine
    host: DeviceHost
    device: SimulatedDevice
    wire: FaultyChannel
    server: ThreadedLinkServer
    link: LinkClient
    events: list[Message]
    thread: threading.Thread
    changed: threading.Condition

    def wait(self, predicate: Any, timeout_s: float = 15.0) -> bool:  # slow VMs: room to spare
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.changed.wait(min(left, 0.01))  # device state is polled, not signalled
            return True


def _rig(
    canberra: profiles.Instrument,
    name: str,
    finger: Finger | None = None,
    *,
    latency_s: float = 0.0,
    jitter_s: float = 0.0,
    drop: float = 0.0,
    corrupt: float = 0.0,
    seed: int = 0,
) -> Rig:
    url = f"sim://faults-{name}"
    wire = FaultyChannel(
        open_channel(url, role="device"),
        latency_s=latency_s,
        jitter_s=jitter_s,
        drop=drop,
        corrupt=corrupt,
        seed=seed,
    )
    device = SimulatedDevice(wire, n_batons=len(BELLS), finger=finger)
    limits = Engine.limits_for(canberra, BELLS, max_force_n=120.0, max_velocity_m_s=3.5)
    # the device shares this process's interpreter with the engine and the link: a 20 ms
    # watchdog and staleness (5 ms on hardware) keep a slow VM's GIL waits from looking like
    # cut cables, and the faults below are still seconds long
    host = DeviceHost(url, list(range(len(BELLS))), limits, watchdog_ms=20, stale_after_s=0.02)
    engine = Engine(canberra, EngineConfig(realtime=False), device=host, device_bells=BELLS)
    server = ThreadedLinkServer(TOKEN).start()
    link = LinkClient(server.url, make_hello(engine, TOKEN, name), engine.submit)
    engine.link = link
    changed = threading.Condition()
    events: list[Message] = []

    def on_event(msg: Message) -> None:
        with changed:
            events.append(msg)
            changed.notify_all()

    engine.event_listeners.append(on_event)
    engine.warm_up()
    host.start()
    device.start()
    link.start()
    thread = threading.Thread(target=engine.run, daemon=True)
    thread.start()
    return Rig(engine, host, device, wire, server, link, events, thread, changed)


@pytest.fixture
def rigs() -> Iterator[list[Rig]]:
    made: list[Rig] = []
    yield made
    for r in made:
        r.engine.stop()
        r.thread.join(5.0)
        r.link.stop()
        r.server.stop()
        r.host.stop()
        r.device.stop()
        r.wire.close()


def _raised(rig: Rig, fault: str, since: int = 0) -> bool:
    return any(e["type"] == "fault" and fault in e["raised"] for e in rig.events[since:])


def _reported(rig: Rig, fault: str) -> bool:
    """The engine's reports have ``fault`` raised now (its last mention raised it)."""
    told = [e for e in rig.events if e["type"] == "fault" and fault in e["raised"] + e["cleared"]]
    return bool(told) and fault in told[-1]["raised"]


def _cleared(rig: Rig, fault: str, since: int = 0) -> bool:
    return any(e["type"] == "fault" and fault in e["cleared"] for e in rig.events[since:])


def _seqs(rig: Rig) -> list[int]:
    return [m["seq"] for m, _ in rig.server.strikes]


def test_a_cut_cable_goes_safe_is_reported_and_recovers(
    canberra: profiles.Instrument, rigs: list[Rig]
) -> None:
    finger = Finger(repeated(0, 0.3, 40, 0.4, 14.0, 0.1))  # a stroke every 0.4 s on bell 28
    rig = _rig(canberra, "cut", finger)
    rigs.append(rig)
    assert rig.wait(lambda: len(rig.server.strikes) >= 2)
    trips, seen = rig.device.counters.watchdog_trips, len(rig.events)
    rig.wire.cut()
    # the device's watchdog makes every baton safe; the host stops commanding and says why
    assert rig.wait(lambda: rig.device.counters.watchdog_trips > trips)
    assert rig.wait(lambda: _reported(rig, "COMMUNICATION"))
    assert rig.host.health.stale
    assert all(a.current_a == 0.0 for a in rig.device.actuators)  # limp: no current
    # meanwhile the instrument plays on from other inputs, still numbered without gaps
    rig.engine.submit({"type": "stroke", "bell": 40, "peak_n": 12.0, "press_s": 0.08})
    assert rig.server.wait_for(lambda: any(m["bell"] == 40 for m, _ in rig.server.strikes), 5)
    cut_for = time.monotonic()
    rig.wire.restore()
    assert rig.wait(lambda: not rig.host.health.stale and _cleared(rig, "COMMUNICATION", seen))
    assert time.monotonic() - cut_for < 2.0
    strikes_before = len(rig.server.strikes)
    assert rig.wait(lambda: len(rig.server.strikes) >= strikes_before + 2)  # the finger again
    assert rig.wait(lambda: bool(rig.host.status[0] & Status.ENABLED))
    assert _seqs(rig) == list(range(1, len(_seqs(rig)) + 1))
    assert rig.server.link.counters.gaps == 0


def test_dropped_and_corrupted_frames_are_counted_and_survived(
    canberra: profiles.Instrument, rigs: list[Rig]
) -> None:
    finger = Finger(repeated(0, 0.3, 20, 0.4, 14.0, 0.1))
    rig = _rig(canberra, "noise", finger, drop=0.03, corrupt=0.03, seed=5)
    rigs.append(rig)
    assert rig.wait(lambda: len(rig.server.strikes) >= 5, 10.0)
    assert rig.wait(lambda: rig.wire.counters.corrupted > 20 and rig.wire.counters.dropped > 20)
    stats = rig.host._decoder.stats
    assert stats.dropped > 0  # corrupted states refused by CRC, not believed
    assert rig.host.health.lost_states > 0  # dropped ones seen as sequence gaps
    # a lost frame now and then is not a disconnection
    assert not rig.host.health.stale
    assert _seqs(rig) == list(range(1, len(_seqs(rig)) + 1))


def test_a_stalled_host_leaves_the_device_safe_then_recovers(
    canberra: profiles.Instrument, rigs: list[Rig], monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = _rig(canberra, "stall")
    rigs.append(rig)
    assert rig.wait(lambda: bool(rig.host.status[0] & Status.ENABLED))
    stalled = threading.Event()
    real_tick = rig.engine.tick

    def stalling_tick() -> None:
        if not stalled.is_set():
            stalled.set()
            time.sleep(0.05)  # the fault under test: the host's loop stops for 50 ms
        real_tick()

    trips = rig.device.counters.watchdog_trips
    monkeypatch.setattr(rig.engine, "tick", stalling_tick)
    assert rig.wait(lambda: stalled.is_set() and rig.device.counters.watchdog_trips > trips)
    assert rig.wait(lambda: rig.engine.loop.stats.missed >= 40)  # the lost ticks counted ...
    assert rig.wait(lambda: bool(rig.host.status[0] & Status.ENABLED))  # commanding again
    # ... and caught up: engine time keeps to the wall clock
    assert rig.wait(
        lambda: abs(rig.engine.time_s - (time.monotonic() - rig.engine.wall_start)) < 0.01
    )
    rig.engine.submit({"type": "stroke", "bell": 28, "peak_n": 14.0, "press_s": 0.1})
    assert rig.server.wait_for(lambda: len(rig.server.strikes) >= 1, 5.0)
    assert Fault.COMMUNICATION not in Fault(rig.host.health.faults)


def test_delayed_frames_go_safe_past_the_staleness_and_play_when_prompt(
    canberra: profiles.Instrument, rigs: list[Rig]
) -> None:
    finger = Finger(repeated(0, 0.3, 40, 0.4, 14.0, 0.1))  # a stroke every 0.4 s on bell 28
    rig = _rig(canberra, "delay", finger, latency_s=0.002, jitter_s=0.001, seed=3)
    rigs.append(rig)
    stale_after_s = rig.host.stale_after_s
    # a small delay (a tenth of the host's staleness threshold): no state comes late, the
    # finger plays. (This rig runs device, host and engine as threads of one process: when
    # the OS leaves them unscheduled for 20 ms a state is missed, the host stale for a
    # moment, and the device's own watchdog may trip; the real device is its own machine.)
    assert rig.wait(lambda: len(rig.server.strikes) >= 3)
    assert rig.wait(lambda: not rig.host.health.stale)
    assert rig.host.health.late_states == 0 and rig.wire.counters.sent > 100
    # every state held back 25 times the threshold: the host hears nothing in time, says so,
    # stops commanding and makes the device start a fresh session, its batons limp
    seen, hellos = len(rig.events), rig.device.counters.hellos
    rig.wire.latency_s, rig.wire.jitter_s = 25 * stale_after_s, 0.0
    assert rig.wait(
        lambda: rig.host.health.stale and all(a.current_a == 0.0 for a in rig.device.actuators)
    )
    assert rig.wait(lambda: _reported(rig, "COMMUNICATION"))  # (the device's own may be up)
    assert rig.wait(lambda: rig.device.counters.hellos > hellos)
    # the delay is visible in the health the clients get: the round trip includes it
    assert rig.wait(lambda: (rig.host.health.round_trip_ms or 0.0) >= 25e3 * stale_after_s)
    # and while it lasts the states keep coming, late: none is believed, the device stays
    # stale (one stale event, not a flicker), its batons limp, its forces unheard
    late, struck = rig.host.health.late_states, len(rig.server.strikes)
    stale_events = rig.host.health.stale_events
    assert rig.wait(lambda: rig.host.health.late_states >= late + 500)
    assert len(rig.server.strikes) == struck  # the finger goes on pressing, unheard
    assert rig.host.health.stale and rig.host.health.stale_events == stale_events
    assert Fault.COMMUNICATION in Fault(rig.host.health.faults)
    assert all(a.current_a == 0.0 for a in rig.device.actuators)
    assert not rig.host.forces().any()
    assert not rig.host.status[0] & Status.ENABLED
    # the delay removed: the queued states drain in order, the fault clears, the finger plays
    rig.wire.latency_s = 0.0
    assert rig.wait(
        lambda: rig.wire.counters.queued <= 2 and (rig.host.health.round_trip_ms or 1e9) < 100.0
    )
    assert rig.wait(lambda: not rig.host.health.stale and _cleared(rig, "COMMUNICATION", seen))
    strikes_before = len(rig.server.strikes)
    assert rig.wait(lambda: len(rig.server.strikes) >= strikes_before + 2)
    assert rig.wait(lambda: bool(rig.host.status[0] & Status.ENABLED))
    assert _seqs(rig) == list(range(1, len(_seqs(rig)) + 1))
    assert rig.server.link.counters.gaps == 0


def test_a_host_in_lockstep_waits_for_each_answer_and_goes_stale_without_one(
    canberra: profiles.Instrument,
) -> None:
    """With a device in lockstep, each poll reads the answer to the last command (one state a
    tick, however the two are scheduled); a device that stops answering is stale once the
    wait runs out, its forces unheard."""
    url = "sim://faults-lockstep"
    end = open_channel(url, role="device")
    device = SimulatedDevice(
        end, n_batons=len(BELLS), lockstep=True, finger=Finger(repeated(0, 0.0, 4, 0.05, 8.0, 0.04))
    )
    limits = Engine.limits_for(canberra, BELLS, max_force_n=120.0, max_velocity_m_s=3.5)
    host = DeviceHost(url, list(range(len(BELLS))), limits, lockstep_s=0.5)
    zeros = np.zeros(len(BELLS))
    host.start()
    device.start()
    try:
        deadline = time.monotonic() + 10.0
        while host.health.stale:  # the device ticks every 10 ms until first commanded
            assert time.monotonic() < deadline, host.health
            host.poll()
            threading.Event().wait(0.001)
        assert host.command(zeros, zeros)
        felt = 0
        for _ in range(200):
            states = host.health.states
            host.poll()
            assert host.health.states == states + 1  # the answer, and only it
            felt += bool(host.forces()[0])
            assert host.command(zeros, zeros)
        assert felt > 0 and not host.health.stale and host.health.stale_events == 0
        device.stop()  # no more answers
        assert host.command(zeros, zeros)
        waited = time.monotonic()
        host.poll()
        assert time.monotonic() - waited >= 0.5
        assert host.health.stale and host.health.stale_events == 1
        assert not host.forces().any() and host.health.faults == int(Fault.COMMUNICATION)
    finally:
        host.stop()
        device.stop()
        end.close()
