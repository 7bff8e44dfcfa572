"""Behaviour of the action in play: strikes, let-off and re-tension, resting, free motion."""

from __future__ import annotations

import numpy as np
import pytest

from dynamics import REALTIME_STEP_S, Action, Strike
from dynamics import analysis as A
from dynamics import layout as L


def _one(params: np.ndarray, bell: int) -> np.ndarray:
    return np.ascontiguousarray(params[:, bell - 1 : bell])


def _stroke(
    params: np.ndarray,
    peak_n: float,
    press_s: float,
    dt_s: float,
    duration_s: float = 0.6,
    trace: bool = False,
) -> tuple[list[Strike], list[np.ndarray]]:
    """A half-sine press on a one-bell action from rest, force updated each 1 ms tick."""
    action = A.at_rest(params, dt_s=dt_s)
    strikes: list[Strike] = []
    frames = []
    for k in range(int(round(duration_s / A.TICK_S))):
        t = (k + 0.5) * A.TICK_S
        action.press(A.press_pulse(np.array([peak_n]), np.array([press_s]), t))
        strikes += action.advance(A.TICK_S)
        if trace:
            frames.append(action.observe().copy())
    return strikes, frames


@pytest.mark.parametrize(
    "bell, peak_n, press_s", [(4, 90.0, 0.25), (28, 12.0, 0.1), (55, 10.0, 0.08)]
)
def test_strike_matches_a_fine_step_reference(
    canberra_params: np.ndarray, bell: int, peak_n: float, press_s: float
) -> None:
    p = _one(canberra_params, bell)
    coarse, _ = _stroke(p, peak_n, press_s, REALTIME_STEP_S)
    fine, _ = _stroke(p, peak_n, press_s, 1e-6)
    assert coarse and fine
    a, b = coarse[0], fine[0]
    assert a.impact_velocity_m_s > 0.05
    assert a.impact_velocity_m_s == pytest.approx(b.impact_velocity_m_s, rel=0.01)
    assert a.time_s == pytest.approx(b.time_s, abs=1e-4)
    assert a.contact_s == pytest.approx(b.contact_s, rel=0.15)
    assert not a.still_moving and not a.resting


def test_contact_is_hertzian_shorter_when_harder(canberra_params: np.ndarray) -> None:
    p = _one(canberra_params, 28)
    soft, _ = _stroke(p, 8.0, 0.1, 1e-6)
    hard, _ = _stroke(p, 40.0, 0.1, 1e-6)
    v1, v2 = soft[0].impact_velocity_m_s, hard[0].impact_velocity_m_s
    assert v2 > 2 * v1
    expected = (v2 / v1) ** (-0.2)  # Hertz: contact time ∝ speed^(-1/5)
    assert hard[0].contact_s / soft[0].contact_s == pytest.approx(expected, rel=0.1)


@pytest.mark.nojit_ok
def test_slack_at_let_off_and_re_tension(canberra_params: np.ndarray) -> None:
    p = _one(canberra_params, 4)
    strikes, frames = _stroke(p, 120.0, 0.25, REALTIME_STEP_S, trace=True)
    tension = np.array([f[L.O_BATON_CABLE_TENSION, 0] for f in frames])
    lower = np.array([f[L.O_LOWER_FELT_FORCE, 0] for f in frames])
    assert strikes
    hit = int(strikes[0].time_s / A.TICK_S)
    # the baton has met the lower felt, the crank and clapper fly on: the cable goes slack
    assert lower[: hit + 1].max() > 0.0
    slack = np.flatnonzero(tension[: hit + 2] == 0.0)
    assert slack.size and slack[0] > 10
    # ... and snaps taut again, harder than the static pull of the press
    after = tension[slack[-1] :]
    static = A.equilibrium(p, 0, float(p[L.P_BATON_FULL_STROKE, 0])).tension_n
    assert after.max() > 1.2 * static


def test_a_slow_press_does_not_sound_the_bell(canberra_params: np.ndarray) -> None:
    for bell in (1, 4, 28, 55):
        p = _one(canberra_params, bell)
        assert A.sweep(p, 0, 0.01).strikes == ()
        assert A.sweep(p, 0, 0.6 if bell < 28 else 1.5).strikes  # a fast one does


def test_threshold_separates_silence_from_sound(canberra_params: np.ndarray) -> None:
    p = _one(canberra_params, 28)
    threshold = A.sounding_thresholds(p, 0, np.array([0.1]))[0]
    below, above = A.first_impacts(
        p, 0, np.array([0.97 * threshold, 1.03 * threshold]), np.array([0.1, 0.1])
    )
    assert below == 0.0 < above


def test_second_press_before_settling_is_flagged(canberra_params: np.ndarray) -> None:
    p = _one(canberra_params, 28)
    action = A.at_rest(p)
    strikes: list[Strike] = []
    # presses starting at 0, 0.12 s (the baton is still on its way back) and 1.0 s (settled)
    starts = (0.0, 0.12, 1.0)
    for k in range(1300):
        t = (k + 0.5) * A.TICK_S
        f = sum(
            float(A.press_pulse(np.array([20.0]), np.array([0.08]), t - t0)[0])
            for t0 in starts
            if t >= t0
        )
        action.press(f)
        strikes += action.advance(A.TICK_S)
    by_press = [
        [s for s in strikes if t0 <= s.time_s < t1]
        for t0, t1 in zip(starts, starts[1:] + (2.0,), strict=False)
    ]
    assert all(by_press), strikes
    assert not by_press[0][0].still_moving
    assert by_press[1][0].still_moving
    assert not by_press[2][0].still_moving


@pytest.mark.nojit_ok
def test_a_clapper_left_on_the_bell_is_reported_as_damping(canberra_params: np.ndarray) -> None:
    p = _one(canberra_params, 28).copy()
    # a mis-set lower felt lets the held baton keep the clapper on the bell
    p[L.P_BATON_FULL_STROKE, 0] *= 1.3
    action = A.at_rest(p)
    action.press(15.0)
    strikes = action.advance(0.5)
    resting = [s for s in strikes if s.resting]
    assert resting, strikes
    assert resting[0].contact_s == pytest.approx(p[L.P_RESTING_AFTER, 0], abs=1e-4)
    assert action.observe()[L.O_RESTING, 0] == 1.0
    action.press(0.0)
    action.advance(0.5)
    assert action.observe()[L.O_RESTING, 0] == 0.0


def test_a_low_bell_keeps_moving_long_after_release(canberra_params: np.ndarray) -> None:
    bass = A.free_motion(canberra_params, 0, duration_s=6.0)
    treble = A.free_motion(canberra_params, 54, duration_s=6.0)
    assert np.isfinite(bass.settle_s) and np.isfinite(treble.settle_s)
    assert bass.settle_s > 3.0 * treble.settle_s
    assert bass.tip_m[0] == pytest.approx(
        float(canberra_params[L.P_BATON_FULL_STROKE, 0] * canberra_params[L.P_BATON_TIP_ARM, 0]),
        abs=2e-3,
    )
    assert abs(bass.tip_m[-1]) < L.SETTLE_BAND_M


def test_slow_sweep_follows_the_static_curve(canberra_params: np.ndarray) -> None:
    for b in (3, 27, 54):
        curve = A.static_curve(canberra_params, b)
        sw = A.sweep(canberra_params, b, 0.01)
        mid = (sw.down_tip_m > 0.2 * curve.tip_m[-1]) & (sw.down_tip_m < 0.8 * curve.tip_m[-1])
        expect = np.interp(sw.down_tip_m[mid], curve.tip_m, curve.down_n)
        assert np.abs(sw.down_force_n[mid] - expect).max() < 0.1 * curve.hold_force_n + 0.1
        up = (sw.up_tip_m > 0.2 * curve.tip_m[-1]) & (sw.up_tip_m < 0.8 * curve.tip_m[-1])
        expect = np.interp(sw.up_tip_m[up], curve.tip_m, curve.up_n)
        assert np.abs(sw.up_force_n[up] - expect).max() < 0.1 * curve.hold_force_n + 0.1
        assert sw.down_force_n[mid].mean() > sw.up_force_n[up].mean()


def test_observe_reports_the_state(canberra_params: np.ndarray) -> None:
    action = Action(canberra_params)
    for b in range(action.n_bells):
        action.place(b, A.equilibrium(canberra_params, b, 0.0).crank_rad, 0.0)
    action.press(0.0)
    action.advance(0.05)
    o = action.observe()
    assert np.abs(o[L.O_TIP_POSITION]).max() < 1e-3  # at rest on the détente felt
    assert (o[L.O_UPPER_FELT_FORCE] > 0).all()
    assert (o[L.O_BATON_CABLE_TENSION] > 0).all()
    assert (o[L.O_CLAPPER_CABLE_TENSION] > 0).all()  # the clapper cable is always taut
    assert (o[L.O_BELL_FORCE] == 0).all() and (o[L.O_RESTING] == 0).all()
    rho = canberra_params[L.P_CRANK_CLAPPER_ARM] / canberra_params[L.P_CLAPPER_CABLE_ARM]
    np.testing.assert_allclose(o[L.O_CLAPPER_ANGLE], rho * o[L.O_CRANK_ANGLE])


def test_bad_input_is_refused_with_a_clear_message(canberra_params: np.ndarray) -> None:
    p = canberra_params.copy()
    p[L.P_CLAPPER_INERTIA, 6] = np.nan
    with pytest.raises(ValueError, match="bell column 6: clapper_inertia is not finite"):
        Action(p)
    p = canberra_params.copy()
    p[L.P_BATON_TIP_ARM, 2] = -0.3
    with pytest.raises(ValueError, match="bell column 2: baton_tip_arm must be > 0"):
        Action(p)
    with pytest.raises(ValueError, match="dt_s"):
        Action(canberra_params, dt_s=1e-3)
    with pytest.raises(ValueError, match="shape"):
        Action(canberra_params[:-1])
    with pytest.raises(ValueError, match="bell column 99"):
        A.static_curve(canberra_params, 99)
    with pytest.raises(ValueError, match="speed_m_s"):
        A.sweep(canberra_params, 0, 0.0)


def test_event_overflow_is_counted_not_lost_silently(canberra_slice: np.ndarray) -> None:
    action = Action(canberra_slice)
    for b in range(3):
        action.place(b, A.equilibrium(canberra_slice, b, 0.0).crank_rad, 0.0)
    action.events_i = action.events_i[:1].copy()
    action.events_f = action.events_f[:1].copy()
    action.press(np.array([300.0, 60.0, 60.0]))
    n = action.step_into(25000)  # half a second in one call: every bell strikes
    assert n == 1
    assert action.overflows >= 2
