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
from dynamics.model import REALTIME_STEP_S, Action
from dynamics.reference import rhs, step_numpy

NUMPY_STEPS = 2000
"""Steps of the NumPy reference timed (it is slow; fewer if ``seconds`` asks for fewer)."""

IVP_SPAN_S = 0.05
"""Simulated span (s) of the ``solve_ivp`` run (shorter if ``seconds`` is)."""


def _press(n_bells: int) -> np.ndarray:
    """A press on every baton tip (N): 40 on the bourdon falling to 5 on the top bell."""
    return np.linspace(40.0, 5.0, n_bells)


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


def bench_dynamics(params: np.ndarray, dt_s: float = REALTIME_STEP_S, seconds: float = 0.5,
                   repeats: int = 3) -> dict[str, Any]:
    """Time ``seconds`` of simulated pressing of every bell in ``params``, best of ``repeats``.

    - Numba: ``Action.step_into`` over ``seconds / dt_s`` steps, after a warm-up call so that
      compilation is not timed.
    - NumPy: ``dynamics.reference.step_numpy`` over ``min(NUMPY_STEPS, seconds / dt_s)`` steps.
    - SciPy: ``solve_ivp(rhs, method="RK45", rtol=1e-6, atol=1e-9)`` over ``min(IVP_SPAN_S,
      seconds)`` s, choosing its own steps; its wall time is divided by ``n_bells × span /
      dt_s``, the bell-steps the real-time loop would do for that span. So its figure is the
      cost of the same simulated time, not of one of its own (adaptive) steps.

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
    force = _press(n)
    n_steps = max(1, round(seconds / dt))

    # numba: warm up (compiles or loads the cache), then time whole runs from détente
    action.press(force)
    action.step_into(10)

    def run_numba() -> None:
        action.state[:] = 0.0
        action.state[L.S_SETTLED] = 1.0
        action.step_into(n_steps)

    numba_ns = _best_of(repeats, run_numba) / (n * n_steps) * 1e9

    # numpy reference
    numpy_steps = min(NUMPY_STEPS, n_steps)
    inputs = action.inputs.copy()
    p = action.params

    def run_numpy() -> None:
        state = np.zeros((L.N_STATE, n))
        for k in range(numpy_steps):
            state = step_numpy(p, state, inputs, dt, k * dt)

    numpy_ns = _best_of(repeats, run_numpy) / (n * numpy_steps) * 1e9

    # scipy's adaptive RK45 on the continuous model
    span = min(IVP_SPAN_S, seconds)
    y0 = np.zeros(4 * n)
    result: dict[str, Any] = {}

    def run_ivp() -> None:
        result["sol"] = solve_ivp(rhs, (0.0, span), y0, method="RK45", rtol=1e-6, atol=1e-9,
                                  args=(p, inputs))

    ivp_ns = _best_of(repeats, run_ivp) / (n * span / dt) * 1e9
    sol = result["sol"]

    return {
        "bells": n,
        "dt_s": dt,
        "ns_per_bell_step": numba_ns,
        "peers": {
            "numpy": {"ns_per_bell_step": numpy_ns, "steps": numpy_steps},
            "scipy_solve_ivp": {"ns_per_bell_step": ivp_ns, "span_s": span,
                                "rhs_evaluations": int(sol.nfev), "success": bool(sol.success)},
        },
        "speedup_vs_numpy": numpy_ns / numba_ns,
        "speedup_vs_solve_ivp": ivp_ns / numba_ns,
        "realtime_budget_ns_per_bell_step": dt / n * 1e9,
        "machine": _machine(),
        "repeats": repeats,
        "seconds": n_steps * dt,
    }
