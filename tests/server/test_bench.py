"""``server.bench.dynamics.bench_dynamics`` returns the shape the CLI prints (not timing)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from server.bench.dynamics import bench_dynamics


def _positive(x: object) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0.0


def test_bench_dynamics_shape(canberra_slice: np.ndarray) -> None:
    result = bench_dynamics(canberra_slice, dt_s=2e-5, seconds=0.002, repeats=1)
    assert result["bells"] == 3
    assert result["dt_s"] == 2e-5
    assert _positive(result["ns_per_bell_step"])
    assert set(result["peers"]) == {"numpy", "scipy_solve_ivp"}
    for peer in result["peers"].values():
        assert _positive(peer["ns_per_bell_step"])
    assert _positive(result["speedup_vs_numpy"]) and _positive(result["speedup_vs_solve_ivp"])
    assert isinstance(result["machine"], str) and result["machine"]
    json.dumps(result, allow_nan=False)  # what ``carillon bench dynamics --json`` prints


@pytest.mark.parametrize("kwargs", [{"seconds": 0.0}, {"repeats": 0}])
def test_bench_dynamics_rejects(canberra_slice: np.ndarray, kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        bench_dynamics(canberra_slice, **kwargs)
