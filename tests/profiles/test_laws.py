"""The instrument-wide laws fitted to Canberra's dynamic figures are what generated instruments
(Loughborough, ``carillon profile generate``) inherit."""

from __future__ import annotations

from pathlib import Path

import pytest

import profiles
from dynamics.calibrate import free_moving_s
from profiles.generate import (
    CABLE_DAMPING_RATIO,
    FORWARD_SPRING_EXPONENT,
    FRICTION_PIVOT_N_PER_N,
    REFERENCE,
)


def _laws(inst: profiles.Instrument) -> tuple[float, float, float]:
    c = inst.calibration
    return c.forward_spring_exponent, c.friction_pivot_n_per_n, c.cable_damping_ratio


def test_the_generator_states_canberras_fitted_laws(canberra: profiles.Instrument) -> None:
    assert canberra.calibration.sweep is not None and canberra.calibration.free_motion
    assert _laws(canberra) == (
        FORWARD_SPRING_EXPONENT,
        FRICTION_PIVOT_N_PER_N,
        CABLE_DAMPING_RATIO,
    ), "profiles/generate.py's law constants must be what Canberra's calibration fitted"
    assert REFERENCE.cable_damping_ratio == CABLE_DAMPING_RATIO


def test_loughborough_inherits_them_and_feels_alike(loughborough: profiles.Instrument) -> None:
    assert _laws(loughborough) == _laws(profiles.load("canberra"))
    assert loughborough.calibration.sweep is None and not loughborough.calibration.free_motion
    params = loughborough.params()
    bourdon = free_moving_s(params, 0)
    treble = free_moving_s(params, len(loughborough.bells) - 1)
    assert 2.0 <= bourdon <= 4.0  # a low bell keeps moving, as Canberra's do
    assert treble <= 0.5


def test_a_generated_instrument_keeps_the_laws_through_calibration(tmp_path: Path) -> None:
    path = tmp_path / "bells.csv"
    path.write_text("bell,note,weight_kg\n1,C4,2000\n2,D4,1500\n3,E4,60\n", encoding="utf-8")
    inst = profiles.generate(
        path, id="tiny", name="Tiny", place="Nowhere", transposition_semitones=0
    )
    calibrated, fit = profiles.calibrate(inst)
    assert fit.converged
    assert _laws(calibrated) == pytest.approx(_laws(inst))
    assert _laws(inst) == (FORWARD_SPRING_EXPONENT, FRICTION_PIVOT_N_PER_N, CABLE_DAMPING_RATIO)
    # the friction law gives the heavier clapper's baton more friction
    breakaway = [b.friction.breakaway_n for b in calibrated.bells]
    assert breakaway[0] > breakaway[1] > breakaway[2] > REFERENCE.friction_breakaway_n
