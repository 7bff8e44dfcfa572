"""The virtual finger: a script of strokes that the simulated device's batons feel.

A stroke presses one baton's tip (force N, down +) with a half sine: up to ``peak_n`` over
``press_s / 2``, held at ``peak_n`` for ``hold_s``, back to zero over ``press_s / 2``; then the
finger leaves the baton (no contact, no force, even if the baton comes back up under it), or,
with ``follow_s``, follows it back up for that long as a player's hand does: it lets the baton
rise at ``follow_rise_m_s`` and resists anything faster with ``follow_damping_n_s_m`` (pushing,
never pulling), so that it takes the clapper's rebound and the bell does not sound twice.

This force profile is exactly what the lead's "pure simulation" comparison applies directly
to the model's baton tip: the simulated device measures it through its actuator (as the real
device would), so comparing the two runs shows what the haptic loop adds.

A script in JSON is a list of objects with the keys of ``Stroke``::

    [{"baton": 0, "start_s": 0.5, "peak_n": 20, "press_s": 0.1},
     {"baton": 1, "start_s": 1.0, "peak_n": 8, "press_s": 0.2, "hold_s": 0.3},
     {"baton": 2, "start_s": 1.5, "peak_n": 40, "press_s": 0.15, "follow_s": 0.25,
      "follow_damping_n_s_m": 120}]
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import Any


@dataclass(frozen=True)
class Stroke:
    """One press: on ``baton`` (0-based), from ``start_s`` (s, on the finger's clock), up to
    ``peak_n`` (N), lasting ``press_s`` (s) plus ``hold_s`` (s) at the peak."""

    baton: int
    start_s: float
    peak_n: float
    press_s: float
    hold_s: float = 0.0
    follow_s: float = 0.0
    follow_damping_n_s_m: float = 0.0
    follow_rise_m_s: float = 0.15

    def __post_init__(self) -> None:
        if isinstance(self.baton, bool) or not isinstance(self.baton, int):
            raise ValueError(f"Stroke.baton must be an integer >= 0, got {self.baton!r}")
        for name, problem in _problems(
            self.baton,
            self.start_s,
            self.peak_n,
            self.press_s,
            self.hold_s,
            self.follow_s,
            self.follow_damping_n_s_m,
            self.follow_rise_m_s,
        ):
            raise ValueError(f"Stroke.{name} {problem}")

    @property
    def press_end_s(self) -> float:
        """When the press ends (s): the follow-through, if any, begins."""
        return self.start_s + self.press_s + self.hold_s

    @property
    def end_s(self) -> float:
        """When the finger leaves the baton (s)."""
        return self.press_end_s + self.follow_s

    def force_n(self, t_s: float, velocity_m_s: float = 0.0) -> float:
        """This stroke's force at ``t_s`` (N) on a baton moving at ``velocity_m_s`` (m/s, down
        +); zero outside it."""
        tau = t_s - self.start_s
        half = 0.5 * self.press_s
        if tau < 0.0 or t_s >= self.end_s:
            return 0.0
        if tau >= self.press_s + self.hold_s:  # following the baton up
            return self.follow_damping_n_s_m * max(0.0, -velocity_m_s - self.follow_rise_m_s)
        if tau < half:
            return self.peak_n * math.sin(math.pi * tau / self.press_s)
        if tau < half + self.hold_s:
            return self.peak_n
        return self.peak_n * math.sin(math.pi * (tau - self.hold_s) / self.press_s)


class Finger:
    """Plays a script. Strokes may overlap on one baton: the finger pushes with the larger."""

    def __init__(self, strokes: Iterable[Stroke]) -> None:
        self.strokes: tuple[Stroke, ...] = tuple(sorted(strokes, key=lambda s: s.start_s))
        by_baton: dict[int, list[Stroke]] = {}
        for stroke in self.strokes:
            by_baton.setdefault(stroke.baton, []).append(stroke)
        self._strokes = by_baton
        self._starts = {b: [s.start_s for s in ss] for b, ss in by_baton.items()}
        self._longest = {b: max(s.end_s - s.start_s for s in ss) for b, ss in by_baton.items()}

    @property
    def batons(self) -> frozenset[int]:
        """The batons the script touches."""
        return frozenset(self._strokes)

    @property
    def end_s(self) -> float:
        """When the last stroke ends (s); 0 for an empty script."""
        return max((s.end_s for s in self.strokes), default=0.0)

    def _active(self, baton: int, t_s: float) -> list[Stroke]:
        strokes = self._strokes.get(baton)
        if not strokes:
            return []
        k = bisect.bisect_right(self._starts[baton], t_s)
        earliest = t_s - self._longest[baton]
        active = []
        while k > 0 and strokes[k - 1].start_s > earliest - 1e-12:
            k -= 1
            if strokes[k].start_s <= t_s < strokes[k].end_s:
                active.append(strokes[k])
        return active

    def force_n(self, baton: int, t_s: float, velocity_m_s: float = 0.0) -> float:
        """The finger's force on ``baton`` at ``t_s`` (N, down +), the baton moving at
        ``velocity_m_s`` (m/s, down +: what a following hand feels)."""
        return max((s.force_n(t_s, velocity_m_s) for s in self._active(baton, t_s)), default=0.0)

    def touching(self, baton: int, t_s: float) -> bool:
        """True while a stroke on ``baton`` is under way."""
        return bool(self._active(baton, t_s))


def repeated(
    baton: int, start_s: float, count: int, interval_s: float, peak_n: float, press_s: float
) -> list[Stroke]:
    """``count`` equal strokes ``interval_s`` apart: repeated notes, each (when ``interval_s``
    is short) on a baton still moving from the one before."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    if not (math.isfinite(interval_s) and interval_s > 0.0):
        raise ValueError(f"interval_s must be a finite number > 0, got {interval_s!r}")
    return [Stroke(baton, start_s + k * interval_s, peak_n, press_s) for k in range(count)]


def load_script(text: str) -> list[Stroke]:
    """Strokes from a JSON script (see the module docstring). A ``ValueError`` names the
    stroke's index and the key at fault."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"script is not JSON: {exc}") from None
    if not isinstance(data, list):
        raise ValueError(f"script must be a JSON list of strokes, got {type(data).__name__}")
    return [_stroke(k, item) for k, item in enumerate(data)]


def dump_script(strokes: Iterable[Stroke]) -> str:
    """The JSON form ``load_script`` reads."""
    return json.dumps([{f.name: getattr(s, f.name) for f in fields(Stroke)} for s in strokes])


_KEYS = tuple(f.name for f in fields(Stroke))
_REQUIRED = ("baton", "start_s", "peak_n", "press_s")
_NUMBERS = _KEYS[1:]


def _stroke(k: int, item: Any) -> Stroke:
    if not isinstance(item, dict):
        raise ValueError(f"stroke {k}: must be an object, got {type(item).__name__}")
    for key in item:
        if key not in _KEYS:
            raise ValueError(f"stroke {k}: unknown key {key!r} (keys: {', '.join(_KEYS)})")
    for key in _REQUIRED:
        if key not in item:
            raise ValueError(f"stroke {k}: missing key {key!r}")
    baton = item["baton"]
    if isinstance(baton, bool) or not isinstance(baton, int):
        raise ValueError(f"stroke {k}: 'baton' must be an integer >= 0, got {baton!r}")
    values = {}
    for key in _NUMBERS:
        if key not in item:
            continue
        value = item[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"stroke {k}: {key!r} must be a number, got {value!r}")
        values[key] = float(value)
    for name, problem in _problems(baton, **values):
        raise ValueError(f"stroke {k}: {name!r} {problem}")
    return Stroke(baton, **values)


def _problems(
    baton: int,
    start_s: float,
    peak_n: float,
    press_s: float,
    hold_s: float = 0.0,
    follow_s: float = 0.0,
    follow_damping_n_s_m: float = 0.0,
    follow_rise_m_s: float = 0.15,
) -> list[tuple[str, str]]:
    out = []
    if baton < 0:
        out.append(("baton", f"must be >= 0, got {baton!r}"))
    if not (math.isfinite(start_s) and start_s >= 0.0):
        out.append(("start_s", f"must be a finite number >= 0, got {start_s!r}"))
    if not (math.isfinite(peak_n) and peak_n >= 0.0):
        out.append(
            ("peak_n", f"must be a finite number >= 0 (a finger only pushes), got {peak_n!r}")
        )
    if not (math.isfinite(press_s) and press_s > 0.0):
        out.append(("press_s", f"must be a finite number > 0, got {press_s!r}"))
    for name, value in (
        ("hold_s", hold_s),
        ("follow_s", follow_s),
        ("follow_damping_n_s_m", follow_damping_n_s_m),
        ("follow_rise_m_s", follow_rise_m_s),
    ):
        if not (math.isfinite(value) and value >= 0.0):
            out.append((name, f"must be a finite number >= 0, got {value!r}"))
    return out
