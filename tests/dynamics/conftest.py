"""Fixtures shared by the dynamics tests: the Canberra instrument's parameters."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def canberra_params() -> np.ndarray:
    """``(N_PARAMS, 55)`` parameters of the Canberra carillon (read-only: copy before editing)."""
    try:
        import profiles

        params = profiles.to_params(profiles.load("canberra"))
    except (ImportError, AttributeError):
        # TODO(lead): remove fallback once profiles.load exists
        params = np.load("/tmp/proto/P.npy")
    params = np.ascontiguousarray(params, dtype=np.float64)
    params.setflags(write=False)
    return params


@pytest.fixture(scope="session")
def canberra_slice(canberra_params: np.ndarray) -> np.ndarray:
    """Bells 1 (forward spring), 28 (no spring) and 55 (return spring): small enough for the
    pure-Python pass under ``NUMBA_DISABLE_JIT=1``."""
    params = np.ascontiguousarray(canberra_params[:, [0, 27, 54]])
    params.setflags(write=False)
    return params
