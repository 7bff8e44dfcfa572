"""Fixtures shared across the suite: the shipped Canberra instrument and its parameters."""

from __future__ import annotations

import numpy as np
import pytest

import profiles


@pytest.fixture(scope="session")
def canberra() -> profiles.Instrument:
    return profiles.load("canberra")


@pytest.fixture(scope="session")
def loughborough() -> profiles.Instrument:
    return profiles.load("loughborough")


@pytest.fixture(scope="session")
def canberra_params(canberra: profiles.Instrument) -> np.ndarray:
    """``(N_PARAMS, 55)`` parameters of the Canberra carillon (read-only: copy before editing)."""
    params = np.ascontiguousarray(profiles.to_params(canberra), dtype=np.float64)
    params.setflags(write=False)
    return params


@pytest.fixture(scope="session")
def canberra_slice(canberra_params: np.ndarray) -> np.ndarray:
    """Bells 1 (forward spring), 28 (no spring) and 55 (return spring): small enough for the
    pure-Python pass under ``NUMBA_DISABLE_JIT=1``."""
    params = np.ascontiguousarray(canberra_params[:, [0, 27, 54]])
    params.setflags(write=False)
    return params
