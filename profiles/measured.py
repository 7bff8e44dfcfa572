"""Measurements a tower technician takes, as calibration targets: ``carillon profile calibrate NAME
--measured FILE.csv``.

The CSV layout (docs/model.md, "Calibrating from measurements"): ``#`` lines are comments; a
header ``bell,measure,x,value``; then one row per reading, SI units:

=================  ==========================  ===================================
``measure``        ``x``                       ``value``
=================  ==========================  ===================================
``break_force``    (empty)                     force (N) that starts the baton from détente
``sweep_down``     tip position (m)            force (N) at the tip, pressing slowly down
``sweep_up``       tip position (m)            force (N) at the tip, letting slowly up
``free_motion``    time since release (s)      tip position (m), released from full stroke
=================  ==========================  ===================================

A sweep is one bell's (at least 3 points each way); free-motion traces may be several bells'.
Anything malformed is refused with ``ValueError`` naming the file, line and column.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynamics.calibrate import moving_time_s, sweep_line

from .store import Instrument, resolve, to_document

HEADER = ("bell", "measure", "x", "value")
MEASURES = ("break_force", "sweep_down", "sweep_up", "free_motion")
DEFAULT_SWEEP_SPEED_M_S = 0.0035


@dataclass
class Measured:
    """What a file gave, by bell number: breakaway forces (N), one sweep's points (m, N) and
    free-motion traces (s, m)."""

    break_force_n: dict[int, float] = field(default_factory=dict)
    sweep_bell: int | None = None
    sweep_down: list[tuple[float, float]] = field(default_factory=list)
    sweep_up: list[tuple[float, float]] = field(default_factory=list)
    free_motion: dict[int, list[tuple[float, float]]] = field(default_factory=dict)


class _Where:
    def __init__(self, path: Path) -> None:
        self.path = path

    def error(self, line: int, column: int, name: str, message: str) -> ValueError:
        return ValueError(f"{self.path}: line {line}, column {column} ({name}): {message}")


def _number(text: str, where: _Where, line: int, column: int) -> float:
    name = HEADER[column - 1]
    try:
        value = float(text)
    except ValueError:
        raise where.error(line, column, name, f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise where.error(line, column, name, f"not a finite number: {text!r}")
    return value


def read_measured(path: str | Path, inst: Instrument) -> Measured:
    """Read a measurement file for ``inst``; ``ValueError`` naming line and column otherwise."""
    path = Path(path)
    where = _Where(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text: {e}") from None
    rows = [
        (n, row)
        for n, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and not row[0].lstrip().startswith("#") and any(c.strip() for c in row)
    ]
    if not rows:
        raise ValueError(f"{path}: no header and no measurements")
    header_line, header = rows[0]
    names = tuple(c.strip() for c in header)
    if names != HEADER:
        for k, (got, want) in enumerate(zip(names + ("",) * 4, HEADER, strict=False)):
            if got != want:
                raise where.error(
                    header_line, k + 1, want, f"the header must be {','.join(HEADER)}; got {got!r}"
                )
        raise where.error(
            header_line,
            len(HEADER) + 1,
            "header",
            f"the header must be {','.join(HEADER)} and nothing more",
        )
    bells = {b.bell for b in inst.bells}
    out = Measured()
    if len(rows) == 1:
        raise ValueError(f"{path}: a header but no measurements")
    for n, row in rows[1:]:
        cells = [c.strip() for c in row]
        if len(cells) != len(HEADER):
            raise where.error(
                n,
                min(len(cells), len(HEADER)) + 1 if len(cells) < len(HEADER) else len(HEADER) + 1,
                "row",
                f"{len(cells)} fields, the header names {len(HEADER)}",
            )
        bell_text, measure, x_text, value_text = cells
        try:
            bell = int(bell_text)
        except ValueError:
            raise where.error(n, 1, "bell", f"not a bell number: {bell_text!r}") from None
        if bell not in bells:
            raise where.error(n, 1, "bell", f"{inst.id} has no bell {bell}")
        if measure not in MEASURES:
            raise where.error(n, 2, "measure", f"{measure!r} is none of {', '.join(MEASURES)}")
        value = _number(value_text, where, n, 4)
        if measure == "break_force":
            if x_text:
                raise where.error(n, 3, "x", "leave x empty for a break_force")
            if not value > 0.0:
                raise where.error(n, 4, "value", f"a force must be > 0 N, got {value:g}")
            if bell in out.break_force_n:
                raise where.error(n, 1, "bell", f"bell {bell}'s break_force is given twice")
            out.break_force_n[bell] = value
            continue
        if not x_text:
            raise where.error(
                n,
                3,
                "x",
                f"{measure} needs x "
                + ("(tip position, m)" if measure != "free_motion" else "(time, s)"),
            )
        x = _number(x_text, where, n, 3)
        if measure in ("sweep_down", "sweep_up"):
            if out.sweep_bell is None:
                out.sweep_bell = bell
            elif bell != out.sweep_bell:
                raise where.error(
                    n, 1, "bell", f"one sweep per file: bell {out.sweep_bell} is already swept"
                )
            if not -0.02 <= x <= 0.2:
                raise where.error(n, 3, "x", f"a tip position in metres, got {x:g}")
            (out.sweep_down if measure == "sweep_down" else out.sweep_up).append((x, value))
        else:
            trace = out.free_motion.setdefault(bell, [])
            if x < 0.0 or (trace and x <= trace[-1][0]):
                raise where.error(
                    n,
                    3,
                    "x",
                    "free_motion times must rise from 0, got "
                    f"{x:g} s" + (f" after {trace[-1][0]:g} s" if trace else ""),
                )
            if abs(value) > 0.2:
                raise where.error(n, 4, "value", f"a tip position in metres, got {value:g}")
            trace.append((x, value))
    if out.sweep_bell is not None and (len(out.sweep_down) < 3 or len(out.sweep_up) < 3):
        raise ValueError(
            f"{path}: bell {out.sweep_bell}'s sweep needs at least 3 sweep_down "
            f"and 3 sweep_up rows (got {len(out.sweep_down)} and "
            f"{len(out.sweep_up)})"
        )
    for bell, trace in out.free_motion.items():
        if len(trace) < 10:
            raise ValueError(
                f"{path}: bell {bell}'s free_motion trace needs at least 10 "
                f"samples (got {len(trace)})"
            )
    return out


def sweep_of(measured: Measured) -> tuple[float, float] | None:
    """The measured sweep's slope (N/m) and offset (N), if there is one."""
    if measured.sweep_bell is None:
        return None
    down = np.array(measured.sweep_down)
    up = np.array(measured.sweep_up)
    line = sweep_line(down[:, 0], down[:, 1], up[:, 0], up[:, 1])
    return line.slope_n_per_m, line.offset_n


def with_targets(inst: Instrument, measured: Measured) -> Instrument:
    """``inst`` with its calibration targets replaced by what was measured: breakaway forces as
    anchors by the bells' weights (keeping the profile's anchors outside the measured range),
    the sweep's slope and offset, and each trace's time in motion past ±1 mm."""
    doc = to_document(inst)
    cal = dict(doc["calibration"])
    if measured.break_force_n:
        weight = {b.bell: b.weight_kg for b in inst.bells}
        points = sorted((weight[b], f) for b, f in measured.break_force_n.items())
        lo, hi = points[0][0], points[-1][0]
        kept = [tuple(a) for a in cal["break_force_anchors"] if not lo <= a[0] <= hi]
        anchors = sorted(points + kept, reverse=True)
        if len(anchors) < 2:
            raise ValueError(
                "one breakaway force and no anchor beyond it: measure a second "
                "bell, or keep the profile's anchors"
            )
        cal["break_force_anchors"] = [list(a) for a in anchors]
    line = sweep_of(measured)
    if line is not None:
        old = cal.get("sweep") or {}
        cal["sweep"] = dict(
            bell=measured.sweep_bell,
            speed_m_s=old.get("speed_m_s", DEFAULT_SWEEP_SPEED_M_S),
            slope_n_per_m=round(max(line[0], 0.0), 6),
            offset_n=round(max(line[1], 0.0), 6),
        )
    if measured.free_motion:
        cal["free_motion"] = []
        for bell, trace in sorted(measured.free_motion.items()):
            t, tip = np.array(trace).T
            moving = moving_time_s(t, tip)
            if not math.isfinite(moving):
                raise ValueError(
                    f"bell {bell}'s free_motion trace is still past ±1 mm at its "
                    "end: record until the baton rests"
                )
            cal["free_motion"].append(dict(bell=bell, moving_s=round(max(moving, 0.01), 6)))
    doc["calibration"] = cal
    return resolve(doc, source=inst.id)
