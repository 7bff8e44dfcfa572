"""``server.bench.bench_dynamics`` returns the shape the CLI prints (a shape test, not timing)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from server.bench import bench_dynamics


@pytest.fixture(scope="module")
def three_bells() -> np.ndarray:
    try:
        import profiles

        params = profiles.to_params(profiles.load("canberra"))
    except (ImportError, AttributeError):
        # TODO(lead): remove fallback once profiles.load exists
        params = np.load("/tmp/proto/P.npy")
    return np.ascontiguousarray(params[:, [0, 27, 54]])


def _positive(x: object) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0.0


def test_bench_dynamics_shape(three_bells: np.ndarray) -> None:
    result = bench_dynamics(three_bells, dt_s=2e-5, seconds=0.002, repeats=1)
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
def test_bench_dynamics_rejects(three_bells: np.ndarray, kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        bench_dynamics(three_bells, **kwargs)
