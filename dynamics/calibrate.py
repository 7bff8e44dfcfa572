"""Fit what a tower's technician adjusts so that each baton needs the force it should, and the
instrument-wide laws so that the action moves as the measured instrument does.

Per bell, by the kind of its spring (MODEL.md §1, §4):

- forward spring: its preload and stiffness, so that the baton's breakaway force meets its target
  and the spring carries the target share of the clapper's load at the bell (bell 4: 155 N
  without the spring, 75–90 N with it: a share of about one half);
- return spring: its preload, for the breakaway force;
- no spring: the clapper's rest angle (where the stopper holds it), for the breakaway force.

Targets for the breakaway force come from anchors (bell weight kg, force N) interpolated in
log–log, so that the force varies "continuously but not linearly" along the range.

For the whole instrument (MODEL.md §5, ``Laws``): the felt and pivot friction (the offset
between the down- and up-stroke), the way forward springs flatten toward the lighter bells (the
slope of a slow sweep), and the baton cable's damping (how long a released baton keeps moving).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from . import layout as L
from .analysis import (
    clapper_hold_force_n,
    equilibrium,
    free_motion,
    friction_n,
    spring_share,
    static_curve,
)

_PRELOAD = (L.P_SPRING_PRELOAD, 0.0, 1e5, 0.1)
_STIFFNESS = (L.P_SPRING_STIFFNESS, 0.0, 1e7, 10.0)
_REST = (L.P_CLAPPER_REST, 0.0, math.radians(45.0), 1e-3)
TOLERANCE_N = 1e-3


def break_force_targets(
    weights_kg: np.ndarray | Sequence[float], anchors: Sequence[tuple[float, float]]
) -> np.ndarray:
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


def _spring_can_reach(params: np.ndarray, index: int, target_break_n: float) -> bool:
    """Whether some preload meets the target: a forward spring only lightens the baton, a
    return spring only makes it heavier."""
    saved = params[[L.P_SPRING_PRELOAD, L.P_SPRING_STIFFNESS], index].copy()
    params[L.P_SPRING_PRELOAD, index] = 0.0
    params[L.P_SPRING_STIFFNESS, index] = 0.0
    unsprung = break_force_n(params, index)
    params[[L.P_SPRING_PRELOAD, L.P_SPRING_STIFFNESS], index] = saved
    forward = params[L.P_SPRING_SENSE, index] > 0.0
    return unsprung > target_break_n if forward else unsprung < target_break_n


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


def fit_bell(
    params: np.ndarray,
    index: int,
    target_break_n: float,
    *,
    share: float | None = None,
    ratio: float = 0.0,
    max_iterations: int = 40,
) -> BellFit:
    """Newton iteration (finite-difference Jacobian, clamped to bounds) on the bell's free
    quantities; ``params`` is modified in place for column ``index``.

    A sprung bell fits its preload with the stiffness tied to it by ``ratio`` (see
    ``spring_ratio``), or, if ``share`` is given, preload and stiffness freely so that the spring
    also carries ``share`` of the clapper's load at the bell. An unsprung bell fits its rest angle,
    and so does a sprung one whose spring cannot reach the target (it is left slack).
    """
    if not target_break_n > 0.0:
        raise ValueError(f"bell column {index}: target breakaway force must be > 0")
    sprung = params[L.P_SPRING_SENSE, index] != 0.0
    if sprung and share is None and not _spring_can_reach(params, index, target_break_n):
        # the clapper's weight alone is already past the target on the spring's side: the
        # spring is left slack and the rest angle fitted, as for an unsprung bell
        params[L.P_SPRING_PRELOAD, index] = 0.0
        params[L.P_SPRING_STIFFNESS, index] = 0.0
        sprung = False
        slack = [L.P_SPRING_PRELOAD, L.P_SPRING_STIFFNESS]
    else:
        slack = []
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
    rows += slack
    return BellFit(
        index=index,
        values={L.PARAM_NAMES[row]: float(params[row, index]) for row in rows},
        break_force_n=break_force_n(params, index),
        spring_share=spring_share(params, index),
        clapper_hold_n=clapper_hold_force_n(params, index),
        iterations=it,
        converged=bool(np.abs(r).max() <= TOLERANCE_N),
    )


# --- instrument-wide laws ---------------------------------------------------------------------


@dataclass(frozen=True)
class Laws:
    """How the adjustable quantities vary along the range (MODEL.md §3, §5): one law per
    quantity for the whole instrument, never a value tuned for one bell.

    - felt friction at the tip: ``friction_felt_n`` (the guide rod's felt, the same on every
      baton) plus ``friction_pivot`` newtons per newton of the clapper's weight at its cable
      (``clapper_load_n``: the pivots of a heavy clapper and its crank rub harder; lumped at
      the guide rod);
    - forward springs: their force falls by ``forward_ratio`` of the preload from détente to the
      bell on bells of ``reference_kg`` and heavier, by ``forward_ratio · (w /
      reference_kg)^forward_exponent`` on lighter ones (``forward_ratio_of``);
    - return springs: the force rises by ``return_ratio`` of the preload to the bell;
    - baton cable: damped at ``cable_damping_ratio`` of critical against the crank and clapper it
      carries, which sets how much of the action's motion survives each return onto the détente
      felt (``cable_damping_n_s_per_m``).
    """

    friction_felt_n: float
    friction_pivot: float
    forward_ratio: float
    forward_exponent: float
    reference_kg: float
    return_ratio: float
    cable_damping_ratio: float


def clapper_load_n(params: np.ndarray, index: int) -> float:
    """The clapper's weight (N) at its cable point, were it horizontal: ``M g / l1``."""
    return float(
        params[L.P_CLAPPER_MOMENT, index] * L.GRAVITY_M_S2 / params[L.P_CLAPPER_CABLE_ARM, index]
    )


def forward_ratio_of(weight_kg: float, laws: Laws) -> float:
    """The forward spring's shape (``spring_ratio``) for a bell of ``weight_kg``."""
    scale = min(1.0, weight_kg / laws.reference_kg)
    return float(laws.forward_ratio * scale**laws.forward_exponent)


def cable_mass_kg(params: np.ndarray, index: int) -> float:
    """Crank and clapper seen at the baton cable's end on the crank (kg)."""
    p = params[:, index]
    rho = p[L.P_CRANK_CLAPPER_ARM] / p[L.P_CLAPPER_CABLE_ARM]
    j = p[L.P_CRANK_INERTIA] + rho * rho * p[L.P_CLAPPER_INERTIA]
    return float(j / p[L.P_CRANK_BATON_ARM] ** 2)


def cable_damping_n_s_per_m(stiffness_n_per_m: float, mass_kg: float, ratio: float) -> float:
    """Damping (N·s/m) of ``ratio`` of critical for a cable of this stiffness on this mass."""
    return 2.0 * ratio * math.sqrt(stiffness_n_per_m * mass_kg)


def apply_laws(params: np.ndarray, laws: Laws) -> None:
    """Set every bell's friction and cable damping from ``laws`` (``params`` in place)."""
    for b in range(params.shape[1]):
        params[L.P_FRICTION_BREAKAWAY, b] = (
            laws.friction_felt_n + laws.friction_pivot * clapper_load_n(params, b)
        )
        params[L.P_CABLE_DAMPING, b] = cable_damping_n_s_per_m(
            float(params[L.P_CABLE_STIFFNESS, b]),
            cable_mass_kg(params, b),
            laws.cable_damping_ratio,
        )


# --- the figures the dynamic targets are about ------------------------------------------------


@dataclass(frozen=True)
class SweepLine:
    """Regression of force on tip position, down and up separately (the papers' figure for bell
    9): slopes (N/m) and intercepts (N), and ``offset_n``, the down line's height above the up
    line at mid-stroke (``mid_m``)."""

    down_slope_n_per_m: float
    down_intercept_n: float
    up_slope_n_per_m: float
    up_intercept_n: float
    mid_m: float

    @property
    def slope_n_per_m(self) -> float:
        return 0.5 * (self.down_slope_n_per_m + self.up_slope_n_per_m)

    @property
    def offset_n(self) -> float:
        down = self.down_intercept_n + self.down_slope_n_per_m * self.mid_m
        up = self.up_intercept_n + self.up_slope_n_per_m * self.mid_m
        return float(down - up)


def sweep_line(
    down_tip_m: np.ndarray, down_force_n: np.ndarray, up_tip_m: np.ndarray, up_force_n: np.ndarray
) -> SweepLine:
    """The two regression lines of a sweep (simulated or measured)."""
    for name, x in (("down", down_tip_m), ("up", up_tip_m)):
        if np.asarray(x).size < 3 or np.ptp(x) <= 0.0:
            raise ValueError(f"the {name} stroke needs at least 3 points at different positions")
    ds, di = np.polyfit(down_tip_m, down_force_n, 1)
    us, ui = np.polyfit(up_tip_m, up_force_n, 1)
    mid = 0.5 * (float(np.max(down_tip_m)) + float(np.min(down_tip_m)))
    return SweepLine(float(ds), float(di), float(us), float(ui), mid)


def quasi_static_line(params: np.ndarray, index: int, n_points: int = 21) -> SweepLine:
    """The sweep line of a very slow sweep, from the static curve (pressing down and letting
    up), without integrating: what the fit iterates on; a real sweep at 0.35 cm/s gives the
    slope within 0.05 N/cm and the offset within 0.15 N (tests/dynamics/test_feel.py)."""
    c = static_curve(params, index, n_points=n_points)
    return sweep_line(c.tip_m, c.down_n, c.tip_m, c.up_n)


def moving_time_s(
    t_s: np.ndarray, tip_m: np.ndarray, band_m: float = L.SETTLE_BAND_M, smooth_s: float = 0.02
) -> float:
    """How long (s) a free motion keeps the tip past ``±band_m`` of détente: the last time it
    is outside, after a ``smooth_s`` moving average (a measured trace's noise is not motion);
    ``inf`` if it is still outside at the end."""
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(tip_m, dtype=float)
    if t.size < 2 or not (np.diff(t) > 0).all():
        raise ValueError("a free-motion trace needs at least 2 samples in time order")
    width = max(1, int(round(smooth_s / float(np.median(np.diff(t))))))
    if width > 1 and x.size >= width:
        x = np.convolve(x, np.ones(width) / width, mode="same")
        edge = width // 2
        x[:edge] = tip_m[:edge]
        x[x.size - edge :] = tip_m[x.size - edge :]
    outside = np.flatnonzero(np.abs(x) >= band_m)
    if outside.size == 0:
        return 0.0
    if outside[-1] == x.size - 1:
        return float("inf")
    return float(t[outside[-1]])


def free_moving_s(params: np.ndarray, index: int, duration_s: float = 6.0) -> float:
    """How long bell ``index``'s baton, released from full stroke, keeps moving past ±1 mm."""
    m = free_motion(params, index, duration_s=duration_s)
    return moving_time_s(m.t_s, m.tip_m)


# --- the fit ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepTarget:
    """Bell column ``index``'s slow sweep should have this slope (N/m) and offset (N)."""

    index: int
    slope_n_per_m: float
    offset_n: float


@dataclass(frozen=True)
class FreeTarget:
    """Bell column ``index``, released from full stroke, should keep moving ``moving_s``."""

    index: int
    moving_s: float


@dataclass(frozen=True)
class Fit:
    """Every bell's static fit, the laws as fitted, and what the dynamic targets came to."""

    bells: list[BellFit]
    laws: Laws
    sweep: SweepLine | None
    moving_s: dict[int, float]
    converged: bool


def _bisect(
    f: Callable[[float], float], lo: float, hi: float, iterations: int, log: bool = False
) -> tuple[float, bool]:
    """Root of a decreasing ``f`` on [lo, hi] (log-spaced if ``log``); clamps to an end (and
    says it did not converge) when the target lies beyond it."""
    g = (lambda x: math.log(x)) if log else (lambda x: x)
    h = (lambda y: math.exp(y)) if log else (lambda y: y)
    a, b = g(lo), g(hi)
    if f(h(a)) <= 0.0:
        return h(a), False
    if f(h(b)) >= 0.0:
        return h(b), False
    for _ in range(iterations):
        m = 0.5 * (a + b)
        if f(h(m)) > 0.0:
            a = m
        else:
            b = m
    return h(0.5 * (a + b)), True


def fit_instrument(
    params: np.ndarray,
    targets_n: np.ndarray | Sequence[float],
    weights_kg: np.ndarray | Sequence[float],
    laws: Laws,
    *,
    reference: int | None = None,
    forward_share: float = 0.5,
    sweep: SweepTarget | None = None,
    free: Sequence[FreeTarget] = (),
    progress: Callable[[BellFit], None] | None = None,
    stage: Callable[[str], None] | None = None,
) -> Fit:
    """Fit every bell's springs and rest angles to its breakaway force, and the instrument's laws
    to the dynamic targets (``params`` modified in place).

    In order: the reference bell's spring (its breakaway force and ``forward_share``: the
    forward springs' shape); with a ``sweep`` target, the pivot friction (for the offset) and
    the forward springs' exponent (for the slope); every bell's static fit under those laws; with
    ``free`` targets, the cable's damping ratio (for how long the batons keep moving).
    """
    targets = np.asarray(targets_n, dtype=float)
    weights = np.asarray(weights_kg, dtype=float)
    n = params.shape[1]
    if targets.shape != (n,) or weights.shape != (n,):
        raise ValueError(
            f"need one target and one weight per bell ({n}), got "
            f"{targets.shape} and {weights.shape}"
        )
    say = stage or (lambda _text: None)
    converged = True
    if reference is not None:
        if not 0 <= reference < n or params[L.P_SPRING_SENSE, reference] <= 0.0:
            raise ValueError(f"reference bell column {reference} has no forward spring")
        laws = replace(laws, reference_kg=float(weights[reference]))
    apply_laws(params, laws)

    def fit_reference() -> Laws:
        assert reference is not None
        fit_bell(params, reference, float(targets[reference]), ratio=laws.forward_ratio)
        fit_bell(params, reference, float(targets[reference]), share=forward_share)
        return replace(laws, forward_ratio=spring_ratio(params, reference))

    def ratio_of(index: int, current: Laws) -> float:
        sense = params[L.P_SPRING_SENSE, index]
        return (
            forward_ratio_of(float(weights[index]), current)
            if sense > 0
            else (current.return_ratio)
        )

    if reference is not None:
        laws = fit_reference()
    line = None
    if sweep is not None:
        i = sweep.index
        say(f"sweep target: bell column {i}, offset {sweep.offset_n:.2f} N")
        growth = float(params[L.P_FRICTION_GROWTH, i] * params[L.P_BATON_FULL_STROKE, i])
        pivot = (0.5 * sweep.offset_n - 0.5 * growth - laws.friction_felt_n) / clapper_load_n(
            params, i
        )
        if pivot < 0.0:
            converged = False
            pivot = 0.0
        laws = replace(laws, friction_pivot=pivot)
        apply_laws(params, laws)
        if reference is not None:
            laws = fit_reference()
        say(f"sweep target: slope {sweep.slope_n_per_m / 100.0:.2f} N/cm")

        def slope_error(exponent: float) -> float:
            trial = replace(laws, forward_exponent=exponent)
            fit_bell(params, i, float(targets[i]), ratio=ratio_of(i, trial))
            return quasi_static_line(params, i).slope_n_per_m - sweep.slope_n_per_m

        if params[L.P_SPRING_SENSE, i] > 0.0 and weights[i] < laws.reference_kg:
            exponent, ok = _bisect(slope_error, 0.0, 20.0, 30)
            laws = replace(laws, forward_exponent=exponent)
            converged &= ok
        else:  # only a lighter forward-sprung bell's slope says anything about the exponent
            converged = False
    fits: dict[int, BellFit] = {}
    for index in range(n):
        if index == reference:
            fits[index] = fit_bell(params, index, float(targets[index]), share=forward_share)
        else:
            fits[index] = fit_bell(
                params, index, float(targets[index]), ratio=ratio_of(index, laws)
            )
        if progress is not None:
            progress(fits[index])
    if sweep is not None:
        line = quasi_static_line(params, sweep.index)
    moving: dict[int, float] = {}
    if free:
        duration = max(t.moving_s for t in free) + 3.0
        say(
            "free-motion targets: "
            + ", ".join(f"bell column {t.index} {t.moving_s:g} s" for t in free)
        )

        def moving_error(ratio: float) -> float:
            apply_laws(params, replace(laws, cable_damping_ratio=ratio))
            got = [free_moving_s(params, t.index, duration) for t in free]
            return float(
                np.mean([min(g, duration) - t.moving_s for g, t in zip(got, free, strict=True)])
            )

        ratio, ok = _bisect(moving_error, 0.005, 0.6, 10, log=True)
        laws = replace(laws, cable_damping_ratio=ratio)
        converged &= ok
        apply_laws(params, laws)
        moving = {t.index: free_moving_s(params, t.index, duration) for t in free}
    bells = [fits[i] for i in range(n)]
    return Fit(bells, laws, line, moving, converged and all(f.converged for f in bells))
