"""The simulated device: its session and safety rules driven tick by tick on a given clock, then
its real-time loop in a thread over ``sim://``, watched through the States' own ``time_us``."""

from __future__ import annotations

import argparse
import io
import itertools
import json
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hw_bridge.channel import Channel, open_channel
from hw_bridge.device import SimulatedDevice
from hw_bridge.faults import FaultyChannel
from hw_bridge.finger import Finger, Stroke
from hw_bridge.messages import (
    DEVICE_MESSAGES,
    BatonCommand,
    BatonLimits,
    Capabilities,
    Command,
    Fault,
    Hello,
    Limits,
    Message,
    State,
    Status,
)
from hw_bridge.protocol import Decoder, encode
from server.cli import device as cli_device
from server.tools.report import CommandError

_names = itertools.count()
TICK = 1e-3


@pytest.fixture
def ends() -> Iterator[tuple[Channel, Channel]]:
    """``(device end, host end)`` of a fresh sim:// link."""
    name = f"sim://device-test-{next(_names)}"
    device, host = open_channel(name, role="device"), open_channel(name, role="host")
    yield device, host
    host.close()
    device.close()


def limits(
    index: int, force: float = 60.0, velocity: float = 1.0, lo: float = 0.0, hi: float = 0.065
) -> BatonLimits:
    return BatonLimits(index, force, velocity, lo, hi)


class Bench:
    """Drives a device by hand: host frames go straight to ``handle`` at the bench's time, and
    ``tick`` advances it by whole milliseconds. What the device sends is read from the host end."""

    def __init__(self, device: SimulatedDevice, host: Channel) -> None:
        self.device = device
        self.host = host
        self.decoder = Decoder(accept=DEVICE_MESSAGES)
        self.t = 100.0
        self.seq = 0

    def send(self, msg_type: Any, *fields: Any) -> int:
        self.seq += 1
        self.device.handle(encode(msg_type(self.seq, 0, *fields)), self.t)
        return self.seq

    def hello(self, watchdog_ms: int = 5) -> None:
        self.send(Hello, watchdog_ms)

    def command(self, *batons: BatonCommand) -> int:
        return self.send(Command, batons)

    def hold(self, x: float = 0.02, enable: bool = True) -> int:
        return self.command(*(BatonCommand(i, enable, x) for i in range(self.device.n_batons)))

    def tick(self, ms: int = 1, command: bool = False, x: float = 0.02) -> list[State]:
        out = []
        for _ in range(ms):
            if command:
                self.hold(x)
            self.t += TICK
            state = self.device.tick(self.t)
            if state is not None:
                out.append(state)
        return out

    def received(self) -> list[Message]:
        return self.decoder.feed(self.host.recv(0.0))


def bench(ends: tuple[Channel, Channel], **kw: Any) -> Bench:
    device, host = ends
    b = Bench(SimulatedDevice(device, **kw), host)
    b.device.finger_origin_s = b.t
    return b


# --- the session, tick by tick ---------------------------------------------------------------


def test_hello_is_answered_with_capabilities(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends, n_batons=3, name="bench")
    assert b.tick(3) == []  # no session, no States
    b.hello()
    (caps,) = b.received()
    assert isinstance(caps, Capabilities)
    assert (caps.n_batons, caps.name) == (3, "bench")
    assert caps.max_force_n == pytest.approx(120.0)
    assert caps.max_velocity_m_s == pytest.approx(4.0)
    assert caps.travel_m == pytest.approx(0.08)
    states = b.tick(2)
    assert len(states) == 2 and all(len(s.batons) == 3 for s in states)
    assert all(bs.status & Status.LIMP for bs in states[0].batons)  # limp until enabled
    assert b.device.counters.capabilities_sent == 1


def test_commands_before_hello_are_ignored(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends)
    b.hold()
    assert b.device.counters.ignored == 1 and b.device.counters.commands == 0
    b.hello()
    seq = b.hold()
    (state,) = b.tick()
    assert state.echo_seq == seq
    assert all(bs.status & Status.ENABLED for bs in state.batons)


def test_states_track_the_set_points(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends, n_batons=2)
    b.hello()
    b.send(Limits, (limits(0), limits(1)))
    for _ in range(60):
        b.command(BatonCommand(0, True, 0.01), BatonCommand(1, True, 0.03))
        states = b.tick()
    last = states[-1].batons
    assert last[0].position_m == pytest.approx(0.01, abs=20e-6)
    assert last[1].position_m == pytest.approx(0.03, abs=20e-6)
    assert last[0].status == Status.ENABLED
    assert abs(last[0].force_n) < 0.5


def test_bad_batons_and_bad_limits_are_counted_not_obeyed(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends, n_batons=2)
    b.hello()
    b.send(Limits, (limits(5), limits(0, lo=0.05, hi=0.01), limits(1, velocity=0.0)))
    b.command(BatonCommand(7, True, 0.01))
    counters = b.device.counters
    assert (counters.bad_index, counters.bad_limits) == (2, 2)
    assert b.device.batons[0].limits.max_velocity_m_s == pytest.approx(4.0)  # still the default


def test_limits_clip_the_travel(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends, n_batons=1)
    b.hello()
    b.send(Limits, (limits(0, velocity=2.0, hi=0.05),))
    states = b.tick(80, command=True, x=0.07)
    assert states[-1].batons[0].position_m == pytest.approx(0.05, abs=20e-6)
    assert states[-1].batons[0].status & Status.AT_LIMIT


def test_a_position_step_is_slewed_at_the_velocity_limit(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends, n_batons=1)
    b.hello()
    b.send(Limits, (limits(0, velocity=0.5),))
    b.tick(30, command=True, x=0.0)
    states = b.tick(40, command=True, x=0.01)  # 10 mm at 0.5 m/s: 20 ms
    speeds = [abs(s.batons[0].velocity_m_s) for s in states]
    assert max(speeds) <= 0.5 * 1.1
    assert max(speeds) > 0.4
    assert states[10].batons[0].status & Status.AT_LIMIT
    assert states[10].batons[0].position_m < 0.007
    assert states[-1].batons[0].position_m == pytest.approx(0.01, abs=20e-6)
    assert not states[-1].batons[0].status & Status.AT_LIMIT
    assert not any(s.batons[0].faults for s in states)


def test_over_force_latches_and_goes_limp(ends: tuple[Channel, Channel]) -> None:
    finger = Finger([Stroke(0, start_s=0.01, peak_n=40.0, press_s=0.04)])
    b = bench(ends, n_batons=1, finger=finger)
    b.hello()
    b.send(Limits, (limits(0, force=25.0),))
    states = b.tick(80, command=True)
    peak = max(s.batons[0].force_n for s in states)
    assert peak > 25.0
    assert states[-1].batons[0].faults == Fault.OVER_FORCE  # latched after the press
    tripped = next(i for i, s in enumerate(states) if s.batons[0].faults)
    assert all(s.batons[0].status & Status.ENABLED for s in states[:tripped])
    assert all(s.batons[0].status & Status.LIMP for s in states[tripped:])  # safe, not driven
    assert states[30].batons[0].status & Status.HAND
    assert not states[-1].batons[0].status & Status.HAND
    b.hold(enable=False)
    b.hold()  # re-enabled: released
    assert b.tick(1, command=True)[0].batons[0].faults == Fault(0)
    assert b.device.counters.over_force == 1


def test_over_velocity_goes_limp_until_re_enabled(ends: tuple[Channel, Channel]) -> None:
    # 200 N: more than the motor's 120 N can hold
    finger = Finger([Stroke(0, start_s=0.005, peak_n=200.0, press_s=0.02)])
    b = bench(ends, n_batons=1, finger=finger)
    b.hello()
    b.send(Limits, (limits(0, force=500.0, velocity=0.3),))
    states = b.tick(60, command=True)
    last = states[-1].batons[0]
    assert last.faults & Fault.OVER_VELOCITY
    assert last.status & Status.LIMP
    still = b.tick(1500, command=True)  # enabling again is not enough: it stays limp
    assert all(s.batons[0].status & Status.LIMP for s in still)
    assert abs(still[-1].batons[0].velocity_m_s) < 0.01  # friction and the stops stopped it
    b.hello()  # a new session clears it; the next Command drives again
    (state,) = b.tick(1, command=True)
    assert state.batons[0].status & Status.ENABLED and not state.batons[0].faults
    assert b.device.counters.over_velocity == 1


def test_watchdog_goes_limp_and_stays_so_until_re_enabled(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends, n_batons=2)
    b.hello(watchdog_ms=5)
    b.tick(20, command=True)
    quiet = b.tick(10)
    trip = next(k for k, s in enumerate(quiet) if s.batons[0].faults & Fault.COMMUNICATION)
    assert trip == 4  # the first tick more than 5 ms after the last Command (2 ms + 4)
    for s in quiet[trip:]:
        assert all(bs.status & Status.LIMP and bs.faults == Fault.COMMUNICATION for bs in s.batons)
    assert not any(bs.status & Status.LIMP for bs in quiet[trip - 1].batons)
    (state,) = b.tick(1, command=True)  # commands again: the fault is latched, still limp
    assert all(bs.status & Status.LIMP and bs.faults == Fault.COMMUNICATION for bs in state.batons)
    b.hold(enable=False)  # the host re-arms each baton: enable 0, then 1
    (state,) = b.tick(1, command=True)
    assert all(bs.status & Status.ENABLED and not bs.faults for bs in state.batons)
    assert b.device.counters.watchdog_trips == 1


def test_a_zero_watchdog_means_the_default(ends: tuple[Channel, Channel]) -> None:
    b = bench(ends, n_batons=1)
    b.hello(watchdog_ms=0)
    b.tick(3, command=True)
    quiet = b.tick(8)
    assert [bool(s.batons[0].faults) for s in quiet] == [False] * 4 + [True] * 4


def test_the_finger_is_felt_and_sensed_on_a_limp_baton(ends: tuple[Channel, Channel]) -> None:
    finger = Finger([Stroke(1, start_s=0.0, peak_n=4.0, press_s=0.2)])
    b = bench(ends, n_batons=2, finger=finger)
    b.hello()
    states = b.tick(60)  # no commands: limp
    pushed, idle = states[-1].batons[1], states[-1].batons[0]
    assert pushed.status & Status.HAND and pushed.status & Status.LIMP
    assert pushed.position_m > 0.005 and pushed.velocity_m_s > 0.0
    assert idle.position_m == 0.0 and not idle.status & Status.HAND
    assert states[-1].batons[1].force_n == pytest.approx(finger.force_n(1, 0.0595), rel=0.05)


def test_physics_catches_up_after_a_stall(ends: tuple[Channel, Channel]) -> None:
    finger = Finger([Stroke(0, start_s=0.0, peak_n=2.0, press_s=10.0, hold_s=10.0)])
    b = bench(ends, n_batons=1, finger=finger)
    b.hello()
    b.tick(1)
    b.t += 0.020  # the loop stalled for 20 ms
    state = b.device.tick(b.t, late=True)
    assert state is not None
    assert state.batons[0].faults == Fault.TIMER  # reported, not latched
    # 21 ms of pushing with a slowly rising force: it moved as far as 21 ms allow
    assert 0.0 < state.batons[0].position_m < 0.5 * 2.0 / 0.35 * 0.021**2
    assert b.tick(1)[0].batons[0].faults == Fault(0)


def test_a_finger_on_a_missing_baton_is_refused(ends: tuple[Channel, Channel]) -> None:
    with pytest.raises(ValueError, match="baton 4"):
        SimulatedDevice(ends[0], n_batons=4, finger=Finger([Stroke(4, 0.0, 1.0, 0.1)]))


# --- the real-time loop ----------------------------------------------------------------------


class Host:
    """A host that answers every State with a Command, as the engine does each tick."""

    def __init__(self, channel: Channel) -> None:
        self.channel = channel
        self.decoder = Decoder(accept=DEVICE_MESSAGES)
        self.seq = 0
        self.pending: list[Message] = []

    def send(self, msg_type: Any, *fields: Any) -> int:
        self.seq += 1
        self.sent_at_s = time.monotonic()  # the device's clock: it received this later
        self.channel.send(encode(msg_type(self.seq, 0, *fields)))
        return self.seq

    def next_message(self, timeout_s: float = 1.0) -> Message:
        for _ in range(100):
            if self.pending:
                return self.pending.pop(0)
            self.pending = self.decoder.feed(self.channel.recv(timeout_s))
        raise AssertionError("no message from the device")

    def next_state(self) -> State:
        while True:
            msg = self.next_message()
            if isinstance(msg, State):
                return msg

    def states(self, count: int, command: bool, enable: bool = True) -> Iterator[State]:
        for _ in range(count):
            state = self.next_state()
            if command:
                self.send(Command, (BatonCommand(0, enable, 0.02), BatonCommand(1, enable, 0.03)))
            yield state

    def re_arm(self) -> None:
        """Enable 0 then 1: what clears a latched fault."""
        list(self.states(1, command=True, enable=False))


@pytest.fixture
def running(ends: tuple[Channel, Channel]) -> Iterator[tuple[SimulatedDevice, Host]]:
    device = SimulatedDevice(ends[0], n_batons=2)
    device.start()
    try:
        yield device, Host(ends[1])
    finally:
        device.stop()


def test_realtime_states_every_tick_watchdog_and_resume(
    running: tuple[SimulatedDevice, Host],
) -> None:
    device, host = running
    watchdog_ms = 20
    host.send(Hello, watchdog_ms)
    assert isinstance(host.next_message(), Capabilities)
    host.send(Limits, (limits(0), limits(1)))
    before = device.counters
    first = list(host.states(150, command=True))
    after = device.counters
    # one State a tick, on the device's absolute 1 ms schedule: the 149 periods span 148 ms at
    # least (no burst), and at most 150 ms and the ticks the loop dropped when it woke more than
    # a tick late (on a quiet machine, none)
    periods = [(b.time_us - a.time_us) & 0xFFFFFFFF for a, b in itertools.pairwise(first)]
    dropped = (after.skipped_ticks - before.skipped_ticks) + (after.overruns - before.overruns)
    assert 148_000 <= sum(periods) <= (150 + dropped) * 1000, (periods, dropped)
    # the device heard the commands in order, none lost (a busy host reads the queued states
    # late, so how far the last echo trails the host's count is not the device's to answer)
    echoes = [s.echo_seq for s in first]
    assert echoes == sorted(echoes) and echoes[-1] > echoes[0]
    assert after.commands_lost == before.commands_lost
    assert all(bs.status & Status.ENABLED for bs in first[-1].batons)
    assert first[-1].batons[1].position_m == pytest.approx(0.03, abs=50e-6)
    last_seq, last_sent_s = host.seq, host.sent_at_s

    # stop commanding: the device's watchdog, timed on its own (monotonic) clock
    quiet = []
    for state in host.states(200, command=False):
        quiet.append(state)
        if state.batons[0].faults & Fault.COMMUNICATION:
            break
    tripped = quiet[-1]
    assert tripped.batons[0].faults & Fault.COMMUNICATION
    assert all(bs.status & Status.LIMP for bs in tripped.batons)
    # it tripped only once the watchdog's time had passed since the last command was sent (it
    # was received later still), and at the first tick past it: the tick before was within the
    # watchdog's time of the first state that echoed it (stamped after its receipt)
    since_sent_ms = ((tripped.time_us - int(last_sent_s * 1e6)) & 0xFFFFFFFF) / 1e3
    assert since_sent_ms >= watchdog_ms, since_sent_ms
    heard = next(s.time_us for s in first + quiet if s.echo_seq == last_seq)
    if len(quiet) > 1:
        before_ms = ((quiet[-2].time_us - heard) & 0xFFFFFFFF) / 1e3
        assert before_ms <= watchdog_ms + 0.01, before_ms

    # resume: the fault stays latched until the host re-arms the batons
    latched = list(host.states(5, command=True))
    assert all(
        bs.status & Status.LIMP and bs.faults & Fault.COMMUNICATION for bs in latched[-1].batons
    )
    host.re_arm()
    resumed = list(host.states(10, command=True))
    assert all(
        bs.status & Status.ENABLED and not bs.faults & Fault.COMMUNICATION
        for bs in resumed[-1].batons
    )
    counters = device.counters
    assert counters.watchdog_trips >= 1 and counters.hellos == 1
    assert counters.states_sent >= len(first) + len(quiet)
    assert device.decoder_stats.dropped == 0


def test_realtime_over_a_cut_cable(ends: tuple[Channel, Channel]) -> None:
    faulty = FaultyChannel(ends[0])
    device = SimulatedDevice(faulty, n_batons=2)
    host = Host(ends[1])
    device.start()
    try:
        host.send(Hello, 5)
        list(host.states(20, command=True))
        faulty.cut()
        assert host.channel.recv(0.05) == b""  # nothing arrives while cut
        faulty.restore()
        # the device ticked on, unheard; its watchdog tripped. A state read before the cut may
        # still be pending, and a device starved through the cut trips only now (no command
        # has come since): either way, with no command sent, the fault must show.
        tripped = next(
            (
                s
                for s in host.states(200, command=False)
                if all(bs.faults & Fault.COMMUNICATION for bs in s.batons)
            ),
            None,
        )
        assert tripped, "no state showed the watchdog's COMMUNICATION fault after the cut"
        host.re_arm()
        # commanded again, the batons come back enabled (within a bounded count of states: on
        # a busy machine a starved host may trip the watchdog again first, and re-arm it)
        resumed = None
        for s in host.states(500, command=True):
            if all(bs.status & Status.ENABLED for bs in s.batons):
                resumed = s
                break
            if any(bs.faults & Fault.COMMUNICATION for bs in s.batons):
                host.re_arm()
        assert resumed is not None, "the batons never came back enabled after the re-arm"
    finally:
        device.stop()
        faulty.close()
    assert faulty.counters.cut_sends > 0
    assert device.counters.watchdog_trips >= 1


def test_in_lockstep_the_device_ticks_once_per_command(ends: tuple[Channel, Channel]) -> None:
    device = SimulatedDevice(ends[0], n_batons=2, lockstep=True)
    host = Host(ends[1])
    device.start()
    try:
        assert device.finger_origin_s == 0.0  # the device's own time
        host.send(Hello, 5)
        assert isinstance(host.next_message(), Capabilities)
        # no command yet: it ticks while it waits, so that the host can hear it
        idle = [host.next_state() for _ in range(2)]
        assert [s.time_us for s in idle] == [1000, 2000]
        t = idle[-1].time_us
        for _ in range(50):  # then one state per command, one tick later, echoing it
            seq = host.send(Command, (BatonCommand(0, True, 0.02), BatonCommand(1, True, 0.03)))
            state = host.next_state()
            assert state.echo_seq == seq and state.time_us == t + 1000
            t = state.time_us
        # a host that pauses pauses the device: nothing is sent, its time stands still, and
        # its watchdog (5 ms of its time) does not trip over 50 ms of the wall's
        assert host.channel.recv(0.05) == b"" and not host.pending
        seq = host.send(Command, (BatonCommand(0, True, 0.02), BatonCommand(1, True, 0.03)))
        state = host.next_state()
        assert state.echo_seq == seq and state.time_us == t + 1000
        assert not any(bs.faults & Fault.COMMUNICATION for bs in state.batons)
        assert all(bs.status & Status.ENABLED for bs in state.batons)
        # a new Hello: uncommanded again, it ticks while it waits
        host.send(Hello, 5)
        assert isinstance(host.next_message(), Capabilities)
        assert [host.next_state().time_us for _ in range(2)] == [t + 2000, t + 3000]
    finally:
        device.stop()
    c = device.counters
    assert c.commands == 51 and c.watchdog_trips == 0 and c.overruns == 0


def test_a_loop_woken_late_skips_the_missed_ticks_and_counts_them(
    ends: tuple[Channel, Channel],
) -> None:
    # the device's clock: 0.4 ms a look, and once, at the 60th, 5.5 ms gone at a stroke (the
    # thread unscheduled); after 200 looks the loop is stopped
    stop = threading.Event()
    looks = itertools.count()

    def clock() -> float:
        n = next(looks)
        if n >= 200:
            stop.set()
        return 4e-4 * n + (5.5e-3 if n >= 60 else 0.0)

    device = SimulatedDevice(ends[0], clock=clock)
    device.run(stop)
    c = device.counters
    # one overrun: its tick ran once, late, and the 4 or 5 it had missed were not run in a burst
    assert c.overruns == 1 and c.skipped_ticks in (4, 5), c


def test_start_twice_is_refused_and_stop_ends_the_thread(ends: tuple[Channel, Channel]) -> None:
    device = SimulatedDevice(ends[0])
    device.start()
    try:
        with pytest.raises(RuntimeError):
            device.start()
    finally:
        device.stop()
    assert not any(t.name == "device-sim" for t in threading.enumerate())


def test_run_returns_when_its_channel_closes(ends: tuple[Channel, Channel]) -> None:
    device = SimulatedDevice(ends[0])
    stop = threading.Event()
    thread = threading.Thread(target=device.run, args=(stop,))
    thread.start()
    ends[0].close()
    thread.join(2.0)
    alive = thread.is_alive()
    stop.set()
    thread.join(2.0)
    assert not alive


# --- the command line (run in-process: ``carillon device-sim`` is wired by server.cli.command) ---


class Lines(io.StringIO):
    """Output that signals when ``ready`` has been printed."""

    def __init__(self) -> None:
        super().__init__()
        self.ready = threading.Event()

    def write(self, text: str) -> int:
        n = super().write(text)
        if "ready\n" in self.getvalue():
            self.ready.set()
        return n


def device_sim_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli_device.add_parser(parser.add_subparsers())
    return parser.parse_args(["device-sim", *argv])


def serve_in_thread(args: argparse.Namespace) -> tuple[threading.Thread, Lines, list[int]]:
    out, status = Lines(), []
    thread = threading.Thread(target=lambda: status.append(cli_device.run(args, out=out)))
    thread.start()
    assert out.ready.wait(5.0), out.getvalue()
    return thread, out, status


def handshake(host: Channel) -> list[State]:
    h = Host(host)
    h.send(Hello, 5)
    caps = h.next_message()
    assert isinstance(caps, Capabilities) and caps.n_batons == 2
    return list(h.states(20, command=True))


def test_device_sim_over_udp() -> None:
    # --seconds: long enough for the handshake on a busy machine; the device may print its
    # "stopped" line before the header is read, so the header is matched from the start only.
    args = device_sim_args("--udp", "0", "--seconds", "3", "--batons", "2", "--drop", "0.05")
    thread, out, status = serve_in_thread(args)
    try:
        match = re.match(r"udp: 127\.0\.0\.1:(\d+)\norigin: [0-9.]+\nready\n", out.getvalue())
        assert match, out.getvalue()
        with open_channel(f"udp://127.0.0.1:{match[1]}", role="host") as host:
            states = handshake(host)
        # commanded, the batons are enabled (a host slowed by a busy machine may then let the
        # watchdog trip: that is the device's job, so only "enabled once" is asked here)
        assert any(all(bs.status & Status.ENABLED for bs in st.batons) for st in states)
    finally:
        thread.join(10.0)
    assert status == [0]
    assert re.search(r"^stopped: \d+ states sent, \d+ commands received", out.getvalue(), re.M)


def test_device_sim_in_lockstep() -> None:
    args = device_sim_args("--udp", "0", "--seconds", "1", "--batons", "2", "--lockstep")
    thread, out, status = serve_in_thread(args)
    try:
        match = re.fullmatch(
            r"udp: 127\.0\.0\.1:(\d+)\nlockstep: one tick per command\n"
            r"origin: 0\.000000\nready\n",
            out.getvalue(),
        )
        assert match, out.getvalue()
        with open_channel(f"udp://127.0.0.1:{match[1]}", role="host") as host:
            states = handshake(host)
        # after the first state (uncommanded), one per command, 1 ms of device time apart
        assert [b.time_us - a.time_us for a, b in itertools.pairwise(states)] == [1000] * 19
        assert all(bs.status & Status.ENABLED for bs in states[-1].batons)
    finally:
        thread.join(5.0)
    assert status == [0]


def test_device_sim_on_a_new_pty(tmp_path: Path) -> None:
    script = tmp_path / "press.json"
    script.write_text(json.dumps([{"baton": 1, "start_s": 0.0, "peak_n": 5, "press_s": 2}]))
    args = device_sim_args(
        "--serial", "new", "--seconds", "1", "--batons", "2", "--script", str(script)
    )
    thread, out, status = serve_in_thread(args)
    try:
        match = re.fullmatch(r"serial: (/\S+)\norigin: [0-9.]+\nready\n", out.getvalue())
        assert match, out.getvalue()
        with open_channel(f"serial://{match[1]}", role="host") as host:
            states = handshake(host)
        assert states[-1].batons[1].status & Status.HAND
        assert not states[-1].batons[0].status & Status.HAND
    finally:
        thread.join(5.0)
    assert status == [0]


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--cut-at", "1"], "go together"),
        (["--script", "{missing}"], "No such file"),
        (["--script", "{bad}"], "stroke 0: missing key 'press_s'"),
        (["--script", "{far}", "--batons", "2"], "plays baton 3"),
    ],
)
def test_device_sim_refuses_bad_requests(tmp_path: Path, argv: list[str], match: str) -> None:
    (tmp_path / "bad.json").write_text('[{"baton": 0, "start_s": 0, "peak_n": 1}]')
    (tmp_path / "far.json").write_text('[{"baton": 3, "start_s": 0, "peak_n": 1, "press_s": 1}]')
    files = {k: str(tmp_path / f"{k}.json") for k in ("missing", "bad", "far")}
    args = device_sim_args("--udp", "0", *(a.format(**files) for a in argv))
    with pytest.raises((CommandError, OSError), match=match):
        cli_device.run(args, out=io.StringIO())
