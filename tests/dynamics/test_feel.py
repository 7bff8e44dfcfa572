"""The feel of the real instrument (MODEL.md §5): the calibrated Canberra profile against the
papers' dynamic figures, each measured the way the papers measured it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dynamics import analysis as A
from dynamics import layout as L
from dynamics.calibrate import moving_time_s, quasi_static_line, sweep_line

FREE_BELLS = (1, 4, 7, 9, 28, 41, 48, 55)


def _one(params: np.ndarray, bell: int) -> np.ndarray:
    return np.ascontiguousarray(params[:, bell - 1 : bell])


@pytest.fixture(scope="module")
def motions(canberra_params: np.ndarray) -> dict[int, A.FreeMotion]:
    return {b: A.free_motion(_one(canberra_params, b), 0, duration_s=6.0) for b in FREE_BELLS}


def _excursions(m: A.FreeMotion) -> int:
    """How many times the tip goes out past ±1 mm of détente (after being inside)."""
    outside = (np.abs(m.tip_m) >= L.SETTLE_BAND_M).astype(int)
    return int(np.count_nonzero(np.diff(outside) == 1))


def test_bell_9_sweep_at_0_35_cm_per_s(canberra_params: np.ndarray) -> None:
    """Force on tip position, down and up separately, as the papers regress it: 0.8 N/cm both
    ways (0.5–1.1 asked) and the down-stroke about 1 N above the up-stroke (0.5–1.5)."""
    s = A.sweep(_one(canberra_params, 9), 0, 0.0035)
    line = sweep_line(s.down_tip_m, s.down_force_n, s.up_tip_m, s.up_force_n)
    assert 50.0 <= line.down_slope_n_per_m <= 110.0
    assert 50.0 <= line.up_slope_n_per_m <= 110.0
    assert 0.5 <= line.offset_n <= 1.5
    assert s.strikes == ()  # so slow a press never sounds the bell
    # the quasi-static line the calibration iterates on is what the real sweep gives
    fast = quasi_static_line(canberra_params, 8)
    assert fast.slope_n_per_m == pytest.approx(line.slope_n_per_m, abs=5.0)
    assert fast.offset_n == pytest.approx(line.offset_n, abs=0.15)


@pytest.mark.parametrize("bell", [4, 7])
def test_low_batons_stay_in_periodic_motion(motions: dict[int, A.FreeMotion], bell: int) -> None:
    """Released from full stroke, the tip keeps coming back past ±1 mm for 2–4 s."""
    m = motions[bell]
    assert 2.0 <= moving_time_s(m.t_s, m.tip_m) <= 4.0
    assert 2.0 <= m.settle_s <= 4.0
    assert _excursions(m) >= 4  # it bounces: out, in and out again, many times
    late = m.t_s > 1.5
    assert np.abs(m.tip_m[late]).max() >= L.SETTLE_BAND_M  # still moving after 1.5 s


def test_bell_41_settles_at_once(motions: dict[int, A.FreeMotion]) -> None:
    assert motions[41].settle_s <= 0.5
    assert motions[41].settle_s < motions[4].settle_s / 3.0


def test_heavy_bells_keep_moving_longest(motions: dict[int, A.FreeMotion]) -> None:
    heavy = min(motions[b].settle_s for b in (1, 4, 7, 9))
    light = max(motions[b].settle_s for b in (41, 48, 55))
    assert heavy > 3.0 * light
    assert motions[28].settle_s < heavy


def test_neighbouring_bells_feel_alike(canberra_params: np.ndarray) -> None:
    """The slope along the stroke changes smoothly from bell to bell: no neighbour feels twice
    as stiff (or differs by more than 0.1 N/cm where both are nearly flat), and among the
    forward-sprung bells it falls steadily toward the treble."""
    slopes = np.array(
        [
            quasi_static_line(canberra_params, b, n_points=9).slope_n_per_m
            for b in range(canberra_params.shape[1])
        ]
    )
    assert (slopes > 0.0).all()
    for b in range(slopes.size - 1):
        pair = slopes[b : b + 2]
        assert pair.max() < 2.0 * pair.min() or np.ptp(pair) < 10.0, (b + 1, pair)
    forward = canberra_params[L.P_SPRING_SENSE] > 0.0
    assert (np.diff(slopes[forward]) < 0.0).all()


def test_a_repeated_note_needs_less_force(canberra_params: np.ndarray) -> None:
    """A stroke starting while bell 4's action is still moving after the previous one sounds the
    bell with less peak force than the same stroke from rest."""
    note = A.repeated_note(_one(canberra_params, 4), 0, np.array([0.1]), after_s=0.4)
    assert np.isfinite(note.from_rest_n).all()
    assert note.previous_n == pytest.approx(A.PREVIOUS_STROKE * note.from_rest_n)
    assert note.repeated_n[0] < 0.5 * note.from_rest_n[0]


def test_a_repeated_note_after_the_action_has_settled_is_a_stroke_from_rest(
    canberra_params: np.ndarray,
) -> None:
    note = A.repeated_note(_one(canberra_params, 55), 0, np.array([0.1]), after_s=1.5)
    assert note.repeated_n[0] == pytest.approx(note.from_rest_n[0], rel=0.02)


def test_simulate_strike_after_shows_the_repeated_note(capsys: pytest.CaptureFixture[str]) -> None:
    from server.cli import main

    argv = [
        "simulate",
        "strike",
        "--profile",
        "canberra",
        "--bell",
        "4",
        "--press",
        "0.1",
        "--forces",
        "50",
        "--after",
        "0.4",
    ]
    assert main([*argv, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"threshold_force_n", "points", "repeated"}
    repeated = doc["repeated"]
    assert repeated["after_s"] == 0.4 and repeated["press_s"] == [0.1]
    assert repeated["threshold_n"][0] < repeated["from_rest_n"][0]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "repeated note: the press starts 0.4 s after a previous stroke" in out
    assert "threshold repeated N" in out


def test_simulate_sweep_plots_points_and_regression_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli import main

    png = tmp_path / "sweep.png"
    assert (
        main(
            [
                "simulate",
                "sweep",
                "--profile",
                "canberra",
                "--bell",
                "9",
                "--speed",
                "0.05",
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "regression: down F = " in out and f"plot: {png.resolve()}" in out
    assert png.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
