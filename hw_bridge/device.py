"""A simulated actuator controller: the device end of the wire, with the physics of its batons.

``SimulatedDevice`` speaks the same bytes as the real controller over any ``Channel``
(``sim://``, ``udp://``, a pty). It runs a real-time loop on the monotonic clock: it sleeps
until the next 1 ms tick (it never spins), takes the host frames that arrived meanwhile, as
received at that tick (a controller's loop reads its receive buffer so: a host's datagram does
not wake the device's thread, which on a shared machine costs the host's send some 50 µs),
then advances every baton's ``Actuator`` by the wall time elapsed (in the actuator's 0.2 ms
internal steps, catching up if the loop fell behind), applies the safety rules and sends one
``State`` for all batons. States flow from the first ``Hello`` on (before a session there is
nobody to send them to).

Session and safety rules (per baton unless said):

* ``Hello``: answered with ``Capabilities``; every latched fault is cleared; the watchdog is
  set to the Hello's ``watchdog_ms`` (0 → 5 ms) and armed by the first ``Command``. The batons
  start limp and keep their enable state across a new Hello; limits are kept too (they only
  change when the host sends ``Limits``; until then the actuator's own figures apply).
* ``Command``: stores set-points; ``enable`` false → limp; enable true → drive, unless
  ``OVER_VELOCITY`` is latched. Commands before the first Hello are ignored (counted).
* Watchdog: no ``Command`` for ``watchdog_ms`` → every baton limp, ``COMMUNICATION`` latched.
  It is cleared, baton by baton, by the next ``Command`` that enables it (the fault was the
  link's, not the baton's, so commands resuming is enough), or by a new Hello.
* Set-points are clipped to the limits' travel, and moved no faster than their velocity
  (a step in the commanded position is slewed at ``max_velocity_m_s``): ``AT_LIMIT``.
* Estimated player force beyond ``max_force_n``: ``OVER_FORCE`` latched; the servo keeps
  driving. Measured speed beyond ``max_velocity_m_s × velocity_margin``: ``OVER_VELOCITY``
  latched and the baton limp. Both are cleared by a new Hello or by a Command that re-enables
  the baton (enable false, then true).
* ``HAND`` while the virtual finger touches the baton or the force estimate exceeds 0.5 N.
* ``TIMER`` is set in a State (not latched) when its tick came more than a whole tick late.

Lockstep (``lockstep=True``): the device's clock is its own, not the wall's. It starts at 0 and
advances one tick for each ``Command`` received; while a session has had no Command since its
Hello, one tick every ``LOCKSTEP_IDLE_S`` of waiting, so that a host can hear the device and
begin. The host's commands then drive the device's time, and what it measures no longer depends
on when either process is scheduled: for tests of the closed loop on a shared machine.

The loop's health is in ``counters`` (a snapshot) and ``decoder_stats``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from .actuator import Actuator, ActuatorSpec
from .channel import Channel, UdpChannel
from .errors import ChannelError
from .finger import Finger
from .messages import (
    HOST_MESSAGES,
    MAX_BATONS,
    BatonLimits,
    BatonState,
    Capabilities,
    Command,
    Fault,
    Hello,
    Limits,
    Message,
    State,
    Status,
)
from .protocol import Decoder, DecoderStats, SequenceTracker, encode

TICK_S = 1e-3
# frames taken at one tick at most (a flood waits for the next: the tick is never starved)
MAX_READS_A_TICK = 64
LOCKSTEP_IDLE_S = 0.01  # lockstep, uncommanded: a tick after this long waiting (wall s)
DEFAULT_WATCHDOG_MS = 5
HAND_FORCE_N = 0.5
MAX_CATCH_UP_S = 0.1  # a longer stall is not simulated: its time is dropped (and counted)
_RELEASE_FAULTS = Fault.OVER_FORCE | Fault.OVER_VELOCITY | Fault.OVER_TRAVEL


@dataclass(frozen=True)
class DeviceCounters:
    """What the device's loop has done (a snapshot)."""

    hellos: int = 0
    commands: int = 0  # Commands received (in a session)
    commands_lost: int = 0  # host sequence numbers skipped
    limits: int = 0
    ignored: int = 0  # Commands or Limits before any Hello
    bad_index: int = 0  # baton entries for batons this device does not have
    bad_limits: int = 0  # BatonLimits refused (non-positive, or min >= max)
    states_sent: int = 0
    capabilities_sent: int = 0
    send_errors: int = 0
    receive_errors: int = 0
    watchdog_trips: int = 0
    over_force: int = 0  # OVER_FORCE latchings
    over_velocity: int = 0  # OVER_VELOCITY trips
    overruns: int = 0  # ticks more than one tick late
    skipped_ticks: int = 0  # ticks the schedule dropped at those overruns (one State, no burst)
    dropped_s: float = 0.0  # stalled time beyond MAX_CATCH_UP_S, not simulated


class _Baton:
    """One baton's actuator, its limits, the host's set-point and its latched faults."""

    def __init__(self, index: int, spec: ActuatorSpec) -> None:
        self.index = index
        self.actuator = Actuator(spec)
        self.actuator.limp()  # safe until the host enables it
        self.limits = BatonLimits(
            index, spec.max_force_n, spec.max_velocity_m_s, spec.min_position_m, spec.max_position_m
        )
        self.faults = Fault(0)
        self.host_enable = False
        self.set_x = 0.0
        self.set_v = 0.0
        self.set_t = 0.0  # when the set-point arrived (device clock, s)
        self.ref_x = 0.0  # reference at the start of the last step, for slewing
        self.ref_dt = TICK_S
        self.clipped = False  # AT_LIMIT since the last State

    def command(self, enable: bool, x: float, v: float, now: float) -> None:
        """A set-point. Faults are latched: only an enable 0 → 1 edge clears them (hardware.md
        §7), and a baton with any fault stays limp whatever the commands say."""
        if enable:
            if not self.host_enable:
                self.faults &= ~(_RELEASE_FAULTS | Fault.COMMUNICATION)
            self.set_x, self.set_v, self.set_t = x, v, now
            if not self.actuator.enabled and not self.faults:
                self.actuator.engage()
                self.ref_x, self.ref_dt = self.actuator.position_m, TICK_S
        else:
            self.actuator.limp()
        self.host_enable = enable

    def reset(self, spec: ActuatorSpec) -> None:
        """A new session (Hello): limp, faults cleared, the device's own limits."""
        self.actuator.limp()
        self.host_enable = False
        self.faults = Fault(0)
        self.limits = BatonLimits(
            self.index,
            spec.max_force_n,
            spec.max_velocity_m_s,
            spec.min_position_m,
            spec.max_position_m,
        )

    def advance(
        self,
        t0: float,
        dt: float,
        finger_n: float,
        counters: dict[str, int],
        velocity_margin: float,
    ) -> None:
        act, lim = self.actuator, self.limits
        if not act.enabled:
            act.step(dt, act.position_m, 0.0, finger_n)
            return
        vmax = lim.max_velocity_m_s
        v = min(max(self.set_v, -vmax), vmax)
        x = self.set_x + v * max(0.0, t0 - self.set_t)  # where the host wants it by now
        slew = vmax * self.ref_dt
        x_slewed = min(max(x, self.ref_x - slew), self.ref_x + slew)
        x_clipped = min(max(x_slewed, lim.min_position_m), lim.max_position_m)
        # Do not let the feed-forward carry the set-point past the travel within the step.
        v_clipped = min(
            max(v, (lim.min_position_m - x_clipped) / dt), (lim.max_position_m - x_clipped) / dt
        )
        if abs(x_clipped - x) > 1e-9 or abs(v_clipped - self.set_v) > 1e-9:
            self.clipped = True
        self.ref_x, self.ref_dt = x_clipped, dt
        act.step(dt, x_clipped, v_clipped, finger_n)
        if act.at_limit:
            self.clipped = True
        if abs(act.force_estimate_n()) > lim.max_force_n and not self.faults & Fault.OVER_FORCE:
            self.faults |= Fault.OVER_FORCE
            counters["over_force"] += 1
            act.limp()
            return
        if abs(act.velocity_m_s) > vmax * velocity_margin:
            self.faults |= Fault.OVER_VELOCITY
            counters["over_velocity"] += 1
            act.limp()

    def state(self, hand: bool, extra: Fault) -> BatonState:
        act = self.actuator
        status = act.flags
        if self.clipped and act.enabled:
            status |= Status.AT_LIMIT
        force = act.force_estimate_n()
        if hand or abs(force) > HAND_FORCE_N:
            status |= Status.HAND
        self.clipped = False
        return BatonState(
            self.index, force, act.position_m, act.velocity_m_s, status, self.faults | extra
        )


class SimulatedDevice:
    """A simulated controller of ``n_batons`` batons, each an ``Actuator(spec)``, played by
    ``finger`` (if any) from ``finger_origin_s`` on the device's clock (by default the clock
    at ``start()`` or at the start of ``run()``). The caller owns ``channel`` and closes it."""

    def __init__(
        self,
        channel: Channel,
        n_batons: int = 4,
        spec: ActuatorSpec | None = None,
        finger: Finger | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "sim",
        finger_origin_s: float | None = None,
        velocity_margin: float = 1.1,
        lockstep: bool = False,
    ) -> None:
        if not 1 <= n_batons <= MAX_BATONS:
            raise ValueError(f"n_batons must be 1..{MAX_BATONS}, got {n_batons}")
        if finger is not None and finger.batons and max(finger.batons) >= n_batons:
            raise ValueError(
                f"the finger's script plays baton {max(finger.batons)}, but the "
                f"device has batons 0..{n_batons - 1}"
            )
        self.channel = channel
        self.spec = spec if spec is not None else ActuatorSpec()
        self.finger = finger
        self.clock = clock
        self.name = name
        self.finger_origin_s = finger_origin_s
        self.velocity_margin = velocity_margin
        self.lockstep = lockstep
        self.batons = [_Baton(i, self.spec) for i in range(n_batons)]
        self._datagram = _is_datagram(channel)
        self._decoder = Decoder(accept=HOST_MESSAGES)
        self._host_seqs = SequenceTracker()
        self._counts = {k: 0 for k in DeviceCounters.__dataclass_fields__ if k != "dropped_s"}
        self._dropped_s = 0.0
        self._seq = 0
        self._echo_seq = 0
        self._session = False
        self._watchdog_s = DEFAULT_WATCHDOG_MS / 1e3
        self._last_command: float | None = None  # None: the watchdog is not armed
        self._commanded = False  # a Command since the session's Hello
        self._t_physics: float | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # --- what the host and tests can see ----------------------------------------------------

    @property
    def n_batons(self) -> int:
        return len(self.batons)

    @property
    def counters(self) -> DeviceCounters:
        return DeviceCounters(**self._counts, dropped_s=self._dropped_s)

    @property
    def decoder_stats(self) -> DecoderStats:
        return self._decoder.stats

    @property
    def actuators(self) -> list[Actuator]:
        return [b.actuator for b in self.batons]

    # --- the loop -----------------------------------------------------------------------------

    def start(self) -> None:
        """Run the loop in a daemon thread (the finger's time starts now; in lockstep, at the
        device's time 0)."""
        if self._thread is not None:
            raise RuntimeError("the device is already running")
        if self.finger_origin_s is None:
            self.finger_origin_s = 0.0 if self.lockstep else self.clock()
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.run, args=(self._stop,), name=f"device-{self.name}", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread ``start()`` began and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def run(self, stop_event: threading.Event) -> None:
        """The real-time loop (or the lockstep one), until ``stop_event`` is set or the channel
        closes."""
        if self.lockstep:
            self._run_lockstep(stop_event)
            return
        now = self.clock()
        if self.finger_origin_s is None:
            self.finger_origin_s = now
        deadline = now + TICK_S
        while not stop_event.is_set():
            now = self.clock()
            if now < deadline:
                time.sleep(deadline - now)
                continue
            try:
                self._drain(now)
            except ChannelError:
                if self.channel.closed:
                    return
                # the other end hung up: keep the physics going, and never spin
                self._counts["receive_errors"] += 1
            late = now - deadline > TICK_S
            self.tick(now, late=late)
            if late:
                self._counts["overruns"] += 1
                self._counts["skipped_ticks"] += int((now - deadline) / TICK_S)
                deadline = now + TICK_S  # skip the missed ticks: one State, not a burst
            else:
                deadline += TICK_S

    def _drain(self, now_s: float) -> None:
        """Take every frame that arrived since the last tick, as received at this tick."""
        for _ in range(MAX_READS_A_TICK):
            data = self.channel.recv(0.0)
            if not data:
                return
            self.handle(data, now_s)

    def _run_lockstep(self, stop_event: threading.Event) -> None:
        """One tick per Command received, on the device's own clock (see the module
        docstring)."""
        if self.finger_origin_s is None:
            self.finger_origin_s = 0.0
        now = 0.0
        while not stop_event.is_set():
            try:
                data = self.channel.recv(LOCKSTEP_IDLE_S)
            except ChannelError:
                if self.channel.closed:
                    return
                self._counts["receive_errors"] += 1
                stop_event.wait(LOCKSTEP_IDLE_S)
                continue
            if data:
                commands = self._counts["commands"]
                self.handle(data, now)
                for _ in range(self._counts["commands"] - commands):
                    now += TICK_S
                    self.tick(now)
            elif self._session and not self._commanded:
                now += TICK_S
                self.tick(now)

    # --- one step at a time (the loop's parts; tests may drive them directly) -----------------

    def handle(self, data: bytes, now_s: float) -> None:
        """Take bytes from the channel received at ``now_s`` (device clock, s)."""
        for msg in self._decoder.feed(b"\x00" + data if self._datagram else data):
            self._take(msg, now_s)

    def tick(self, now_s: float, late: bool = False) -> State | None:
        """Advance the physics to ``now_s``, apply the watchdog, send and return a State (None
        before the first Hello)."""
        self._check_watchdog(now_s)
        self._advance(now_s)
        if not self._session:
            return None
        origin = self.finger_origin_s or 0.0
        extra = Fault.TIMER if late else Fault(0)
        batons = tuple(
            b.state(
                self.finger is not None and self.finger.touching(b.index, now_s - origin), extra
            )
            for b in self.batons
        )
        state = State(self._next_seq(), _micros(now_s), self._echo_seq, batons)
        if self._send(state):
            self._counts["states_sent"] += 1
        return state

    # --- internals ----------------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _send(self, msg: Message) -> bool:
        try:
            self.channel.send(encode(msg))
        except ChannelError:
            self._counts["send_errors"] += 1
            return False
        return True

    def _take(self, msg: Message, now: float) -> None:
        if isinstance(msg, Hello):
            self._hello(msg, now)
            return
        if not self._session:
            self._counts["ignored"] += 1
            return
        self._counts["commands_lost"] += self._host_seqs.observe(msg.seq)
        if isinstance(msg, Command):
            self._counts["commands"] += 1
            self._commanded = True
            self._echo_seq = msg.seq
            self._last_command = now
            for c in msg.batons:
                if 0 <= c.index < self.n_batons:
                    self.batons[c.index].command(c.enable, c.position_m, c.velocity_m_s, now)
                else:
                    self._counts["bad_index"] += 1
        elif isinstance(msg, Limits):
            self._counts["limits"] += 1
            for lim in msg.batons:
                self._set_limits(lim)

    def _hello(self, msg: Hello, now: float) -> None:
        self._counts["hellos"] += 1
        self._session = True
        self._commanded = False
        self._host_seqs.reset()
        self._host_seqs.observe(msg.seq)
        self._watchdog_s = (msg.watchdog_ms or DEFAULT_WATCHDOG_MS) / 1e3
        self._last_command = None
        for b in self.batons:
            b.reset(self.spec)
        spec = self.spec
        caps = Capabilities(
            self._next_seq(),
            _micros(now),
            self.n_batons,
            spec.max_force_n,
            spec.max_velocity_m_s,
            spec.travel_m,
            self.name,
        )
        if self._send(caps):
            self._counts["capabilities_sent"] += 1

    def _set_limits(self, lim: BatonLimits) -> None:
        if not 0 <= lim.index < self.n_batons:
            self._counts["bad_index"] += 1
            return
        spec = self.spec
        lo = max(lim.min_position_m, spec.min_position_m)
        hi = min(lim.max_position_m, spec.max_position_m)
        if not (
            lim.max_force_n > 0.0
            and lim.max_velocity_m_s > 0.0
            and lo < hi
            and all(map(math.isfinite, (lim.max_force_n, lim.max_velocity_m_s, lo, hi)))
        ):
            self._counts["bad_limits"] += 1
            return
        self.batons[lim.index].limits = BatonLimits(
            lim.index, lim.max_force_n, lim.max_velocity_m_s, lo, hi
        )

    def _check_watchdog(self, now: float) -> None:
        # 1 µs of slack: the clocks' float sums must not trip it a tick early
        if self._last_command is None or now - self._last_command <= self._watchdog_s + 1e-6:
            return
        self._last_command = None  # re-armed by the next Command
        self._counts["watchdog_trips"] += 1
        for b in self.batons:
            b.actuator.limp()
            b.faults |= Fault.COMMUNICATION

    def _advance(self, now: float) -> None:
        h = self.spec.internal_step_s
        if self._t_physics is None:
            self._t_physics = now
            return
        behind = now - self._t_physics
        if behind > MAX_CATCH_UP_S:
            self._dropped_s += behind - MAX_CATCH_UP_S
            self._t_physics = now - MAX_CATCH_UP_S
            behind = MAX_CATCH_UP_S
        steps = int(behind / h + 1e-6)
        per_tick = max(1, round(TICK_S / h))
        origin = self.finger_origin_s or 0.0
        while steps > 0:
            k = min(steps, per_tick)
            dt = k * h
            t0 = self._t_physics
            t_mid = t0 + 0.5 * dt - origin
            for b in self.batons:
                force = (
                    self.finger.force_n(b.index, t_mid, b.actuator.true_velocity_m_s)
                    if self.finger is not None
                    else 0.0
                )
                b.advance(t0, dt, force, self._counts, self.velocity_margin)
            self._t_physics = t0 + dt
            steps -= k


def _is_datagram(channel: Channel) -> bool:
    says = getattr(channel, "datagram", None)
    return bool(says) if says is not None else isinstance(channel, UdpChannel)


def _micros(t_s: float) -> int:
    return int(t_s * 1e6) & 0xFFFFFFFF
