"""The virtual finger: stroke shapes, several strokes, the JSON script and its errors."""

from __future__ import annotations

import json
import math

import pytest

from hw_bridge.finger import Finger, Stroke, dump_script, load_script, repeated


def test_half_sine_press() -> None:
    f = Finger([Stroke(0, start_s=1.0, peak_n=20.0, press_s=0.2)])
    assert f.force_n(0, 0.999) == 0.0
    assert f.force_n(0, 1.0) == 0.0
    assert f.force_n(0, 1.05) == pytest.approx(20.0 * math.sin(math.pi / 4))
    assert f.force_n(0, 1.1) == pytest.approx(20.0)
    assert f.force_n(0, 1.15) == pytest.approx(20.0 * math.sin(3 * math.pi / 4))
    assert f.force_n(0, 1.2) == 0.0
    assert f.touching(0, 1.0) and f.touching(0, 1.199)
    assert not f.touching(0, 1.2) and not f.touching(0, 0.9)
    assert f.force_n(1, 1.1) == 0.0 and not f.touching(1, 1.1)


def test_hold_keeps_the_peak_then_falls() -> None:
    s = Stroke(2, start_s=0.0, peak_n=8.0, press_s=0.1, hold_s=0.3)
    f = Finger([s])
    assert f.force_n(2, 0.05) == pytest.approx(8.0)
    assert f.force_n(2, 0.2) == pytest.approx(8.0)
    assert f.force_n(2, 0.35) == pytest.approx(8.0)
    assert f.force_n(2, 0.375) == pytest.approx(8.0 * math.sin(3 * math.pi / 4))
    assert s.end_s == pytest.approx(0.4)
    assert f.force_n(2, 0.4) == 0.0
    assert f.end_s == pytest.approx(0.4)


def test_force_is_continuous() -> None:
    f = Finger([Stroke(0, 0.0, 10.0, 0.1, hold_s=0.05)])
    samples = [f.force_n(0, k * 1e-4) for k in range(1600)]
    jumps = [abs(b - a) for a, b in zip(samples, samples[1:], strict=False)]
    assert max(jumps) < 10.0 * math.pi * 1e-4 / 0.1 * 1.01
    assert max(samples) == pytest.approx(10.0)


def test_repeated_strokes_and_overlap_takes_the_larger() -> None:
    strokes = repeated(1, start_s=0.5, count=4, interval_s=0.15, peak_n=12.0, press_s=0.1)
    assert [s.start_s for s in strokes] == pytest.approx([0.5, 0.65, 0.8, 0.95])
    f = Finger(strokes)
    assert f.batons == frozenset({1})
    assert f.force_n(1, 0.7) == pytest.approx(12.0)
    assert not f.touching(1, 0.62)
    both = Finger([Stroke(0, 0.0, 5.0, 1.0), Stroke(0, 0.4, 30.0, 0.2)])
    assert both.force_n(0, 0.5) == pytest.approx(30.0)
    assert both.force_n(0, 0.3) == pytest.approx(5.0 * math.sin(0.3 * math.pi))
    assert repeated(0, 0.0, 0, 0.1, 1.0, 0.1) == []
    with pytest.raises(ValueError, match="interval_s"):
        repeated(0, 0.0, 3, 0.0, 1.0, 0.1)


def test_script_round_trip() -> None:
    text = (
        '[{"baton": 0, "start_s": 0.5, "peak_n": 20, "press_s": 0.1},'
        ' {"baton": 3, "start_s": 1, "peak_n": 8.5, "press_s": 0.2, "hold_s": 0.3}]'
    )
    strokes = load_script(text)
    assert strokes == [Stroke(0, 0.5, 20.0, 0.1), Stroke(3, 1.0, 8.5, 0.2, 0.3)]
    assert load_script(dump_script(strokes)) == strokes
    assert load_script("[]") == []


@pytest.mark.parametrize(
    ("item", "match"),
    [
        ({"start_s": 0, "peak_n": 1, "press_s": 0.1}, "stroke 1: missing key 'baton'"),
        ({"baton": 0, "start_s": 0, "peak_n": 1}, "stroke 1: missing key 'press_s'"),
        (
            {"baton": 0, "start_s": 0, "peak_n": 1, "press_s": 0.1, "speed": 2},
            "stroke 1: unknown key 'speed'",
        ),
        ({"baton": -1, "start_s": 0, "peak_n": 1, "press_s": 0.1}, "stroke 1: 'baton'"),
        ({"baton": 1.5, "start_s": 0, "peak_n": 1, "press_s": 0.1}, "stroke 1: 'baton'"),
        ({"baton": True, "start_s": 0, "peak_n": 1, "press_s": 0.1}, "stroke 1: 'baton'"),
        ({"baton": 0, "start_s": "soon", "peak_n": 1, "press_s": 0.1}, "stroke 1: 'start_s'"),
        ({"baton": 0, "start_s": 0, "peak_n": -3, "press_s": 0.1}, "stroke 1: 'peak_n'"),
        ({"baton": 0, "start_s": 0, "peak_n": 1, "press_s": 0}, "stroke 1: 'press_s'"),
        (
            {"baton": 0, "start_s": 0, "peak_n": 1, "press_s": 0.1, "hold_s": -1},
            "stroke 1: 'hold_s'",
        ),
        ([0, 0, 1, 0.1], "stroke 1: must be an object"),
    ],
)
def test_script_errors_name_the_stroke_and_key(item: object, match: str) -> None:
    good = {"baton": 0, "start_s": 0, "peak_n": 1, "press_s": 0.1}
    with pytest.raises(ValueError, match=match):
        load_script(json.dumps([good, item]))


def test_script_must_be_a_json_list() -> None:
    with pytest.raises(ValueError, match="not JSON"):
        load_script("[{")
    with pytest.raises(ValueError, match="list"):
        load_script('{"baton": 0}')


def test_stroke_validates_itself() -> None:
    with pytest.raises(ValueError, match="press_s"):
        Stroke(0, 0.0, 1.0, -0.1)
    with pytest.raises(ValueError, match="baton"):
        Stroke(True, 0.0, 1.0, 0.1)


def test_a_following_finger_resists_only_a_fast_rise_then_leaves() -> None:
    s = Stroke(0, 1.0, 20.0, 0.1, follow_s=0.25, follow_damping_n_s_m=100.0, follow_rise_m_s=0.15)
    assert s.press_end_s == pytest.approx(1.1) and s.end_s == pytest.approx(1.35)
    finger = Finger([s])
    # following: the baton rising (down +: a negative velocity) faster than 0.15 m/s is
    # resisted, slower or falling is not (the finger pushes, never pulls)
    assert finger.force_n(0, 1.2, -0.55) == pytest.approx(100.0 * 0.4)
    assert finger.force_n(0, 1.2, -0.1) == 0.0
    assert finger.force_n(0, 1.2, 0.3) == 0.0
    assert finger.touching(0, 1.3) and not finger.touching(0, 1.36)
    assert finger.force_n(0, 1.36, -2.0) == 0.0  # gone
    # the press itself does not depend on the baton's motion
    assert finger.force_n(0, 1.05, -2.0) == finger.force_n(0, 1.05) == pytest.approx(20.0)


def test_a_following_finger_round_trips_and_is_checked() -> None:
    text = (
        '[{"baton": 2, "start_s": 1.5, "peak_n": 40, "press_s": 0.15, "follow_s": 0.25,'
        ' "follow_damping_n_s_m": 120}]'
    )
    strokes = load_script(text)
    assert strokes == [Stroke(2, 1.5, 40.0, 0.15, follow_s=0.25, follow_damping_n_s_m=120.0)]
    assert load_script(dump_script(strokes)) == strokes
    bad = {"baton": 0, "start_s": 0, "peak_n": 1, "press_s": 0.1, "follow_damping_n_s_m": -5}
    with pytest.raises(ValueError, match="stroke 0: 'follow_damping_n_s_m'"):
        load_script(json.dumps([bad]))


def test_a_hand_that_follows_the_baton_up_sounds_the_bell_once() -> None:
    """The bench's stroke of Canberra's bell 12 (40 N for 0.15 s): the finger that leaves the
    baton lets the clapper's rebound strike again; following it up as the engine's own
    strokes do (server.engine.inputs), it sounds once."""
    import numpy as np

    import profiles
    from dynamics import analysis as A
    from dynamics import layout as L
    from server.engine.inputs import FOLLOW_RISE_M_S, FOLLOW_S, FOLLOW_TAU_S

    params = profiles.load("canberra").params()
    col = profiles.load("canberra").bell_index(12)
    tip = float(params[L.P_BATON_TIP_ARM, col])
    damping = A.tip_mass_kg(params, col) / FOLLOW_TAU_S

    def strikes(stroke: Stroke) -> list[float]:
        finger = Finger([stroke])
        action = A.at_rest(np.ascontiguousarray(params[:, col : col + 1]))
        out = []
        for k in range(int(1.0 / A.TICK_S)):
            v = float(action.state[L.S_BATON_RATE, 0]) * tip
            action.press(finger.force_n(0, (k + 0.5) * A.TICK_S, v))
            out += [s.impact_velocity_m_s for s in action.advance(A.TICK_S)]
        return out

    assert len(strikes(Stroke(0, 0.0, 40.0, 0.15))) == 2  # the rebound strikes again
    once = strikes(
        Stroke(
            0,
            0.0,
            40.0,
            0.15,
            follow_s=FOLLOW_S,
            follow_damping_n_s_m=damping,
            follow_rise_m_s=FOLLOW_RISE_M_S,
        )
    )
    assert len(once) == 1 and once[0] > 0.2
