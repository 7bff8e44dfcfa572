"""What a curator asks of one bell's action: static forces, sweeps, free motion, strike response.

Each function takes the instrument's ``params`` array (``dynamics.layout``) and a bell column
``index`` (0-based). Static figures come from solving the equilibrium of the same torques the
kernel integrates; the dynamic ones run the kernel itself, many variants of one bell side by side
as extra columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _kernels as K
from . import layout as L
from .model import REALTIME_STEP_S, Action, check_params

# The virtual finger of a sweep: a stiff, well-damped spring gauge pulled at constant speed.
FINGER_STIFFNESS_N_M = 1.0e5
TICK_S = 1e-3


def _column(params: np.ndarray, index: int) -> np.ndarray:
    check_params(params)
    if not 0 <= index < params.shape[1]:
        raise ValueError(f"bell column {index} is outside 0..{params.shape[1] - 1}")
    return np.ascontiguousarray(params[:, index : index + 1])


@dataclass(frozen=True)
class Equilibrium:
    """The action held still with the baton at ``baton_rad``: crank angle (rad), baton-cable
    tension (N) and the tip force (N) that holds it, friction aside."""

    baton_rad: float
    crank_rad: float
    tension_n: float
    tip_force_n: float

    def clapper_rad(self, params: np.ndarray, index: int) -> float:
        rho = params[L.P_CRANK_CLAPPER_ARM, index] / params[L.P_CLAPPER_CABLE_ARM, index]
        return float(rho * self.crank_rad)


def equilibrium(params: np.ndarray, index: int, baton_rad: float) -> Equilibrium:
    """Solve the crank's balance for the baton held at ``baton_rad`` (bisection on the crank
    angle: its net torque falls monotonically as the crank turns further and the cable slackens).
    """
    p = params
    slack_at = p[L.P_BATON_CABLE_ARM, index] * baton_rad / p[L.P_CRANK_BATON_ARM, index]
    hi = slack_at + 0.5
    lo = slack_at - 0.5
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        net, _f, _t = K.static_torques(p, index, mid, baton_rad)
        if net > 0.0:
            lo = mid
        else:
            hi = mid
    crank = 0.5 * (lo + hi)
    _net, force, tension = K.static_torques(p, index, crank, baton_rad)
    return Equilibrium(float(baton_rad), float(crank), float(tension), float(force))


def friction_n(params: np.ndarray, index: int, baton_rad: float) -> float:
    """Felt friction limit (N at the tip) at baton angle ``baton_rad``."""
    return float(K.friction_limit(params, index, baton_rad))


@dataclass(frozen=True)
class StaticCurve:
    """Force (N) to hold the baton still at each tip position (m), going down and coming up,
    with the figures a curator quotes: the breakaway force at détente, the holding force at full
    stroke (pressing down onto it), and each body's travel there (rad)."""

    tip_m: np.ndarray
    down_n: np.ndarray
    up_n: np.ndarray
    break_force_n: float
    hold_force_n: float
    baton_rad: float
    crank_rad: float
    clapper_rad: float


def static_curve(params: np.ndarray, index: int, n_points: int = 41) -> StaticCurve:
    """The static force curve of bell ``index`` from détente to full stroke."""
    if n_points < 2:
        raise ValueError(f"n_points must be >= 2, got {n_points}")
    p = _column(params, index)
    full = float(p[L.P_BATON_FULL_STROKE, 0])
    tip = float(p[L.P_BATON_TIP_ARM, 0])
    angles = np.linspace(0.0, full, n_points)
    static = np.empty(n_points)
    fric = np.empty(n_points)
    last = equilibrium(p, 0, full)
    for k, a in enumerate(angles):
        eq = equilibrium(p, 0, float(a))
        static[k] = eq.tip_force_n
        fric[k] = friction_n(p, 0, float(a))
        last = eq
    return StaticCurve(
        tip_m=angles * tip,
        down_n=static + fric,
        up_n=static - fric,
        break_force_n=float(static[0] + fric[0]),
        hold_force_n=float(static[-1] + fric[-1]),
        baton_rad=full,
        crank_rad=last.crank_rad,
        clapper_rad=last.clapper_rad(p, 0),
    )


def clapper_hold_force_n(params: np.ndarray, index: int, with_spring: bool = True) -> float:
    """Force (N) along the clapper cable that holds the clapper against the bell (MODEL §4's
    155 N for bell 4 without its forward spring)."""
    p = params
    tau = K.clapper_torque(p, index, p[L.P_CLAPPER_BELL, index], with_spring)
    return float(-tau / p[L.P_CLAPPER_CABLE_ARM, index])


def spring_share(params: np.ndarray, index: int) -> float:
    """Fraction of the clapper's gravity load at the bell that its spring carries (forward +)."""
    without = clapper_hold_force_n(params, index, with_spring=False)
    with_spring = clapper_hold_force_n(params, index, with_spring=True)
    return float((without - with_spring) / without) if without != 0.0 else 0.0


def at_rest(
    params: np.ndarray, baton_rad: float = 0.0, dt_s: float = REALTIME_STEP_S, columns: int = 1
) -> Action:
    """An ``Action`` of ``columns`` copies of a one-bell ``params``, each at rest at
    ``baton_rad`` (held there by whatever force balances it)."""
    wide = np.repeat(params, columns, axis=1)
    action = Action(wide, dt_s)
    eq = equilibrium(params, 0, baton_rad)
    for c in range(columns):
        action.place(c, eq.crank_rad, baton_rad)
    return action


@dataclass(frozen=True)
class Sweep:
    """Force (N) against tip position (m) while a finger moves the tip at constant speed."""

    down_tip_m: np.ndarray
    down_force_n: np.ndarray
    up_tip_m: np.ndarray
    up_force_n: np.ndarray
    strikes: tuple[float, ...] = ()  # impact velocities (m/s) of any strike during the sweep


def tip_mass_kg(params: np.ndarray, index: int) -> float:
    """The whole action's inertia seen at the baton tip with the cable taut (kg)."""
    p = params[:, index]
    rho = p[L.P_CRANK_CLAPPER_ARM] / p[L.P_CLAPPER_CABLE_ARM]
    j = p[L.P_CRANK_INERTIA] + rho * rho * p[L.P_CLAPPER_INERTIA]
    gear = p[L.P_BATON_CABLE_ARM] / p[L.P_CRANK_BATON_ARM]  # crank rad per baton rad
    return float((p[L.P_BATON_INERTIA] + j * gear * gear) / p[L.P_BATON_TIP_ARM] ** 2)


def sweep(
    params: np.ndarray,
    index: int,
    speed_m_s: float,
    dt_s: float = REALTIME_STEP_S,
    n_points: int = 60,
) -> Sweep:
    """Drive the tip from détente to full stroke and back at ``speed_m_s`` (m/s) with a stiff,
    critically damped virtual finger (a spring gauge pulled at constant speed, easing in over the
    first tenth of each way), recording its force against the tip position both ways."""
    if not speed_m_s > 0.0:
        raise ValueError(f"speed_m_s must be > 0, got {speed_m_s}")
    p = _column(params, index)
    stroke_m = float(p[L.P_BATON_FULL_STROKE, 0] * p[L.P_BATON_TIP_ARM, 0])
    damping = 2.0 * float(np.sqrt(FINGER_STIFFNESS_N_M * tip_mass_kg(p, 0)))
    action = at_rest(p, dt_s=dt_s)
    ease = 0.1 * stroke_m / speed_m_s
    duration = stroke_m / speed_m_s + 0.5 * ease  # the ease-in loses half its span
    chunk = max(duration / n_points, action.dt_s)
    out = []
    strikes: list[float] = []
    target = 0.0
    for direction in (1.0, -1.0):
        tips, forces = [], []
        t = 0.0
        while t < duration - 1e-12:
            v = direction * speed_m_s * min(1.0, (t + 0.5 * chunk) / ease)
            action.follow(0, target, v, FINGER_STIFFNESS_N_M, damping)
            strikes.extend(st.impact_velocity_m_s for st in action.advance(chunk))
            target += v * chunk
            t += chunk
            o = action.observe()
            tips.append(float(o[L.O_TIP_POSITION, 0]))
            forces.append(float(o[L.O_PLAYER_FORCE, 0]))
        out.append((np.array(tips), np.array(forces)))
    (dt_, df), (ut, uf) = out
    return Sweep(dt_, df, ut, uf, tuple(strikes))


@dataclass(frozen=True)
class FreeMotion:
    """The tip's trajectory (m against s) after release from full stroke, and the time (s) after
    which it stays within ``SETTLE_BAND_M`` of détente (``inf`` if it never does)."""

    t_s: np.ndarray
    tip_m: np.ndarray
    settle_s: float


def free_motion(
    params: np.ndarray,
    index: int,
    duration_s: float = 8.0,
    sample_s: float = 1e-3,
    dt_s: float = REALTIME_STEP_S,
) -> FreeMotion:
    """Hold bell ``index`` still at full stroke, then let go."""
    if not duration_s > 0.0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    p = _column(params, index)
    action = at_rest(p, baton_rad=float(p[L.P_BATON_FULL_STROKE, 0]), dt_s=dt_s)
    action.press(0.0)
    n = int(round(duration_s / sample_s))
    t = np.arange(1, n + 1) * sample_s
    tip = np.empty(n)
    for k in range(n):
        action.advance(sample_s)
        tip[k] = action.observe()[L.O_TIP_POSITION, 0]
    outside = np.flatnonzero(np.abs(tip) >= L.SETTLE_BAND_M)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == n - 1:
        settle = float("inf")
    else:
        settle = float(t[outside[-1]])
    return FreeMotion(t, tip, settle)


@dataclass(frozen=True)
class StrikeResponse:
    """Impact velocity (m/s; 0 where the bell stays silent) for each (peak force N, press s);
    the smallest peak force (N) that sounds the bell for each press time; and the least of those,
    below which no press of this shape sounds the bell."""

    peak_force_n: np.ndarray
    press_s: np.ndarray
    impact_velocity_m_s: np.ndarray
    press_times_s: np.ndarray
    thresholds_n: np.ndarray
    threshold_force_n: float
    threshold_press_s: float


def press_pulse(peak_n: np.ndarray, press_s: np.ndarray, t_s: float) -> np.ndarray:
    """A stroke's force (N) at time ``t_s`` (s): a half sine of ``peak_n`` lasting ``press_s``."""
    phase = np.clip(t_s / press_s, 0.0, 1.0)
    return np.where(t_s < press_s, peak_n * np.sin(np.pi * phase), 0.0)


def first_impacts(
    params: np.ndarray,
    index: int,
    peak_n: np.ndarray,
    press_s: np.ndarray,
    dt_s: float = REALTIME_STEP_S,
    settle_s: float = 0.4,
    after_s: float | None = None,
    previous_n: np.ndarray | float = 0.0,
) -> np.ndarray:
    """Impact velocity (m/s) of the first strike of each press (0 if none), all simulated at once
    as columns of one ``Action``.

    With ``after_s`` the press is a repeated note: a previous press of the same length and
    ``previous_n`` peak (N) starts at 0 and this one ``after_s`` s later; only strikes from
    then on count."""
    return _first_strikes(params, index, peak_n, press_s, dt_s, settle_s, after_s, previous_n)[0]


def first_strike_times(
    params: np.ndarray, index: int, peak_n: np.ndarray, press_s: np.ndarray | float
) -> np.ndarray:
    """Time (s) from the start of each press, from rest, to its first strike's impact (NaN if
    none): how far ahead of its note a stroke must start to sound on it."""
    return _first_strikes(params, index, peak_n, press_s)[1]


def _first_strikes(
    params: np.ndarray,
    index: int,
    peak_n: np.ndarray,
    press_s: np.ndarray | float,
    dt_s: float = REALTIME_STEP_S,
    settle_s: float = 0.4,
    after_s: float | None = None,
    previous_n: np.ndarray | float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``first_impacts``'s velocities, and the strikes' times from the press's start (NaN)."""
    p = _column(params, index)
    peak = np.asarray(peak_n, dtype=np.float64).ravel()
    press = np.broadcast_to(np.asarray(press_s, dtype=np.float64), peak.shape).copy()
    start = 0.0 if after_s is None else float(after_s)
    if not start >= 0.0:
        raise ValueError(f"after_s must be >= 0, got {after_s}")
    previous = np.broadcast_to(np.asarray(previous_n, dtype=np.float64), peak.shape)
    action = at_rest(p, dt_s=dt_s, columns=peak.size)
    velocity = np.zeros(peak.size)
    times = np.full(peak.size, np.nan)
    struck = np.zeros(peak.size, dtype=bool)
    end = start + float(press.max()) + settle_s
    t = 0.0
    while t < end and not struck.all():
        mid = t + 0.5 * TICK_S
        force = press_pulse(peak, press, mid - start) if mid >= start else 0.0 * peak
        if after_s is not None:
            force = force + press_pulse(previous, press, mid)
        action.press(force)
        for s in action.advance(TICK_S):
            if not struck[s.index] and s.time_s >= start:
                struck[s.index] = True
                velocity[s.index] = s.impact_velocity_m_s
                times[s.index] = s.time_s - start
        t += TICK_S
    return velocity, times


def sounding_thresholds(
    params: np.ndarray,
    index: int,
    press_times_s: np.ndarray,
    dt_s: float = REALTIME_STEP_S,
    rel_tol: float = 0.01,
    max_force_n: float = 5e3,
    after_s: float | None = None,
    previous_n: np.ndarray | float = 0.0,
) -> np.ndarray:
    """For each press time (s), the smallest peak force (N) of a half-sine press that makes the
    clapper strike (``inf`` above ``max_force_n``): a bisection run for all press times at once,
    eight candidates per press a round. ``after_s`` and ``previous_n`` (one per press time, or
    one for all) make it a repeated note (``first_impacts``)."""
    press = np.asarray(press_times_s, dtype=np.float64).ravel()
    if press.size == 0 or not (press > 0).all():
        raise ValueError("press times must be non-empty and > 0")
    prev = np.broadcast_to(np.asarray(previous_n, dtype=np.float64), press.shape).copy()

    def impacts(cand: np.ndarray, rows: np.ndarray, per: int) -> np.ndarray:
        return first_impacts(
            params,
            index,
            cand,
            np.repeat(press[rows], per),
            dt_s,
            after_s=after_s,
            previous_n=np.repeat(prev[rows], per),
        )

    curve = static_curve(params, index, n_points=9)
    start = max(2.0 * float(curve.down_n.max()), 1.0)
    lo = np.zeros(press.size)
    hi = np.full(press.size, start)
    everyone = np.arange(press.size)
    sounds = impacts(hi, everyone, 1) > 0.0
    while not sounds.all() and hi.max() < max_force_n:
        grow = ~sounds
        lo[grow] = hi[grow]
        hi[grow] *= 2.0
        sounds[grow] = impacts(hi[grow], np.flatnonzero(grow), 1) > 0.0
    n_c = 8
    active = sounds & (hi - lo > rel_tol * hi)
    while active.any():
        rows = np.flatnonzero(active)
        frac = np.arange(1, n_c + 1) / (n_c + 1)
        cand = lo[rows, None] + (hi[rows] - lo[rows])[:, None] * frac[None, :]
        v = impacts(cand.ravel(), rows, n_c)
        ok = (v > 0.0).reshape(rows.size, n_c)
        for r, row in enumerate(rows):
            yes = np.flatnonzero(ok[r])
            if yes.size:
                hi[row] = cand[r, yes[0]]
                lo[row] = cand[r, yes[0] - 1] if yes[0] > 0 else lo[row]
            else:
                lo[row] = cand[r, -1]
        active = sounds & (hi - lo > rel_tol * hi)
    return np.where(sounds, hi, np.inf)


def strike_response(
    params: np.ndarray,
    index: int,
    peak_forces_n: np.ndarray,
    press_times_s: np.ndarray,
    dt_s: float = REALTIME_STEP_S,
) -> StrikeResponse:
    """Impact velocity over a grid of peak forces × press times, and the sounding thresholds."""
    forces = np.asarray(peak_forces_n, dtype=np.float64).ravel()
    times = np.asarray(press_times_s, dtype=np.float64).ravel()
    if forces.size == 0 or times.size == 0 or (forces <= 0).any() or (times <= 0).any():
        raise ValueError("peak forces and press times must be non-empty and > 0")
    f_grid, t_grid = np.meshgrid(forces, times, indexing="ij")
    v = first_impacts(params, index, f_grid.ravel(), t_grid.ravel(), dt_s)
    thresholds = sounding_thresholds(params, index, times, dt_s)
    best = int(np.argmin(thresholds))
    return StrikeResponse(
        f_grid.ravel(),
        t_grid.ravel(),
        v,
        times,
        thresholds,
        float(thresholds[best]),
        float(times[best]),
    )


@dataclass(frozen=True)
class RepeatedNote:
    """For each press time (s): the least sounding peak force (N) from rest, the previous
    stroke's peak force (N), and the least sounding peak force of the same press started
    ``after_s`` s after that previous stroke began."""

    press_times_s: np.ndarray
    after_s: float
    from_rest_n: np.ndarray
    previous_n: np.ndarray
    repeated_n: np.ndarray


PREVIOUS_STROKE = 1.5
"""The previous stroke of a repeated note, as a multiple of the press's threshold from rest."""


def repeated_note(
    params: np.ndarray,
    index: int,
    press_times_s: np.ndarray,
    after_s: float,
    dt_s: float = REALTIME_STEP_S,
) -> RepeatedNote:
    """Thresholds of a repeated note against the same press from rest (MODEL.md §5: a stroke
    that starts while the action is still moving can need less force). ``ValueError`` if the
    previous stroke alone sounds the bell again after ``after_s`` (a rebound): no threshold
    can be told apart from it then."""
    press = np.asarray(press_times_s, dtype=np.float64).ravel()
    rest = sounding_thresholds(params, index, press, dt_s)
    previous = np.where(np.isfinite(rest), PREVIOUS_STROKE * rest, 0.0)
    alone = first_impacts(
        params, index, np.zeros(press.size), press, dt_s, after_s=after_s, previous_n=previous
    )
    if (alone > 0.0).any():
        p = press[np.flatnonzero(alone > 0.0)[0]]
        raise ValueError(
            f"after {after_s:g} s the previous stroke ({p:g} s press) sounds the "
            "bell again by itself: choose another time"
        )
    repeated = sounding_thresholds(params, index, press, dt_s, after_s=after_s, previous_n=previous)
    return RepeatedNote(press, float(after_s), rest, previous, repeated)
