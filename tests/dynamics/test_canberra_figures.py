"""The calibrated Canberra profile meets MODEL.md §4's static figures and §1's travel."""

from __future__ import annotations

import math

import numpy as np
import pytest

import profiles
from dynamics import analysis as A
from dynamics.calibrate import break_force_n


@pytest.fixture(scope="module")
def curves(canberra_params: np.ndarray) -> list[A.StaticCurve]:
    return [A.static_curve(canberra_params, b, n_points=5) for b in range(canberra_params.shape[1])]


def test_breakaway_forces_meet_the_measured_table(curves: list[A.StaticCurve]) -> None:
    force = {b + 1: c.break_force_n for b, c in enumerate(curves)}
    assert 20.0 <= force[1] <= 30.0  # the bourdon
    assert force[4] == pytest.approx(10.0, abs=1.0)  # forward spring
    assert force[28] < 3.0  # no spring, middle of the keyboard
    for bell in range(35, 56):  # the top bells, return springs
        assert 1.0 <= force[bell] <= 3.0, bell


def test_bell_4_clapper_hold_with_and_without_its_forward_spring(
    canberra_params: np.ndarray,
) -> None:
    without = A.clapper_hold_force_n(canberra_params, 3, with_spring=False)
    with_spring = A.clapper_hold_force_n(canberra_params, 3, with_spring=True)
    assert without == pytest.approx(155.0, abs=3.0)
    assert 75.0 <= with_spring <= 90.0
    assert A.spring_share(canberra_params, 3) == pytest.approx(0.5, abs=0.05)


def test_travel_at_full_stroke(curves: list[A.StaticCurve]) -> None:
    for b, c in enumerate(curves):
        assert math.degrees(c.baton_rad) == pytest.approx(12.0, abs=1.5), b + 1
        assert math.degrees(c.crank_rad) == pytest.approx(24.0, abs=3.0), b + 1
        assert 0.0 < math.degrees(c.clapper_rad) < 2.0, b + 1
        assert c.tip_m[-1] == pytest.approx(0.065, abs=0.006), b + 1  # 6-7 cm at the tip


def test_heavy_bells_need_more_force_than_light_ones(
    curves: list[A.StaticCurve], canberra: profiles.Instrument
) -> None:
    breaks = np.array([c.break_force_n for c in curves])
    holds = np.array([c.hold_force_n for c in curves])
    weights = np.array([b.weight_kg for b in canberra.bells])
    assert (np.diff(breaks) <= 1e-6).all()  # never lighter bell, heavier baton
    # the holding force follows the weight too, broadly: every bell of the bottom octave needs
    # more than any bell of the top two
    assert holds[:12].min() > holds[-24:].max()
    assert np.corrcoef(np.log(weights), np.log(breaks))[0, 1] > 0.9


def test_force_varies_continuously_but_not_linearly(
    curves: list[A.StaticCurve], canberra: profiles.Instrument
) -> None:
    breaks = np.array([c.break_force_n for c in curves])
    ratios = breaks[:-1] / breaks[1:]
    assert ratios.max() < 1.7  # no jump between neighbours
    weights = np.array([b.weight_kg for b in canberra.bells])
    linear = np.polyfit(weights, breaks, 1)
    assert np.abs(np.polyval(linear, weights) - breaks).max() > 1.0  # not a straight line


def test_going_down_needs_more_than_coming_up(curves: list[A.StaticCurve]) -> None:
    for c in curves:
        assert (c.down_n > c.up_n).all()


def test_calibration_targets_are_met_for_loughborough_too() -> None:
    inst = profiles.load("loughborough")
    params = inst.params()
    targets = profiles.targets_n(inst)
    for b in range(params.shape[1]):
        assert break_force_n(params, b) == pytest.approx(targets[b], abs=2e-3), b + 1
    assert (np.diff([break_force_n(params, b) for b in range(params.shape[1])]) <= 1e-6).all()
