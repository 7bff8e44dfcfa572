"""The player's force on each baton tip, from every source the engine accepts at once.

- ``Pulses``: stroke-shaped force pulses (a half sine of a peak force over a press time), one per
  bell at a time: from MIDI note-ons, scripted performances, the server's ``stroke`` command and
  the teacher's haptic cues.
- ``HeldForces``: the server's ``force`` commands: ``press`` (ramp to a force and keep it),
  ``hold`` (keep the present force), ``release`` (ramp to zero), ``drag`` (follow a continuously
  updated force).
- the device's measured force, added by the engine for the bells it drives.

Arrays are preallocated; ``value(t, out)`` writes into the caller's array (no allocation per
tick). Forces in N at the tip, down +; times in s of engine time.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

RAMP_S = 0.005  # press and release ramps of HeldForces


class Pulses:
    """At most one stroke pulse per bell; a new one replaces the old. A stroke may be held: once
    past its peak its force does not fall below ``hold_n`` until ``release`` (a key kept down)."""

    def __init__(self, n_bells: int) -> None:
        self.start = np.full(n_bells, -1.0)
        self.peak = np.zeros(n_bells)
        self.press = np.ones(n_bells)
        self.hold = np.zeros(n_bells)
        self.until_strike = np.zeros(n_bells, dtype=bool)
        self._held = np.zeros(n_bells)
        self._phase = np.zeros(n_bells)
        self._active = np.zeros(n_bells, dtype=bool)
        self._check = np.zeros(n_bells, dtype=bool)

    def stroke(self, index: int, peak_n: float, press_s: float, t_s: float,
               hold_n: float = 0.0, until_strike: bool = False) -> None:
        """Start a stroke at ``t_s``. ``until_strike``: the press ends when the bell sounds, as
        a player's stroke does (no pushing on into the clapper's kick-back)."""
        self.start[index] = t_s
        self.peak[index] = peak_n
        self.press[index] = press_s
        self.hold[index] = hold_n
        self.until_strike[index] = until_strike

    def struck(self, index: int) -> None:
        """The bell sounded: a stroke pressing until the strike stops pressing (its hold, if
        any, remains until released)."""
        if self.until_strike[index]:
            self.until_strike[index] = False
            self.start[index] = -1.0  # the rise and fall stop; a hold stays (see value)

    def release(self, index: int) -> None:
        """Let go of a held stroke (its rise and fall, if still under way, complete)."""
        self.hold[index] = 0.0

    def value(self, t_s: float, out: np.ndarray) -> np.ndarray:
        """Add every active pulse's force at ``t_s`` into ``out``."""
        ph, active, check = self._phase, self._active, self._check
        np.subtract(t_s, self.start, out=ph)
        np.divide(ph, self.press, out=ph)
        np.greater_equal(self.start, 0.0, out=active)
        np.greater_equal(ph, 0.0, out=check)
        np.logical_and(active, check, out=active)
        np.less(ph, 1.0, out=check)
        np.logical_and(active, check, out=active)
        # the hold applies from the peak on (and after the stroke has ended, until released)
        held = self._held
        np.greater_equal(ph, 0.5, out=check)
        np.multiply(self.hold, check, out=held)
        np.clip(ph, 0.0, 1.0, out=ph)
        np.multiply(ph, math.pi, out=ph)
        np.sin(ph, out=ph)
        np.multiply(ph, self.peak, out=ph)
        np.multiply(ph, active, out=ph)
        np.maximum(ph, held, out=ph)
        np.add(out, ph, out=out)
        return out


class HeldForces:
    """The server's continuous force commands per bell, with short ramps."""

    def __init__(self, n_bells: int) -> None:
        self.target = np.zeros(n_bells)
        self.current = np.zeros(n_bells)
        self._step = np.zeros(n_bells)
        self._limit = np.zeros(n_bells)

    def press(self, index: int, force_n: float) -> None:
        self.target[index] = force_n

    def hold(self, index: int) -> None:
        self.target[index] = self.current[index]

    def release(self, index: int) -> None:
        self.target[index] = 0.0

    def drag(self, index: int, force_n: float) -> None:
        self.target[index] = force_n
        self.current[index] = force_n

    def value(self, tick_s: float, out: np.ndarray) -> np.ndarray:
        """Move each force toward its target by one tick of ramp; add it into ``out``."""
        s = self._step
        np.subtract(self.target, self.current, out=s)
        # the ramp covers the gap in RAMP_S, at least 1 N per tick so small steps are quick
        limit = self._limit
        np.abs(self.target, out=limit)
        np.maximum(limit, 1.0, out=limit)
        np.multiply(limit, tick_s / RAMP_S, out=limit)
        np.minimum(s, limit, out=s)
        np.negative(limit, out=limit)
        np.maximum(s, limit, out=s)
        np.add(self.current, s, out=self.current)
        np.add(out, self.current, out=out)
        return out


@dataclass(frozen=True)
class ScriptedStroke:
    """One stroke of a scripted performance: at ``t_s`` (s from the start), bell number
    ``bell`` gets a half-sine press of ``peak_n`` (N) lasting ``press_s`` (s)."""

    t_s: float
    bell: int
    peak_n: float
    press_s: float


def load_performance(path: str | Path) -> list[ScriptedStroke]:
    """Read a performance file: ``{"strokes": [{"t": s, "bell": n, "peak_n": N, "press_s": s},
    ...]}``; ``ValueError`` naming the stroke and key that is wrong."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read a performance: {e}") from None
    strokes = doc.get("strokes") if isinstance(doc, dict) else None
    if not isinstance(strokes, list):
        raise ValueError(f"{path}: a performance is an object with a 'strokes' list")
    out = []
    for i, s in enumerate(strokes):
        try:
            stroke = ScriptedStroke(float(s["t"]), int(s["bell"]), float(s["peak_n"]),
                                    float(s.get("press_s", 0.15)))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: stroke {i}: missing or bad {e}") from None
        if not (stroke.t_s >= 0 and stroke.peak_n >= 0 and 0.01 <= stroke.press_s <= 2.0):
            raise ValueError(f"{path}: stroke {i}: t >= 0, peak_n >= 0, press_s in [0.01, 2]")
        out.append(stroke)
    return sorted(out, key=lambda s: s.t_s)


class Performance:
    """Feeds a scripted performance into ``Pulses`` as engine time passes."""

    def __init__(self, strokes: list[ScriptedStroke], bell_index: dict[int, int],
                 start_s: float = 0.0) -> None:
        unknown = sorted({s.bell for s in strokes} - set(bell_index))
        if unknown:
            raise ValueError(f"performance names bells this instrument lacks: {unknown}")
        self.strokes = strokes
        self.bell_index = bell_index
        self.start_s = start_s
        self.next = 0

    @property
    def done(self) -> bool:
        return self.next >= len(self.strokes)

    def due(self, t_s: float, pulses: Pulses) -> int:
        """Start every stroke due by ``t_s``; returns how many started."""
        started = 0
        while self.next < len(self.strokes) and self.start_s + self.strokes[self.next].t_s <= t_s:
            s = self.strokes[self.next]
            pulses.stroke(self.bell_index[s.bell], s.peak_n, s.press_s, self.start_s + s.t_s)
            self.next += 1
            started += 1
        return started
