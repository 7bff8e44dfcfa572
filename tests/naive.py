"""Plain NumPy reference for the jitted kernels (``dynamics.reference``), and a loop over it."""

from __future__ import annotations

import numpy as np

from dynamics.reference import step_numpy

__all__ = ["run_reference", "step_numpy"]


def run_reference(
    params: np.ndarray, state: np.ndarray, inputs: np.ndarray, dt: float, n_steps: int
) -> np.ndarray:
    """The state after ``n_steps`` reference steps of ``dt`` s, as one kernel call would leave it
    (``t_rel`` counts from 0 at the first step). ``state`` is not modified."""
    state = np.array(state, dtype=np.float64, copy=True)
    for k in range(n_steps):
        state = step_numpy(params, state, inputs, dt, k * dt)
    return state
