"""The jitted kernel (through ``Action``) against the plain NumPy reference of the same model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dynamics import analysis
from dynamics import layout as L
from dynamics.model import REALTIME_STEP_S, Action
from dynamics.reference import rhs, step_numpy
from tests.naive import run_reference

RTOL = 1e-7
ATOL = 1e-10  # rad, rad/s
ATOL_FORCE_N = 1e-9
MECHANICAL = (L.S_CRANK_ANGLE, L.S_CRANK_RATE, L.S_BATON_ANGLE, L.S_BATON_RATE)
FORCES = (L.S_PLAYER_FORCE, L.S_FRICTION_FORCE)


def _assert_same_state(kernel: np.ndarray, reference: np.ndarray, where: str) -> None:
    for row in MECHANICAL:
        np.testing.assert_allclose(
            kernel[row],
            reference[row],
            rtol=RTOL,
            atol=ATOL,
            err_msg=f"{L.STATE_NAMES[row]} {where}",
        )
    for row in FORCES:
        np.testing.assert_allclose(
            kernel[row],
            reference[row],
            rtol=RTOL,
            atol=ATOL_FORCE_N,
            err_msg=f"{L.STATE_NAMES[row]} {where}",
        )


def _compare(action: Action, n_steps: int, chunk: int) -> np.ndarray:
    """Run the kernel and the reference side by side in calls of ``chunk`` steps, checking the
    state after each call; returns the reference's final state."""
    state = action.state.copy()
    done = 0
    while done < n_steps:
        n = min(chunk, n_steps - done)
        action.step_into(n)
        state = run_reference(action.params, state, action.inputs, action.dt_s, n)
        done += n
        _assert_same_state(action.state, state, f"after {done} steps")
    return state


def _at_detente(params: np.ndarray, dt_s: float = REALTIME_STEP_S) -> Action:
    action = Action(params, dt_s)
    for b in range(action.n_bells):
        action.place(b, analysis.equilibrium(action.params, b, 0.0).crank_rad, 0.0)
    return action


def _press_from_detente(params: np.ndarray, n_steps: int) -> None:
    action = _at_detente(params)
    action.press(np.linspace(40.0, 5.0, action.n_bells))  # N, bell 1 hardest
    final = _compare(action, n_steps, chunk=100)
    assert (final[L.S_BATON_ANGLE] > 0.0).all(), "every baton should have left détente"


def test_press_from_detente(canberra_params: np.ndarray) -> None:
    _press_from_detente(canberra_params, 2000)


@pytest.mark.nojit_ok
def test_press_from_detente_slice(canberra_slice: np.ndarray) -> None:
    _press_from_detente(canberra_slice, 400)


def _random_start(
    params: np.ndarray, forces: np.ndarray, stroke: np.ndarray, let_off: np.ndarray, n_steps: int
) -> None:
    """Baton at ``stroke`` × full stroke, crank where the baton cable is just taut plus
    ``let_off`` rad ahead (cable slack), at rest; constant ``forces`` N."""
    action = Action(params)
    p = action.params
    baton = stroke * p[L.P_BATON_FULL_STROKE]
    crank = p[L.P_BATON_CABLE_ARM] * baton / p[L.P_CRANK_BATON_ARM] + let_off
    for b in range(action.n_bells):
        action.place(b, float(crank[b]), float(baton[b]))
    action.press(forces)
    _compare(action, n_steps, chunk=n_steps // 2)


def _bells(n: int) -> st.SearchStrategy[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    unit = st.floats(0.0, 1.0, allow_nan=False)
    return st.tuples(
        arrays(np.float64, n, elements=st.floats(0.0, 100.0, allow_nan=False)),
        arrays(np.float64, n, elements=unit),
        arrays(np.float64, n, elements=unit),
    )


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_random_start(canberra_params: np.ndarray, data: st.DataObject) -> None:
    forces, stroke, let_off = data.draw(_bells(canberra_params.shape[1]))
    _random_start(canberra_params, forces, stroke, 0.03 * let_off, 200)


@pytest.mark.nojit_ok
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_random_start_slice(canberra_slice: np.ndarray, data: st.DataObject) -> None:
    forces, stroke, let_off = data.draw(_bells(canberra_slice.shape[1]))
    _random_start(canberra_slice, forces, stroke, 0.03 * let_off, 200)


def _finger_phase(action: Action, state: np.ndarray, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """One kernel call of ``n_steps`` against the reference; returns the reference's state and
    its player force (N) at every step."""
    force = np.empty((n_steps, action.n_bells))
    for k in range(n_steps):
        state = step_numpy(action.params, state, action.inputs, action.dt_s, k * action.dt_s)
        force[k] = state[L.S_PLAYER_FORCE]
    action.step_into(n_steps)
    _assert_same_state(action.state, state, f"after a call of {n_steps} steps")
    return state, force


@pytest.mark.nojit_ok
def test_virtual_finger(canberra_slice: np.ndarray) -> None:
    """A finger sweeps each baton down; bell 55's adds to a commanded force. Bell 1's heavy
    action keeps it pushing all the way; the light batons of bells 28 and 55, flung by its start
    and falling by their own weight (more than their felt friction), run ahead of it and it
    stops pushing. Then bell 28's finger lifts faster than the baton can return, so its force is
    clipped at zero."""
    action = _at_detente(canberra_slice)
    action.press(0.0)
    for b in range(action.n_bells):
        action.follow(b, 0.0, 0.3, 2.0e4, 400.0)
    action.inputs[L.U_FORCE, 2] = 3.0
    state, down = _finger_phase(action, action.state.copy(), 1000)
    assert (down[1:100] > 0.0).all()
    assert (down[1:, 0] > 0.0).all()
    assert (down[-1, 1:] == 0.0).all()  # ahead of the finger, which cannot pull it back

    assert (down[1:, 2] > 3.0).any()

    tip_m = action.observe()[L.O_TIP_POSITION].copy()
    assert (tip_m > 0.0).all()
    for b, speed in ((0, 0.3), (1, -3.0), (2, 0.3)):  # each finger picks up where it is
        action.follow(b, float(tip_m[b]), speed, 2.0e4, 400.0)
    action.inputs[L.U_FORCE, 2] = 3.0
    _state, up = _finger_phase(action, state, 1000)
    assert (up[:, 1] == 0.0).any(), "the lifted finger should lose touch with the baton"
    assert (up[:, 0] > 0.0).all()


@pytest.mark.nojit_ok
def test_strike_and_rebound(canberra_slice: np.ndarray) -> None:
    """The clapper flying at 1.5 m/s in let-off (baton cable slack) meets the bell and rebounds:
    the stiff bronze contact and the cable snapping taut again, step for step."""
    action = Action(canberra_slice)
    p = action.params
    rho = p[L.P_CRANK_CLAPPER_ARM] / p[L.P_CLAPPER_CABLE_ARM]
    full = p[L.P_BATON_FULL_STROKE]
    for b in range(action.n_bells):
        action.place(b, float(0.98 * p[L.P_CLAPPER_BELL, b] / rho[b]), float(full[b]))
    action.state[L.S_CRANK_RATE] = 1.5 / (p[L.P_CLAPPER_BALL_ARM] * rho)
    action.press(0.0)
    state = action.state.copy()
    strikes = []
    for _ in range(10):
        strikes += action.advance(100 * action.dt_s)
        state = run_reference(p, state, action.inputs, action.dt_s, 100)
        _assert_same_state(action.state, state, "during the strike")
    assert sorted({s.index for s in strikes}) == [0, 1, 2]


@pytest.mark.nojit_ok
def test_rhs_matches_the_step_without_friction(canberra_slice: np.ndarray) -> None:
    """With no felt friction the ODE's derivative is the step's: rates change by ``acc · dt``
    and angles by the new rates (``rhs`` and ``step_numpy`` share no friction code)."""
    p = np.array(canberra_slice)
    p[[L.P_FRICTION_BREAKAWAY, L.P_FRICTION_GROWTH]] = 0.0
    state = np.zeros((L.N_STATE, p.shape[1]))
    state[L.S_CRANK_ANGLE] = [0.3, 0.42, 0.47]  # cable taut; slack; ball on the bell
    state[L.S_CRANK_RATE] = [1.0, -2.0, 5.0]
    state[L.S_BATON_ANGLE] = [0.2, 0.1, 0.21]
    state[L.S_BATON_RATE] = [-0.5, 0.3, 0.0]
    inputs = np.zeros((L.N_INPUTS, p.shape[1]))
    inputs[L.U_FORCE] = [10.0, 0.0, 2.0]
    dt = 1e-5
    new = step_numpy(p, state, inputs, dt, 0.0)
    n = p.shape[1]
    y = state[[L.S_CRANK_ANGLE, L.S_CRANK_RATE, L.S_BATON_ANGLE, L.S_BATON_RATE]].ravel()
    dy = rhs(0.0, y, p, inputs)
    np.testing.assert_allclose(
        dy[n : 2 * n], (new[L.S_CRANK_RATE] - state[L.S_CRANK_RATE]) / dt, rtol=1e-8
    )
    np.testing.assert_allclose(
        dy[3 * n :], (new[L.S_BATON_RATE] - state[L.S_BATON_RATE]) / dt, rtol=1e-8
    )
    np.testing.assert_allclose(dy[:n], state[L.S_CRANK_RATE])
    np.testing.assert_allclose(
        new[L.S_CRANK_ANGLE], state[L.S_CRANK_ANGLE] + new[L.S_CRANK_RATE] * dt
    )
    np.testing.assert_array_equal(new[L.S_FRICTION_FORCE], 0.0)


@pytest.mark.nojit_ok
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_observe_and_static_kernels_match_the_reference(
    canberra_slice: np.ndarray, data: st.DataObject
) -> None:
    """``observe``, ``static_torques``, ``clapper_torque`` and ``friction_limit`` against the
    reference's forces, over states that reach every contact (felt, bell, damper)."""
    from dynamics import _kernels as K
    from dynamics.reference import forces

    p = canberra_slice
    n = p.shape[1]
    full = p[L.P_BATON_FULL_STROKE]
    frac = np.array(data.draw(st.lists(st.floats(-0.05, 1.1), min_size=n, max_size=n)))
    th3 = frac * full
    # keep off the cable's exact natural length: there its damped pull jumps (a re-tension
    # impact), and one rounding decides the side
    crank_gap = np.array(
        data.draw(
            st.lists(
                st.one_of(st.floats(-0.02, -1e-6), st.floats(1e-6, 0.05)), min_size=n, max_size=n
            )
        )
    )
    th2 = th3 * p[L.P_BATON_CABLE_ARM] / p[L.P_CRANK_BATON_ARM] + crank_gap
    w2 = np.array(data.draw(st.lists(st.floats(-3.0, 3.0), min_size=n, max_size=n)))
    w3 = np.array(data.draw(st.lists(st.floats(-3.0, 3.0), min_size=n, max_size=n)))
    action = Action(p)
    action.state[L.S_CRANK_ANGLE] = th2
    action.state[L.S_CRANK_RATE] = w2
    action.state[L.S_BATON_ANGLE] = th3
    action.state[L.S_BATON_RATE] = w3
    o = action.observe()
    ref = forces(p, th2, w2, th3, w3, np.zeros(n))
    for row, name in (
        (L.O_BATON_CABLE_TENSION, "tension"),
        (L.O_CLAPPER_CABLE_TENSION, "clapper_tension"),
        (L.O_BELL_FORCE, "f_bell"),
        (L.O_DAMPER_FORCE, "f_damper"),
        (L.O_UPPER_FELT_FORCE, "f_upper"),
        (L.O_LOWER_FELT_FORCE, "f_lower"),
    ):
        np.testing.assert_allclose(o[row], ref[name], rtol=1e-9, atol=1e-9, err_msg=name)
    rest = forces(p, th2, 0 * w2, th3, 0 * w3, np.zeros(n))
    rho = p[L.P_CRANK_CLAPPER_ARM] / p[L.P_CLAPPER_CABLE_ARM]
    inertia = p[L.P_CRANK_INERTIA] + rho * rho * p[L.P_CLAPPER_INERTIA]
    for b in range(n):
        net, tip_force, tension = K.static_torques(p, b, th2[b], th3[b])
        assert net == pytest.approx(rest["acc2"][b] * inertia[b], rel=1e-9, abs=1e-9)
        assert tip_force == pytest.approx(
            -rest["torque3"][b] / p[L.P_BATON_TIP_ARM, b], rel=1e-9, abs=1e-9
        )
        assert tension == pytest.approx(rest["tension"][b], rel=1e-9, abs=1e-9)
        assert K.friction_limit(p, b, th3[b]) == pytest.approx(
            rest["friction_limit"][b] / p[L.P_BATON_TIP_ARM, b], rel=1e-12
        )
        no_contact = p[L.P_CLAPPER_DAMPER, b] < rho[b] * th2[b] < p[L.P_CLAPPER_BELL, b]
        if no_contact:
            assert K.clapper_torque(p, b, rho[b] * th2[b], True) == pytest.approx(
                rest["tau1"][b], rel=1e-9, abs=1e-9
            )
