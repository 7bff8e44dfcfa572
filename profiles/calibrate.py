"""Calibrate a profile: fit each bell's adjustable quantities to MODEL.md §4's static forces and
the instrument's laws to §5's dynamic figures (``dynamics.calibrate``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from dynamics import layout as L
from dynamics.calibrate import (
    BellFit,
    Fit,
    FreeTarget,
    Laws,
    SweepTarget,
    break_force_n,
    break_force_targets,
    fit_instrument,
    free_moving_s,
    quasi_static_line,
)

from .generate import REFERENCE
from .params import SOURCE
from .store import Instrument, merge, resolve, to_document

# what the laws set on every bell, beside the spring and rest angle each bell's fit finds
_BY_LAW = (
    (L.P_FRICTION_BREAKAWAY, "friction.breakaway_n"),
    (L.P_CABLE_DAMPING, SOURCE["cable_damping"]),
)


def targets_n(inst: Instrument) -> list[float]:
    """Each bell's target breakaway force (N) from the profile's anchors."""
    weights = [b.weight_kg for b in inst.bells]
    return [float(x) for x in break_force_targets(weights, inst.calibration.break_force_anchors)]


def laws_of(inst: Instrument) -> Laws:
    """The instrument-wide laws as the profile states them."""
    cal = inst.calibration
    friction = inst.defaults.get("friction", {})
    reference_kg = (
        inst.bells[inst.bell_index(cal.reference_bell)].weight_kg
        if cal.reference_bell is not None
        else REFERENCE.weight_kg
    )
    return Laws(
        friction_felt_n=float(friction.get("breakaway_n", REFERENCE.friction_breakaway_n)),
        friction_pivot=cal.friction_pivot_n_per_n,
        forward_ratio=cal.forward_spring_ratio,
        forward_exponent=cal.forward_spring_exponent,
        reference_kg=reference_kg,
        return_ratio=cal.return_spring_ratio,
        cable_damping_ratio=cal.cable_damping_ratio,
    )


def dynamic_targets(inst: Instrument) -> tuple[SweepTarget | None, list[FreeTarget]]:
    """The profile's sweep and free-motion targets, by bell column."""
    cal = inst.calibration
    sweep = None
    if cal.sweep is not None:
        sweep = SweepTarget(
            inst.bell_index(cal.sweep.bell), cal.sweep.slope_n_per_m, cal.sweep.offset_n
        )
    free = [FreeTarget(inst.bell_index(t.bell), t.moving_s) for t in cal.free_motion]
    return sweep, free


def _nested(path: str, value: float) -> dict[str, object]:
    head, _, rest = path.partition(".")
    return {head: _nested(rest, value) if rest else value}


def calibrate(
    inst: Instrument,
    progress: Callable[[BellFit], None] | None = None,
    stage: Callable[[str], None] | None = None,
) -> tuple[Instrument, Fit]:
    """A calibrated copy of ``inst`` and the fit (``progress`` hears each bell's static fit,
    ``stage`` each step of the dynamic one)."""
    cal = inst.calibration
    reference = inst.bell_index(cal.reference_bell) if cal.reference_bell is not None else None
    params = inst.params()
    sweep, free = dynamic_targets(inst)
    fit = fit_instrument(
        params,
        targets_n(inst),
        [b.weight_kg for b in inst.bells],
        laws_of(inst),
        reference=reference,
        forward_share=cal.forward_spring_share,
        sweep=sweep,
        free=free,
        progress=progress,
        stage=stage,
    )
    bells = []
    for index, (bell, bell_fit) in enumerate(zip(inst.bells, fit.bells, strict=True)):
        update: dict[str, Any] = {}
        for name, value in bell_fit.values.items():
            update = merge(update, _nested(SOURCE[name], round(value, 9)))
        for row, path in _BY_LAW:
            update = merge(update, _nested(path, round(float(params[row, index]), 9)))
        bells.append(merge(bell.model_dump(), update))
    doc = to_document(inst)
    doc["bells"] = bells
    laws = fit.laws
    doc["calibration"] = {
        **doc["calibration"],
        "forward_spring_exponent": round(laws.forward_exponent, 6),
        "friction_pivot_n_per_n": round(laws.friction_pivot, 9),
        "cable_damping_ratio": round(laws.cable_damping_ratio, 6),
    }
    return resolve(doc, source=inst.id), fit


@dataclass(frozen=True)
class TargetFigure:
    """One calibration target: what it asks (``wanted``) and what a profile gives (``got``)."""

    name: str
    unit: str
    wanted: float
    got: float

    @property
    def error(self) -> float:
        return self.got - self.wanted


def target_figures(inst: Instrument, bells: Sequence[int] | None = None) -> list[TargetFigure]:
    """Every target of ``inst``'s calibration against what ``inst`` gives now: the breakaway
    force of each bell (or of ``bells``), the sweep's slope and offset (quasi-static), each
    free-motion target's time in motion."""
    params = inst.params()
    wanted = targets_n(inst)
    out = []
    for i, b in enumerate(inst.bells):
        if bells is None or b.bell in bells:
            out.append(
                TargetFigure(f"bell {b.bell} break force", "N", wanted[i], break_force_n(params, i))
            )
    sweep, free = dynamic_targets(inst)
    if sweep is not None:
        line = quasi_static_line(params, sweep.index)
        bell = inst.bells[sweep.index].bell
        out.append(
            TargetFigure(
                f"bell {bell} sweep slope",
                "N/cm",
                sweep.slope_n_per_m / 100,
                line.slope_n_per_m / 100,
            )
        )
        out.append(TargetFigure(f"bell {bell} sweep offset", "N", sweep.offset_n, line.offset_n))
    for t in free:
        got = free_moving_s(params, t.index, t.moving_s + 3.0)
        out.append(TargetFigure(f"bell {inst.bells[t.index].bell} in motion", "s", t.moving_s, got))
    return out
