"""Calibrate a profile: fit each bell's adjustable quantities to MODEL.md §4's static forces."""

from __future__ import annotations

from collections.abc import Callable

from dynamics.calibrate import BellFit, break_force_targets, fit_instrument

from .params import SOURCE
from .store import Instrument, merge, resolve, to_document


def targets_n(inst: Instrument) -> list[float]:
    """Each bell's target breakaway force (N) from the profile's anchors."""
    weights = [b.weight_kg for b in inst.bells]
    return [float(x) for x in break_force_targets(weights, inst.calibration.break_force_anchors)]


def _nested(path: str, value: float) -> dict[str, object]:
    head, _, rest = path.partition(".")
    return {head: _nested(rest, value) if rest else value}


def calibrate(inst: Instrument, progress: Callable[[BellFit], None] | None = None
              ) -> tuple[Instrument, list[BellFit]]:
    """A calibrated copy of ``inst`` and the per-bell fits (``progress`` hears each one)."""
    cal = inst.calibration
    reference = inst.bell_index(cal.reference_bell) if cal.reference_bell is not None else None
    params = inst.params()
    fits = fit_instrument(params, targets_n(inst), reference=reference,
                          forward_share=cal.forward_spring_share,
                          forward_ratio=cal.forward_spring_ratio,
                          return_ratio=cal.return_spring_ratio, progress=progress)
    bells = []
    for bell, fit in zip(inst.bells, fits, strict=True):
        update: dict[str, object] = {}
        for name, value in fit.values.items():
            update = merge(update, _nested(SOURCE[name], round(value, 9)))
        bells.append(merge(bell.model_dump(), update))
    doc = to_document(inst)
    doc["bells"] = bells
    return resolve(doc, source=inst.id), fits
