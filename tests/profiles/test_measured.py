"""Calibrating from a technician's measurements (``carillon profile calibrate NAME --measured
FILE.csv``): known laws recovered from traces the model itself made, with noise; bad files
refused by line and column, nothing written."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import profiles
from dynamics import analysis as A
from server.cli import main

BELLS = """bell,note,weight_kg,spring
1,A#3,3044,forward
2,C#4,1866,forward
3,D#4,1359,forward
4,C6,80,none
5,B6,23,return
"""
TRUE_TARGETS: dict[str, Any] = dict(
    sweep=dict(bell=3, speed_m_s=0.0035, slope_n_per_m=80.0, offset_n=1.0),
    free_motion=[dict(bell=1, moving_s=3.0), dict(bell=2, moving_s=2.6)],
)
START_TARGETS: dict[str, Any] = dict(
    sweep=dict(bell=3, speed_m_s=0.0035, slope_n_per_m=150.0, offset_n=0.4),
    free_motion=[dict(bell=1, moving_s=1.0)],
)


def _tiny(tmp_path: Path, targets: dict[str, Any]) -> profiles.Instrument:
    path = tmp_path / "bells.csv"
    path.write_text(BELLS, encoding="utf-8")
    inst = profiles.generate(
        path,
        id="tiny",
        name="Tiny Carillon",
        place="Nowhere",
        transposition_semitones=0,
        reference_bell=1,
        targets=targets,
    )
    calibrated, fit = profiles.calibrate(inst)
    assert fit.converged
    return calibrated


def _measure(truth: profiles.Instrument, path: Path, rng: np.random.Generator) -> None:
    """What a technician would record on ``truth``: each bell's breakaway force (a gauge read
    to 1 %), bell 3's slow sweep (a finger sensor, 0.05 N of noise, 50 Hz) and the free motion
    of bells 1 and 2 (a motion sensor, 0.1 mm of noise, 200 Hz)."""
    params = truth.params()
    lines = ["# made by the model itself", "bell,measure,x,value"]
    for i, b in enumerate(truth.bells):
        force = A.static_curve(params, i, n_points=2).break_force_n
        lines.append(f"{b.bell},break_force,,{force * (1 + 0.01 * rng.uniform(-1, 1)):.4f}")
    s = A.sweep(params, 2, 0.0035, n_points=60)
    for name, tips, forces in (
        ("sweep_down", s.down_tip_m, s.down_force_n),
        ("sweep_up", s.up_tip_m, s.up_force_n),
    ):
        noisy = forces + rng.normal(0.0, 0.05, forces.size)
        lines += [f"3,{name},{x:.5f},{f:.3f}" for x, f in zip(tips, noisy, strict=True)]
    for i in (0, 1):
        m = A.free_motion(params, i, duration_s=5.0, sample_s=5e-3)
        noisy = m.tip_m + rng.normal(0.0, 1e-4, m.tip_m.size)
        lines += [f"{i + 1},free_motion,{t:.3f},{x:.6f}" for t, x in zip(m.t_s, noisy, strict=True)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def test_calibration_recovers_the_laws_that_made_the_traces(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    truth = _tiny(tmp_path, TRUE_TARGETS)
    start = _tiny(tmp_path, START_TARGETS)
    known, first = truth.calibration, start.calibration
    assert abs(first.forward_spring_exponent - known.forward_spring_exponent) > 1.0
    assert first.cable_damping_ratio > 2 * known.cable_damping_ratio
    measured = tmp_path / "measured.csv"
    _measure(truth, measured, np.random.default_rng(14))
    start_path = tmp_path / "start.json"
    profiles.save(start, start_path)
    out = tmp_path / "fitted.json"

    assert (
        main(
            [
                "profile",
                "calibrate",
                str(start_path),
                "--measured",
                str(measured),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "5/5" in captured.err  # the progress bar, one tick per bell
    assert "calibrate: sweep target: bell 3" in captured.err  # and each dynamic step
    assert "error before" in captured.out and "error after" in captured.out
    for name in (
        "bell 1 break force N",
        "bell 3 sweep slope N/cm",
        "bell 3 sweep offset N",
        "bell 1 in motion s",
        "bell 2 in motion s",
    ):
        assert name in captured.out, name
    fitted = profiles.load(str(out))
    got = fitted.calibration
    assert got.forward_spring_exponent == pytest.approx(known.forward_spring_exponent, rel=0.1)
    assert got.friction_pivot_n_per_n == pytest.approx(known.friction_pivot_n_per_n, rel=0.15)
    assert got.cable_damping_ratio == pytest.approx(known.cable_damping_ratio, rel=0.3)
    p_true, p_fit = truth.params(), fitted.params()
    for i in range(len(truth.bells)):
        assert A.static_curve(p_fit, i, 2).break_force_n == pytest.approx(
            A.static_curve(p_true, i, 2).break_force_n, rel=0.015
        ), i + 1


GOOD_HEADER = "bell,measure,x,value\n"


@pytest.mark.parametrize(
    "text, where",
    [
        ("bell,what,x,value\n4,break_force,,10\n", "line 1, column 2 (measure)"),
        (
            "# a comment\n" + GOOD_HEADER + "4,break_force,,10\nfour,break_force,,10\n",
            "line 4, column 1 (bell)",
        ),
        (GOOD_HEADER + "4,break_force,,10\n99,break_force,,10\n", "line 3, column 1 (bell)"),
        (GOOD_HEADER + "4,brake_force,,10\n", "line 2, column 2 (measure)"),
        (GOOD_HEADER + "4,break_force,,ten\n", "line 2, column 4 (value)"),
        (GOOD_HEADER + "4,break_force,,nan\n", "line 2, column 4 (value)"),
        (GOOD_HEADER + "4,break_force,,-3\n", "line 2, column 4 (value)"),
        (GOOD_HEADER + "4,break_force,0.1,10\n", "line 2, column 3 (x)"),
        (GOOD_HEADER + "4,break_force,,10\n4,break_force,,11\n", "line 3, column 1 (bell)"),
        (GOOD_HEADER + "9,sweep_down,,3\n", "line 2, column 3 (x)"),
        (GOOD_HEADER + "9,sweep_down,6.3,3\n", "line 2, column 3 (x)"),
        (GOOD_HEADER + "9,sweep_down,0.01,3\n8,sweep_up,0.01,2\n", "line 3, column 1 (bell)"),
        (
            GOOD_HEADER + "4,free_motion,0.0,0.06\n4,free_motion,0.2,0.01\n4,free_motion,0.1,0\n",
            "line 4, column 3 (x)",
        ),
        (GOOD_HEADER + "4,free_motion,0.0,60\n", "line 2, column 4 (value)"),
        (GOOD_HEADER + "4,break_force,,10,extra\n", "line 2, column 5 (row)"),
        (GOOD_HEADER + "4,break_force\n", "line 2, column 3 (row)"),
    ],
)
def test_a_malformed_file_is_refused_naming_line_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, where: str
) -> None:
    measured = tmp_path / "bad.csv"
    measured.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError, match=where.replace("(", r"\(").replace(")", r"\)")):
        profiles.read_measured(measured, profiles.load("canberra"))
    out = tmp_path / "new.json"
    assert (
        main(["profile", "calibrate", "canberra", "--measured", str(measured), "--out", str(out)])
        == 2
    )
    err = capsys.readouterr().err
    assert where in err and str(measured) in err
    assert not out.exists()


@pytest.mark.parametrize(
    "text, says",
    [
        (GOOD_HEADER, "a header but no measurements"),
        ("# nothing\n", "no header"),
        (GOOD_HEADER + "9,sweep_down,0.01,3\n9,sweep_up,0.01,2\n", "at least 3 sweep_down"),
        (GOOD_HEADER + "4,free_motion,0.0,0.06\n4,free_motion,0.01,0.05\n", "at least 10"),
    ],
)
def test_an_incomplete_file_is_refused(tmp_path: Path, text: str, says: str) -> None:
    measured = tmp_path / "short.csv"
    measured.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError, match=says):
        profiles.read_measured(measured, profiles.load("canberra"))


def test_measured_forces_replace_the_anchors_they_cover() -> None:
    inst = profiles.load("canberra")
    measured = profiles.measured.Measured(break_force_n={4: 12.0, 28: 2.0})
    got = profiles.with_targets(inst, measured).calibration.break_force_anchors
    weights = {b.bell: b.weight_kg for b in inst.bells}
    assert (weights[4], 12.0) in got and (weights[28], 2.0) in got
    assert (6000.0, 25.0) in got and (7.0, 1.1) in got  # outside the measured range: kept
    assert (96.3, 1.5) not in got  # inside it: the measurement wins
