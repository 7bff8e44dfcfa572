"""The host's side of the haptic device: handshake, limits, commands, states, watchdog, reconnect.

The real-time loop calls ``poll`` once a tick (non-blocking reads: the newest force and position
of every baton), then reads ``forces`` and sends ``command``. The host's watchdog: no state for
``stale_after_s`` marks the device stale, and so do states that come but late (the command
they echo was sent more than ``max_round_trip_s`` ago: a steady delay on the line). While stale
the host reports a communication fault, hears no force from the device and sends no set-points;
a device gone silent is heard again on its next state that is not late, one heard late gets an
all-limp command each tick until one of those comes back promptly; then a fresh handshake. A
broken channel is reopened every ``reopen_s`` without anyone restarting anything. A baton with
no hand sensed contributes no force (a released baton is not pushed by sensor noise).

With ``lockstep_s`` > 0, ``poll`` waits (up to that long) for the state that echoes the latest
command sent: with a device in lockstep (``SimulatedDevice(lockstep=True)``) each tick of the
engine then reads the device's answer to the tick before, whenever either is scheduled. The
device is then stale when that wait runs out (it speaks only when spoken to, so the time since
its last state says nothing), and an echo is late past the wait (``max_round_trip_s`` defaults
to ``lockstep_s``)."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from hw_bridge.channel import Channel, open_channel
from hw_bridge.errors import ChannelError
from hw_bridge.messages import (
    DEVICE_MESSAGES,
    BatonCommand,
    BatonLimits,
    Capabilities,
    Command,
    Fault,
    Hello,
    Limits,
    State,
    Status,
)
from hw_bridge.protocol import Decoder, SequenceTracker, encode

log = logging.getLogger("carillon.device")
_HAND, _LIMP = int(Status.HAND), int(Status.LIMP)
_LATCHED = 0xFF & ~int(Fault.TIMER)  # faults that stay until the host re-enables the baton

RESET_S = 0.1
TIMED_KEPT = 1024  # commands whose send time is kept: a second at 1 kHz (a longer round trip
# is never measured, and the device, stale, stays so)
HELLO_RETRY_S = 0.2


@dataclass
class DeviceHealth:
    """What the engine reports upward about its device."""

    url: str
    connected: bool = False
    stale: bool = True
    name: str = ""
    faults: int = 0
    states: int = 0
    lost_states: int = 0
    reopens: int = 0
    stale_events: int = 0
    handshakes: int = 0
    late_states: int = 0  # states that came too late to be believed (a steady delay)
    round_trip_ms: float = 0.0
    decoder: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        d = dict(self.__dict__)
        d["faults"] = [f.name for f in Fault if f & Fault(self.faults) and f.name]
        return d


class DeviceHost:
    """Drive the batons of the device at ``url``; baton ``i`` plays bell column
    ``columns[i]``. ``limits`` (one per baton) are sent after every handshake."""

    def __init__(
        self,
        url: str,
        columns: list[int],
        limits: list[BatonLimits],
        watchdog_ms: int = 5,
        stale_after_s: float = 0.005,
        reopen_s: float = 0.2,
        hand_threshold_n: float = 0.3,
        max_round_trip_s: float | None = None,
        lockstep_s: float = 0.0,
    ) -> None:
        if len(limits) != len(columns):
            raise ValueError("one BatonLimits per baton")
        self.url = url
        self.columns = np.asarray(columns, dtype=np.int64)
        self.limits = limits
        self.watchdog_ms = watchdog_ms
        self.stale_after_s = stale_after_s
        if max_round_trip_s is None:  # (in lockstep a round trip is late past the wait)
            max_round_trip_s = lockstep_s if lockstep_s > 0.0 else 4 * stale_after_s
        self.max_round_trip_s = max_round_trip_s
        self.reopen_s = reopen_s
        self.hand_threshold_n = hand_threshold_n
        self.lockstep_s = lockstep_s
        n = len(columns)
        self.force_n = np.zeros(n)
        self.position_m = np.zeros(n)
        self.status = np.zeros(n, dtype=np.int64)
        self.health = DeviceHealth(url)
        self._channel: Channel | None = None
        self._decoder = Decoder(accept=DEVICE_MESSAGES)
        self._seqs = SequenceTracker()
        self._seq = 0
        self._last_state = 0.0
        self._sent_at: dict[int, float] = {}
        self._late_since: float | None = None  # since when every measured echo is late
        self._last_echo = -1
        self._commanded_seq: int | None = None  # the latest set-points sent (lockstep waits)
        self._echoed_seq = -1  # what the latest state echoes
        self._stop = threading.Event()
        self._reopener = threading.Thread(
            target=self._reopen_loop, name="device-reopen", daemon=True
        )
        self._last_open = 0.0
        self._last_hello = 0.0
        self._lock = threading.Lock()
        self._reset: set[int] = set()
        self._last_reset = 0.0

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._last_open = time.monotonic()
        self._open()
        self._reopener.start()

    def stop(self) -> None:
        self._stop.set()
        self._reopener.join(2.0)
        with self._lock:
            if self._channel is not None:
                self._send_disable()
                self._channel.close()
                self._channel = None

    def _open(self) -> bool:
        try:
            channel = open_channel(self.url, role="host")
        except ChannelError as e:
            log.info("device %s not reachable: %s", self.url, e)
            return False
        with self._lock:
            self._channel = channel
        self.health.connected = True
        self._handshake()
        return True

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _now_us(self) -> int:
        return int(time.monotonic() * 1e6) & 0xFFFFFFFF

    def _send(self, frame: bytes) -> None:
        ch = self._channel
        if ch is None:
            return
        try:
            ch.send(frame)
        except ChannelError:
            self._lose()

    def _handshake(self) -> None:
        self._last_hello = time.monotonic()
        self.health.handshakes += 1
        self._send(encode(Hello(self._next_seq(), self._now_us(), self.watchdog_ms)))
        self._send(encode(Limits(self._next_seq(), self._now_us(), tuple(self.limits))))

    def _send_disable(self, timed: bool = False) -> None:
        """Every baton limp; ``timed``: its echo measures the round trip (a probe)."""
        batons = tuple(BatonCommand(i, False, 0.0) for i in range(len(self.columns)))
        seq = self._next_seq()
        if timed:
            self._timed(seq)
        self._send(encode(Command(seq, self._now_us(), batons)))

    def _timed(self, seq: int) -> None:
        """Note when command ``seq`` went out (its echo gives the round trip); the newest
        ``TIMED_KEPT`` only."""
        self._sent_at[seq] = time.monotonic()
        if len(self._sent_at) > TIMED_KEPT:
            self._sent_at.pop(next(iter(self._sent_at)))

    def _lose(self) -> None:
        with self._lock:
            ch, self._channel = self._channel, None
        if ch is not None:
            ch.close()
        self.health.connected = False
        self.health.stale = True

    # -- reconnecting ------------------------------------------------------------------------
    def _reopen_loop(self) -> None:
        """While the channel is lost, try to open it again every ``reopen_s``."""
        while not self._stop.wait(self.reopen_s / 4):
            if self._channel is None and time.monotonic() - self._last_open >= self.reopen_s:
                self._last_open = time.monotonic()
                if self._open():
                    self.health.reopens += 1

    # -- the real-time loop's calls ----------------------------------------------------------
    def poll(self, max_reads: int = 32) -> None:
        """Take whatever the device has sent (non-blocking reads), then check the watchdog.
        Called by the real-time loop once a tick: reading on that thread, rather than on a
        reader thread of its own, keeps the loop from waiting for the interpreter lock held by
        a thread the OS has not scheduled."""
        ch = self._channel
        if ch is not None:
            for _ in range(max_reads):
                if not self._read(ch, 0.0):
                    break
            if self.lockstep_s > 0.0 and self._commanded_seq is not None:
                deadline = time.monotonic() + self.lockstep_s
                while self._echoed_seq != self._commanded_seq and self._channel is ch:
                    left = deadline - time.monotonic()
                    if left <= 0.0:
                        break
                    self._read(ch, left)
            # a device that has not answered (not there yet, restarted, lost our hello):
            # say hello again, every HELLO_RETRY_S
            now = time.monotonic()
            if self.health.stale and now - self._last_hello >= HELLO_RETRY_S:
                self._handshake()
        self._check_stale()

    def _read(self, ch: Channel, timeout_s: float) -> bool:
        """Take one read's messages; False when nothing came (or the channel broke)."""
        try:
            data = ch.recv(timeout_s)
        except ChannelError:
            self._lose()
            return False
        if not data:
            return False
        for msg in self._decoder.feed(data):
            self._take(msg)
        return True

    def _take(self, msg: object) -> None:
        now = time.monotonic()
        if isinstance(msg, State):
            self.health.lost_states += self._seqs.observe(msg.seq)
            self._echoed_seq = msg.echo_seq
            # the age of the command this state echoes (kept, not popped: a state echoing an
            # old command is a late state however often that command was echoed before)
            sent = self._sent_at.get(msg.echo_seq)
            prompt = None  # unknown: an echo of nothing we timed
            if sent is not None:
                if msg.echo_seq != self._last_echo:
                    self._last_echo = msg.echo_seq
                    self.health.round_trip_ms = (now - sent) * 1e3
                prompt = now - sent <= self.max_round_trip_s
                if prompt:
                    self._late_since = None
                elif self._late_since is None:
                    self._late_since = now
            late_for = None if self._late_since is None else now - self._late_since
            late = late_for is not None
            # A device gone stale for lateness is believed again only on a prompt echo of one
            # of the limp commands sent meanwhile; one gone silent, on any state not late. One
            # that is heard stops being so when its echoes have been late for
            # max_round_trip_s: a steady delay, not the burst of late echoes that one
            # unscheduled moment of this thread leaves.
            if self.health.stale:
                heard = prompt is True if late else prompt is not False
            else:
                heard = late_for is None or late_for < self.max_round_trip_s
            if late and not heard:
                self.health.late_states += 1
            faults = 0 if heard else int(Fault.COMMUNICATION)
            for b in msg.batons:
                if 0 <= b.index < self.force_n.size:
                    status, baton_faults = int(b.status), int(b.faults)  # (ints: flags are slow)
                    hand = bool(status & _HAND) or b.force_n > self.hand_threshold_n
                    # an unheard state's force is a hand of long ago: not felt
                    self.force_n[b.index] = b.force_n if hand and heard else 0.0
                    self.position_m[b.index] = b.position_m
                    self.status[b.index] = status
                    faults |= baton_faults
                    if baton_faults & _LATCHED and status & _LIMP:
                        self._reset.add(b.index)  # an enable 0 → 1 edge re-arms it
            self.health.faults = faults
            self.health.states += 1
            was_stale = self.health.stale
            self._last_state = now
            if heard:
                self.health.stale = False
                if was_stale and self.health.states > 1:
                    self._handshake()  # a fresh session after a gap
            elif not was_stale:
                self.health.stale = True
                self.health.stale_events += 1
        elif isinstance(msg, Capabilities):
            self._seqs.observe(msg.seq)  # one sequence across all the device's messages
            self.health.name = msg.name
            self._fit_limits(msg)
        s = self._decoder.stats
        self.health.decoder = {"frames": s.frames, "dropped": s.dropped}

    def _fit_limits(self, caps: Capabilities) -> None:
        """Never ask more of a device than it declares it can do: clamp the profile's limits
        to its capabilities and send them again if that changed them."""
        fitted = [
            replace(
                lim,
                max_force_n=min(lim.max_force_n, caps.max_force_n),
                max_velocity_m_s=min(lim.max_velocity_m_s, caps.max_velocity_m_s),
                max_position_m=min(lim.max_position_m, caps.travel_m),
            )
            for lim in self.limits
        ]
        if fitted != self.limits:
            self.limits = fitted
            self._send(encode(Limits(self._next_seq(), self._now_us(), tuple(fitted))))

    def _check_stale(self) -> None:
        if self.health.stale:
            return
        if self.lockstep_s > 0.0:  # a device in lockstep speaks when spoken to: is it answering?
            silent = self._commanded_seq is not None and self._echoed_seq != self._commanded_seq
        else:
            silent = time.monotonic() - self._last_state > self.stale_after_s
        if silent:
            self.health.stale = True
            self.health.stale_events += 1
            self.health.faults = int(Fault.COMMUNICATION)
            self.force_n[:] = 0.0

    def command(self, positions_m: np.ndarray, velocities_m_s: np.ndarray) -> bool:
        """Send one tick's set-points (m, m/s; one per baton). Not sent while stale: a device
        the host cannot hear in time gets every baton limp instead. Returns whether the
        set-points were sent."""
        if self._channel is None:
            return False
        if self.health.stale:
            self._commanded_seq = None  # no set-points out: nothing for lockstep to wait for
            if self._late_since is not None:  # heard late: all limp, and is it prompt again?
                self._send_disable(timed=True)
            return False
        seq = self._next_seq()
        now = time.monotonic()
        # a baton the device made safe after a fault gets enable off, then on again next tick
        # (the device's reset), at most every RESET_S
        reset = self._reset if now - self._last_reset >= RESET_S else set()
        if reset:
            self._reset = set()
            self._last_reset = now
        batons = tuple(
            BatonCommand(i, i not in reset, float(positions_m[i]), float(velocities_m_s[i]))
            for i in range(positions_m.size)
        )
        self._timed(seq)
        self._commanded_seq = seq
        self._send(encode(Command(seq, self._now_us(), batons)))
        return True

    def forces(self) -> np.ndarray:
        """The newest player force (N) per baton (zero while stale or without a hand)."""
        return self.force_n
