"""The messages between the host (the engine) and an actuator controller (the device).

Plain frozen dataclasses, SI units; the wire form (fixed-point integers, framing, CRC) is
``hw_bridge.protocol``'s business and ``docs/hardware.md`` documents it for firmware authors.
Every message carries the sender's sequence number (``seq``, 16 bits, wrapping) and the
sender's clock (``time_us``, 32 bits of microseconds, wrapping).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntFlag

PROTOCOL_VERSION = 1
MAX_BATONS = 64


class Status(IntFlag):
    """What a baton is doing (device → host)."""

    ENABLED = 1  # the servo is driving the baton
    LIMP = 2  # the device made the baton safe: no current, the baton free on its beams
    HAND = 4  # a hand is sensed on the baton
    AT_LIMIT = 8  # a force, velocity or travel limit is clipping the command


class Fault(IntFlag):
    """Why a baton or the device is not as commanded. Latched until the host re-enables."""

    OVER_FORCE = 1
    OVER_VELOCITY = 2
    OVER_TRAVEL = 4
    COMMUNICATION = 8  # commands stopped for longer than the watchdog allows
    TIMER = 16  # the device's own loop overran
    DEVICE = 32  # the amplifier or sensor reports a fault


@dataclass(frozen=True)
class BatonCommand:
    """Host → device, one baton: drive it to ``position_m`` (tip travel from détente, down +)
    with ``velocity_m_s`` as feed-forward, or let it go limp when ``enable`` is false."""

    index: int
    enable: bool
    position_m: float
    velocity_m_s: float = 0.0


@dataclass(frozen=True)
class BatonLimits:
    """Host → device, one baton: what the servo must never exceed."""

    index: int
    max_force_n: float
    max_velocity_m_s: float
    min_position_m: float
    max_position_m: float


@dataclass(frozen=True)
class BatonState:
    """Device → host, one baton: the player's force (N, down +) estimated by the device, the
    measured tip position (m) and velocity (m/s), and flags."""

    index: int
    force_n: float
    position_m: float
    velocity_m_s: float
    status: Status = Status(0)
    faults: Fault = Fault(0)


@dataclass(frozen=True)
class Hello:
    """Host → device: open a session; the device answers with ``Capabilities``.
    ``watchdog_ms``: the device goes limp when no command has come for this long."""

    seq: int
    time_us: int
    watchdog_ms: int
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class Command:
    """Host → device, every control tick: set-points for some or all batons."""

    seq: int
    time_us: int
    batons: tuple[BatonCommand, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class Limits:
    """Host → device, after ``Hello`` and whenever a profile changes."""

    seq: int
    time_us: int
    batons: tuple[BatonLimits, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class Capabilities:
    """Device → host, answering ``Hello``: what it can do."""

    seq: int
    time_us: int
    n_batons: int
    max_force_n: float
    max_velocity_m_s: float
    travel_m: float
    name: str
    version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class State:
    """Device → host, every device tick: every baton's state. ``echo_seq`` is the ``seq`` of
    the last ``Command`` the device received (the host measures its round trip with it)."""

    seq: int
    time_us: int
    echo_seq: int
    batons: tuple[BatonState, ...] = field(default_factory=tuple)


Message = Hello | Command | Limits | Capabilities | State
HOST_MESSAGES = (Hello, Command, Limits)
DEVICE_MESSAGES = (Capabilities, State)
