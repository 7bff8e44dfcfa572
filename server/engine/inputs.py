"""The player's force on each baton tip, from every source the engine accepts at once.

- ``Pulses``: stroke-shaped force pulses (a half sine of a peak force over a press time), one per
  bell at a time: from MIDI note-ons, scripted performances, the server's ``stroke`` command and
  the teacher's haptic cues. A stroke's press stops when its bell sounds, and its hand then
  follows the baton back up for a moment (the follow-through, below).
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

from dynamics import layout as L

RAMP_S = 0.005  # press and release ramps of HeldForces

# The follow-through: after its strike a stroke's hand stays on the baton and follows it back up,
# a light damped finger that pushes but never pulls (no spring: it holds nothing down). It lets
# the baton rise at FOLLOW_RISE_M_S and resists anything faster with a damping of the action's
# tip mass / FOLLOW_TAU_S, so it takes the clapper's rebound and the action comes back to
# détente too slowly to bounce its clapper back onto the bell; it lifts off after FOLLOW_S.
FOLLOW_S = 0.25
FOLLOW_TAU_S = 0.025
FOLLOW_RISE_M_S = 0.15
FOLLOW_STIFFNESS_N_M = 1e-6  # the kernel's finger needs a stiffness > 0; this one is nil
LET_OFF_S = 0.3  # a strike this long after a stroke's press has ended is still that stroke's


class Pulses:
    """At most one stroke pulse per bell; a new one replaces the old. A stroke may be held: once
    past its peak its force does not fall below ``hold_n`` until ``release`` (a key kept down).

    A stroke's press stops at its strike (``struck``): pressing on into the clapper's kick-back
    would sound the bell again. Unless held, the hand then follows the baton back up for
    ``FOLLOW_S``: the action's virtual finger (``fingers``, the action's ``inputs`` array) becomes
    a damper of ``tip_mass_kg / FOLLOW_TAU_S`` (N·s/m) on anything faster than ``FOLLOW_RISE_M_S``
    going up, pushing only, which takes the rebound's energy: the clapper does not come back to
    the bell a second time. ``follow`` (each tick) lifts the finger off when the time is up."""

    def __init__(
        self, n_bells: int, tip_mass_kg: np.ndarray | None = None, fingers: np.ndarray | None = None
    ) -> None:
        self.start = np.full(n_bells, -1.0)
        self.peak = np.zeros(n_bells)
        self.press = np.ones(n_bells)
        self.hold = np.zeros(n_bells)
        self.until_strike = np.zeros(n_bells, dtype=bool)
        self._held = np.zeros(n_bells)
        self._phase = np.zeros(n_bells)
        self._active = np.zeros(n_bells, dtype=bool)
        self._check = np.zeros(n_bells, dtype=bool)
        # the follow-through
        mass = np.ones(n_bells) if tip_mass_kg is None else np.asarray(tip_mass_kg, dtype=float)
        self.follow_damping = mass / FOLLOW_TAU_S  # N·s/m
        self.follow_until = np.full(n_bells, -1.0)  # engine time the finger lifts off (-1: none)
        self.fingers = fingers  # the action's (N_INPUTS, n_bells) inputs, or None: no fingers
        self._ended = np.zeros(n_bells, dtype=bool)
        self._live = False  # a pulse to come or under way, or a hold: value() has work
        self._any_following = False
        self._following = np.zeros(n_bells, dtype=bool)
        self._struck = np.zeros(n_bells, dtype=bool)  # the stroke has had its strike

    def stroke(
        self,
        index: int,
        peak_n: float,
        press_s: float,
        t_s: float,
        hold_n: float = 0.0,
        until_strike: bool = True,
    ) -> None:
        """Start a stroke at ``t_s`` (a follow-through under way ends: the hand strikes again).
        ``until_strike`` (the default, every stroke the engine makes): the press ends when the
        bell sounds, as a player's stroke does, and the follow-through begins; False keeps a
        whole half sine pressing on through its strike (and no follow-through)."""
        self.lift(index)
        self.start[index] = t_s
        self.peak[index] = peak_n
        self.press[index] = press_s
        self.hold[index] = hold_n
        self.until_strike[index] = until_strike
        self._struck[index] = False
        self._live = True

    def stroking(self, index: int, t_s: float) -> bool:
        """Whether a strike of bell ``index`` at ``t_s`` is its stroke's first (pressing, or just
        done: the clapper flies on after the press, LET_OFF_S at most)."""
        start = self.start[index]
        return bool(
            not self._struck[index] and 0.0 <= start <= t_s <= start + self.press[index] + LET_OFF_S
        )

    def struck(self, index: int, t_s: float, follow: bool = True) -> None:
        """The bell sounded at ``t_s``. If it was this stroke's first strike and the stroke
        presses until the strike, the press stops (its hold, if any, remains until released)
        and, with ``follow`` and no hold, the follow-through begins."""
        if not self.stroking(index, t_s):
            return
        self._struck[index] = True
        if not self.until_strike[index]:
            return  # a whole half sine: it presses on
        self.until_strike[index] = False
        self.start[index] = -1.0  # the rise and fall stop; a hold stays (see value)
        u = self.fingers
        if not follow or self.hold[index] > 0.0 or u is None:
            return
        u[L.U_FINGER_TARGET, index] = 0.0
        u[L.U_FINGER_SPEED, index] = -FOLLOW_RISE_M_S
        u[L.U_FINGER_STIFFNESS, index] = FOLLOW_STIFFNESS_N_M
        u[L.U_FINGER_DAMPING, index] = self.follow_damping[index]
        self.follow_until[index] = t_s + FOLLOW_S
        self._following[index] = True
        self._any_following = True

    def following(self, index: int) -> bool:
        return bool(self._following[index])

    def lift(self, index: int) -> None:
        """End bell ``index``'s follow-through now, if one is under way."""
        if self._following[index]:
            self._following[index] = False
            self.follow_until[index] = -1.0
            if self.fingers is not None:
                self.fingers[L.U_FINGER_STIFFNESS, index] = 0.0

    def cancel(self, index: int) -> None:
        """Take the hand off bell ``index`` now: a stroke under way or held ends where it is,
        a following hand lifts (a performance stopped)."""
        self.lift(index)
        self.start[index] = -1.0
        self.hold[index] = 0.0
        self.until_strike[index] = False
        self._active[index] = False

    def busy(self) -> bool:
        """A stroke under way or held, or a finger following a baton up."""
        return bool(self._active.any() or self.hold.any() or self._following.any())

    def follow(self, t_s: float) -> None:
        """Lift off every follow-through whose time is up (each tick; allocates nothing)."""
        if not self._any_following:
            return
        ended = self._ended
        np.less_equal(self.follow_until, t_s, out=ended)
        np.logical_and(ended, self._following, out=ended)
        if ended.any():
            if self.fingers is not None:
                np.copyto(self.fingers[L.U_FINGER_STIFFNESS], 0.0, where=ended)
            np.copyto(self.follow_until, -1.0, where=ended)
            np.logical_xor(self._following, ended, out=self._following)
            self._any_following = bool(self._following.any())

    def release(self, index: int) -> None:
        """Let go of a held stroke (its rise and fall, if still under way, complete)."""
        self.hold[index] = 0.0

    def value(self, t_s: float, out: np.ndarray) -> np.ndarray:
        """Add every active pulse's force at ``t_s`` into ``out`` (nothing to do, at no cost,
        once every pulse has ended and nothing is held)."""
        if not self._live:
            return out
        ph, active, check = self._phase, self._active, self._check
        np.subtract(t_s, self.start, out=ph)
        np.divide(ph, self.press, out=ph)
        np.greater_equal(self.start, 0.0, out=active)
        np.less(ph, 1.0, out=check)
        np.logical_and(active, check, out=active)  # to come or under way
        self._live = bool(active.any() or self.hold.any())
        np.greater_equal(ph, 0.0, out=check)
        np.logical_and(active, check, out=active)  # under way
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
        self._live = False  # a force or a target not zero: value() has work

    def press(self, index: int, force_n: float) -> None:
        self.target[index] = force_n
        self._live = True

    def hold(self, index: int) -> None:
        self.target[index] = self.current[index]

    def release(self, index: int) -> None:
        self.target[index] = 0.0

    def drag(self, index: int, force_n: float) -> None:
        self.target[index] = force_n
        self.current[index] = force_n
        self._live = True

    def value(self, tick_s: float, out: np.ndarray) -> np.ndarray:
        """Move each force toward its target by one tick of ramp; add it into ``out`` (at no
        cost once every force and target is zero)."""
        if not self._live:
            return out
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
        self._live = bool(self.target.any() or self.current.any())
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
            stroke = ScriptedStroke(
                float(s["t"]), int(s["bell"]), float(s["peak_n"]), float(s.get("press_s", 0.15))
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: stroke {i}: missing or bad {e}") from None
        if not (stroke.t_s >= 0 and stroke.peak_n >= 0 and 0.01 <= stroke.press_s <= 2.0):
            raise ValueError(f"{path}: stroke {i}: t >= 0, peak_n >= 0, press_s in [0.01, 2]")
        out.append(stroke)
    return sorted(out, key=lambda s: s.t_s)


class Performance:
    """Feeds a scripted performance into ``Pulses`` as engine time passes."""

    def __init__(
        self, strokes: list[ScriptedStroke], bell_index: dict[int, int], start_s: float = 0.0
    ) -> None:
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
