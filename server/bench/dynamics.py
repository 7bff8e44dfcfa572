"""How fast the dynamics run: the Numba kernel against its plain NumPy and SciPy peers.

The figure of merit is nanoseconds of wall time per bell-step (one bell advanced by one fixed
step): the real-time loop has ``dt_s`` seconds for every step of all its bells.
"""

from __future__ import annotations

import math
import platform
import time
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp  # type: ignore[import-untyped]

from dynamics import layout as L
from dynamics.analysis import equilibrium, static_curve
from dynamics.model import REALTIME_STEP_S, Action
from dynamics.reference import rhs, step_numpy

PRESS_S = 0.3
RELEASE_S = 0.3


def _press(params: np.ndarray) -> np.ndarray:
    """The scenario's force on every baton tip (N): three times its holding force at full
    stroke, so that every bell strikes, lets off, rebounds and, once released, falls back onto
    its felt: all the contacts, the slack and the re-tension of a real stroke."""
    return np.array(
        [3.0 * static_curve(params, b, n_points=2).hold_force_n for b in range(params.shape[1])]
    )


def _best_of(repeats: int, run: Any) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    return f"{platform.platform()}; {cpu}; Python {platform.python_version()}"


def bench_dynamics(
    params: np.ndarray, dt_s: float = REALTIME_STEP_S, seconds: float = 0.6, repeats: int = 3
) -> dict[str, Any]:
    """Time one scenario on every bell of ``params``: a press of three times the holding force
    for the first half of ``seconds``, then release for the second half (strike, let-off,
    rebound, return onto the felt). All three peers simulate the same scenario from détente.

    - Numba: ``Action.step_into`` at ``dt_s``, after a warm-up call so that compilation is not
      timed; best of ``repeats``.
    - NumPy: ``dynamics.reference.step_numpy`` at ``dt_s``; best of ``repeats``.
    - SciPy: ``solve_ivp(rhs, method="RK45", rtol=1e-6, atol=1e-9)``, one call per segment,
      choosing its own steps; timed once (it is the slowest by far). Its wall time is divided by
      the bell-steps the real-time loop does for the same span, ``n_bells × seconds / dt_s``:
      the cost of the same simulated time, not of one of its own adaptive steps.

    Returns ``{"bells", "dt_s", "ns_per_bell_step", "peers": {"numpy": {...}, "scipy_solve_ivp":
    {...}}, "speedup_vs_numpy", "speedup_vs_solve_ivp", "machine", "repeats", "seconds"}``.
    """
    if not seconds > 0.0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    action = Action(params, dt_s)  # validates params and dt_s
    n = action.n_bells
    dt = action.dt_s
    p = action.params
    half = max(1, round(0.5 * seconds / dt))
    segments = ((_press(p), half), (np.zeros(n), half))
    n_steps = 2 * half

    def start() -> None:
        action.state[:] = 0.0
        action.state[L.S_SETTLED] = 1.0
        for b in range(n):  # at rest on the détente felt
            action.place(b, equilibrium(p, b, 0.0).crank_rad, 0.0)

    action.press(segments[0][0])
    action.step_into(10)  # warm up: compile or load the cache
    start()
    rest = action.state.copy()

    def run_numba() -> None:
        action.state[:] = rest
        for force, steps in segments:
            action.press(force)
            action.step_into(steps)

    numba_ns = _best_of(repeats, run_numba) / (n * n_steps) * 1e9
    strikes = _count_strikes(action, rest, segments)

    inputs = np.zeros((L.N_INPUTS, n))

    def run_numpy() -> None:
        state = rest.copy()
        for force, steps in segments:
            inputs[L.U_FORCE] = force
            for k in range(steps):
                state = step_numpy(p, state, inputs, dt, k * dt)

    numpy_ns = _best_of(repeats, run_numpy) / (n * n_steps) * 1e9

    y0 = np.concatenate(
        [rest[L.S_CRANK_ANGLE], rest[L.S_CRANK_RATE], rest[L.S_BATON_ANGLE], rest[L.S_BATON_RATE]]
    )
    evaluations = 0
    ok = True

    def run_ivp() -> None:
        nonlocal evaluations, ok
        y = y0
        for force, steps in segments:
            inputs[L.U_FORCE] = force
            sol = solve_ivp(
                rhs, (0.0, steps * dt), y, method="RK45", rtol=1e-6, atol=1e-9, args=(p, inputs)
            )
            y = sol.y[:, -1]
            evaluations += int(sol.nfev)
            ok = ok and bool(sol.success)

    ivp_ns = _best_of(1, run_ivp) / (n * n_steps) * 1e9

    return {
        "bells": n,
        "dt_s": dt,
        "ns_per_bell_step": numba_ns,
        "peers": {
            "numpy": {"ns_per_bell_step": numpy_ns},
            "scipy_solve_ivp": {
                "ns_per_bell_step": ivp_ns,
                "rhs_evaluations": evaluations,
                "success": ok,
            },
        },
        "speedup_vs_numpy": numpy_ns / numba_ns,
        "speedup_vs_solve_ivp": ivp_ns / numba_ns,
        "realtime_budget_ns_per_bell_step": dt / n * 1e9,
        "strikes": strikes,
        "machine": _machine(),
        "repeats": repeats,
        "seconds": n_steps * dt,
    }


def _count_strikes(
    action: Action, rest: np.ndarray, segments: tuple[tuple[np.ndarray, int], ...]
) -> int:
    """Strikes in the scenario (a check that it exercises the contacts), outside the timing."""
    action.state[:] = rest
    count = 0
    for force, steps in segments:
        action.press(force)
        count += len(action.advance(steps * action.dt_s))
    return count
