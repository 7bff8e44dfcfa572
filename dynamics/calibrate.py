"""Fit what a tower's technician adjusts so that each baton needs the force it should.

Per bell, by the kind of its spring (MODEL.md §1, §4):

- forward spring: its preload and stiffness, so that the baton's breakaway force meets its target
  and the spring carries the target share of the clapper's load at the bell (bell 4: 155 N
  without the spring, 75–90 N with it: a share of about one half);
- return spring: its preload, for the breakaway force;
- no spring: the clapper's rest angle (where the stopper holds it), for the breakaway force.

Targets for the breakaway force come from anchors (bell weight kg, force N) interpolated in
log–log, so that the force varies "continuously but not linearly" along the range.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from . import layout as L
from .analysis import clapper_hold_force_n, equilibrium, friction_n, spring_share

_PRELOAD = (L.P_SPRING_PRELOAD, 0.0, 1e5, 0.1)
_STIFFNESS = (L.P_SPRING_STIFFNESS, 0.0, 1e7, 10.0)
_REST = (L.P_CLAPPER_REST, 0.0, math.radians(45.0), 1e-3)
TOLERANCE_N = 1e-3


def break_force_targets(weights_kg: np.ndarray | Sequence[float],
                        anchors: Sequence[tuple[float, float]]) -> np.ndarray:
    """Breakaway force (N) for each bell weight (kg), log–log between (weight, force) anchors
    and constant beyond the outermost ones."""
    pts = sorted((float(w), float(f)) for w, f in anchors)
    if len(pts) < 2 or any(w <= 0 or f <= 0 for w, f in pts):
        raise ValueError("anchors need at least two (weight_kg > 0, force_n > 0) pairs")
    lw = np.log([w for w, _ in pts])
    lf = np.log([f for _, f in pts])
    return np.asarray(np.exp(np.interp(np.log(np.asarray(weights_kg, dtype=float)), lw, lf)))


def break_force_n(params: np.ndarray, index: int) -> float:
    """Force (N) at the tip that starts the baton moving from détente."""
    return equilibrium(params, index, 0.0).tip_force_n + friction_n(params, index, 0.0)


def stroke_at_bell_m(params: np.ndarray, index: int) -> float:
    """Travel (m) of the clapper's cable point from détente to the bell."""
    return float(params[L.P_CLAPPER_CABLE_ARM, index] * params[L.P_CLAPPER_BELL, index])


def spring_ratio(params: np.ndarray, index: int) -> float:
    """How much the spring's force changes (fraction of its preload) from détente to the bell:
    the shape of a spring design, kept when its preload is scaled."""
    preload = params[L.P_SPRING_PRELOAD, index]
    k = params[L.P_SPRING_STIFFNESS, index]
    return float(k * stroke_at_bell_m(params, index) / preload) if preload > 0 else 0.0


@dataclass(frozen=True)
class BellFit:
    """The adjusted quantities of one bell (``{param name: value}``) and what they achieve."""

    index: int
    values: dict[str, float]
    break_force_n: float
    spring_share: float
    clapper_hold_n: float
    iterations: int
    converged: bool


def fit_bell(params: np.ndarray, index: int, target_break_n: float, *,
             share: float | None = None, ratio: float = 0.0, max_iterations: int = 40) -> BellFit:
    """Newton iteration (finite-difference Jacobian, clamped to bounds) on the bell's free
    quantities; ``params`` is modified in place for column ``index``.

    A sprung bell fits its preload with the stiffness tied to it by ``ratio`` (see
    ``spring_ratio``), or, if ``share`` is given, preload and stiffness freely so that the spring
    also carries ``share`` of the clapper's load at the bell. An unsprung bell fits its rest angle.
    """
    if not target_break_n > 0.0:
        raise ValueError(f"bell column {index}: target breakaway force must be > 0")
    sprung = params[L.P_SPRING_SENSE, index] != 0.0
    if sprung and share is not None:
        free: tuple[tuple[int, float, float, float], ...] = (_PRELOAD, _STIFFNESS)
    elif sprung:
        free = (_PRELOAD,)
    else:
        free = (_REST,)
    stroke = stroke_at_bell_m(params, index)

    def apply(x: np.ndarray) -> None:
        for j, (row, lo, hi, _h) in enumerate(free):
            x[j] = min(max(x[j], lo), hi)
            params[row, index] = x[j]
        if sprung and share is None:
            params[L.P_SPRING_STIFFNESS, index] = ratio * params[L.P_SPRING_PRELOAD, index] / stroke

    def residuals() -> np.ndarray:
        r = [break_force_n(params, index) - target_break_n]
        if len(free) == 2:
            r.append((spring_share(params, index) - float(share or 0.0)) * 100.0)
        return np.array(r)

    x = params[[f[0] for f in free], index].copy()
    apply(x)
    r = residuals()
    it = 0
    while it < max_iterations and np.abs(r).max() > TOLERANCE_N:
        it += 1
        jac = np.empty((r.size, x.size))
        for j, (_row, _lo, _hi, h) in enumerate(free):
            trial = x.copy()
            trial[j] += h
            apply(trial)
            jac[:, j] = (residuals() - r) / h
        apply(x)
        x = x + np.linalg.lstsq(jac, -r, rcond=None)[0]
        apply(x)
        r = residuals()
    rows = [f[0] for f in free] + ([L.P_SPRING_STIFFNESS] if sprung and share is None else [])
    return BellFit(
        index=index,
        values={L.PARAM_NAMES[row]: float(params[row, index]) for row in rows},
        break_force_n=break_force_n(params, index),
        spring_share=spring_share(params, index),
        clapper_hold_n=clapper_hold_force_n(params, index),
        iterations=it,
        converged=bool(np.abs(r).max() <= TOLERANCE_N),
    )


def fit_instrument(params: np.ndarray, targets_n: np.ndarray | Sequence[float], *,
                   reference: int | None = None,
                   forward_share: float = 0.5, forward_ratio: float = 0.4,
                   return_ratio: float = 0.5,
                   progress: Callable[[BellFit], None] | None = None) -> list[BellFit]:
    """Fit every bell (``params`` modified in place); ``progress`` hears each result.

    If ``reference`` names a forward-sprung bell column, it is fitted first to both its breakaway
    force and ``forward_share``, and its spring's shape (``spring_ratio``) replaces
    ``forward_ratio`` for every other forward spring, as if one spring design were scaled.
    """
    targets = np.asarray(targets_n, dtype=float)
    n = params.shape[1]
    if targets.shape != (n,):
        raise ValueError(f"need one target per bell ({n}), got {targets.shape}")
    order = list(range(n))
    fits: dict[int, BellFit] = {}
    if reference is not None:
        if not 0 <= reference < n or params[L.P_SPRING_SENSE, reference] <= 0.0:
            raise ValueError(f"reference bell column {reference} has no forward spring")
        fit_bell(params, reference, float(targets[reference]), ratio=forward_ratio)
        fits[reference] = fit_bell(params, reference, float(targets[reference]),
                                   share=forward_share)
        forward_ratio = spring_ratio(params, reference)
        order.remove(reference)
        if progress is not None:
            progress(fits[reference])
    for index in order:
        sense = params[L.P_SPRING_SENSE, index]
        ratio = forward_ratio if sense > 0 else return_ratio
        fits[index] = fit_bell(params, index, float(targets[index]), ratio=ratio)
        if progress is not None:
            progress(fits[index])
    return [fits[i] for i in range(n)]
