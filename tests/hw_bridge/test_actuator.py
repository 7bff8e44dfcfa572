"""The actuator alone: servo tracking, the force estimate, the current and supply limits,
limp, the end stops."""

from __future__ import annotations

import math

import pytest

from hw_bridge.actuator import Actuator, ActuatorSpec
from hw_bridge.messages import Status

TICK_S = 1e-3


def test_default_gains_make_a_critically_damped_60_hz_loop() -> None:
    spec = ActuatorSpec()
    omega = math.sqrt(spec.position_gain_n_per_m / spec.mass_kg)
    assert omega / (2 * math.pi) == pytest.approx(60.0)
    zeta = spec.velocity_gain_n_s_per_m / (2 * math.sqrt(spec.mass_kg * spec.position_gain_n_per_m))
    assert zeta == pytest.approx(1.0)
    assert spec.max_force_n == pytest.approx(120.0)
    assert spec.max_velocity_m_s == pytest.approx(4.0)
    assert spec.travel_m == pytest.approx(0.080)


def test_spec_refuses_nonsense() -> None:
    with pytest.raises(ValueError, match="mass_kg"):
        ActuatorSpec(mass_kg=0.0)
    with pytest.raises(ValueError, match="min_position_m"):
        ActuatorSpec(min_position_m=0.1)


@pytest.mark.parametrize("feed_forward", [True, False])
def test_servo_tracks_a_slow_ramp_within_half_a_millimetre(feed_forward: bool) -> None:
    act = Actuator()
    speed = 0.06  # m/s: full travel in a second
    worst = 0.0
    for k in range(1000):
        target = speed * k * TICK_S
        act.step(TICK_S, target, speed if feed_forward else 0.0, 0.0)
        # the set-point the servo held at the end of the tick
        reached = target + (speed * TICK_S if feed_forward else 0.0)
        worst = max(worst, abs(act.true_position_m - reached))
    assert worst < 0.5e-3
    assert act.flags == Status.ENABLED


def test_force_estimate_converges_to_a_steady_finger_within_3_percent() -> None:
    act = Actuator(position_m=0.02)
    finger = 10.0
    errors = []
    for k in range(400):
        act.step(TICK_S, 0.02, 0.0, finger)
        if k >= 300:
            errors.append(act.force_estimate_n() - finger)
    assert max(abs(e) for e in errors) < 0.03 * finger
    # the servo holds: the deflection is the finger over the position gain
    deflection = act.true_position_m - 0.02
    assert deflection == pytest.approx(finger / act.spec.position_gain_n_per_m, rel=0.05)


def test_force_estimate_follows_a_press_on_a_held_baton() -> None:
    act = Actuator(position_m=0.01)
    worst = 0.0
    for k in range(200):
        t = k * TICK_S
        force = 20.0 * math.sin(math.pi * t / 0.1) if t < 0.1 else 0.0
        act.step(TICK_S, 0.01, 0.0, force)
        worst = max(worst, abs(act.force_estimate_n() - force))
    assert worst < 0.05 * 20.0


def test_current_limit_caps_the_motor_force() -> None:
    act = Actuator()
    peak = 0.0
    for _ in range(20):
        act.step(TICK_S, 0.07, 0.0, 0.0)  # 70 mm away: the servo asks for far too much
        peak = max(peak, abs(act.motor_force_n))
    assert peak == pytest.approx(act.spec.max_force_n)
    assert abs(act.current_a) <= act.spec.current_limit_a


def test_at_limit_is_reported_while_clipping() -> None:
    act = Actuator()
    act.step(TICK_S, 0.07, 0.0, 0.0)
    assert act.flags == Status.ENABLED | Status.AT_LIMIT
    for _ in range(300):
        act.step(TICK_S, 0.07, 0.0, 0.0)
    assert not act.at_limit


def test_back_emf_limits_the_current_at_speed() -> None:
    spec = ActuatorSpec()
    speed = 3.5  # m/s, down, towards a set-point far below
    act = Actuator(spec, position_m=0.0, velocity_m_s=speed)
    act.step(spec.internal_step_s, 0.07, speed, 0.0)
    headroom_a = (spec.supply_v - spec.back_emf_v_s_per_m * speed) / spec.resistance_ohm
    assert headroom_a < spec.current_limit_a  # the supply binds, not the current limit
    assert act.current_a == pytest.approx(headroom_a)
    assert act.at_limit
    # moving the other way, the same supply drives a braking current up to the limit
    act = Actuator(spec, position_m=0.07, velocity_m_s=speed)
    act.step(spec.internal_step_s, 0.0, 0.0, 0.0)
    assert act.current_a == pytest.approx(-spec.current_limit_a)


def test_limp_leaves_the_baton_to_the_finger() -> None:
    act = Actuator()
    act.limp()
    assert act.flags == Status.LIMP
    force = 5.0
    for _ in range(50):
        act.step(TICK_S, 0.0, 0.0, force)  # the set-point is ignored
        assert act.current_a == 0.0
    t = 50 * TICK_S
    c = act.spec.viscous_damping_n_s_per_m
    tau = act.spec.mass_kg / c
    free_fall = force / c * (t - tau * (1.0 - math.exp(-t / tau)))  # only bearing friction
    assert act.true_position_m == pytest.approx(free_fall, rel=0.01)
    assert act.force_estimate_n() == pytest.approx(force, rel=0.05)
    # on to the lower end stop, which holds it there
    for _ in range(500):
        act.step(TICK_S, 0.0, 0.0, force)
    assert act.true_position_m == pytest.approx(act.spec.max_position_m, abs=0.1e-3)
    assert abs(act.true_velocity_m_s) < 1e-3


def test_engage_after_limp_brings_the_baton_back() -> None:
    act = Actuator(position_m=0.03)
    act.limp()
    act.step(TICK_S, 0.0, 0.0, 0.0)
    act.engage()
    for _ in range(100):
        act.step(TICK_S, 0.01, 0.0, 0.0)
    assert act.flags & Status.ENABLED
    assert act.true_position_m == pytest.approx(0.01, abs=0.05e-3)


def test_upper_end_stop_holds_a_baton_driven_past_it() -> None:
    act = Actuator()
    for _ in range(200):
        act.step(TICK_S, -0.02, 0.0, 0.0)  # beyond the travel: the stop takes the servo's push
    assert act.true_position_m < act.spec.min_position_m
    assert act.true_position_m > act.spec.min_position_m - 0.5e-3
    assert abs(act.motor_force_n) <= act.spec.max_force_n


def test_no_phantom_finger_while_the_servo_accelerates_hard() -> None:
    act = Actuator()
    worst = 0.0
    for k in range(50):
        act.step(TICK_S, 0.03 if k else 0.0, 0.0, 0.0)  # a 30 mm step: current-limited
        worst = max(worst, abs(act.force_estimate_n()))
    assert worst < 0.5  # below the device's HAND threshold
