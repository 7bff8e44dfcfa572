"""The integrator's energy behaviour and order of accuracy, through ``Action``.

With friction, damping and contacts off the action is conservative; the semi-implicit Euler
step is symplectic, so its energy error stays in a narrow band with no drift, even though the
baton cable goes slack and snaps taut again hundreds of times.
"""

from __future__ import annotations

import numpy as np

from dynamics import analysis
from dynamics import layout as L
from dynamics.model import REALTIME_STEP_S, Action

G = L.GRAVITY_M_S2
LOSSES = (
    L.P_FRICTION_BREAKAWAY,
    L.P_FRICTION_GROWTH,
    L.P_VISCOUS,
    L.P_CABLE_DAMPING,
    L.P_UPPER_FELT_A,
    L.P_LOWER_FELT_A,
    L.P_BELL_A,
    L.P_DAMPER_A,
)
CONTACTS = (L.P_UPPER_FELT_K, L.P_LOWER_FELT_K, L.P_BELL_K, L.P_DAMPER_K)
SAMPLE_STEPS = 50  # 1 ms at the real-time step


def _spring_energy(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Potential (J) of the spring at cable-point travel ``x`` (m): minus the work of its force
    ``sense · max(0, P - sense · k · x)`` from détente, which is constant once the force has
    fallen to zero (a forward spring gone slack, a return spring pushed past its preload)."""
    sense = p[L.P_SPRING_SENSE]
    preload = p[L.P_SPRING_PRELOAD]
    k = p[L.P_SPRING_STIFFNESS]
    assert (preload >= 0.0).all()
    # travel at which the force falls to zero (±inf: never, for k = 0; no spring: any finite)
    rate = sense * k
    never = np.where(sense > 0.0, np.inf, np.where(sense < 0.0, -np.inf, 0.0))
    x0 = np.where(rate != 0.0, preload / np.where(rate != 0.0, rate, 1.0), never)

    def clipped(u: np.ndarray) -> np.ndarray:
        return np.asarray(np.where(sense > 0.0, np.minimum(u, x0), np.maximum(u, x0)))

    def work(u: np.ndarray) -> np.ndarray:  # antiderivative of the unclipped force magnitude
        return np.asarray(preload * u - sense * k * u * u / 2.0)

    return np.asarray(-sense * (work(clipped(x)) - work(clipped(np.zeros_like(x)))))


def mechanical_energy(p: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Kinetic plus potential energy (J) of every bell, consistent with the kernel's torques."""
    th2, w2 = state[L.S_CRANK_ANGLE], state[L.S_CRANK_RATE]
    th3, w3 = state[L.S_BATON_ANGLE], state[L.S_BATON_RATE]
    rho = p[L.P_CRANK_CLAPPER_ARM] / p[L.P_CLAPPER_CABLE_ARM]
    th1 = rho * th2
    inertia = p[L.P_CRANK_INERTIA] + rho * rho * p[L.P_CLAPPER_INERTIA]
    kinetic = 0.5 * inertia * w2**2 + 0.5 * p[L.P_BATON_INERTIA] * w3**2
    # gravity: clapper and crank torques are -M g sin(rest + th), the baton's +M g cos(tilt - th)
    gravity = (
        p[L.P_CLAPPER_MOMENT] * G * (1.0 - np.cos(p[L.P_CLAPPER_REST] + th1))
        + p[L.P_CRANK_MOMENT] * G * (1.0 - np.cos(p[L.P_CRANK_REST] + th2))
        + p[L.P_BATON_MOMENT] * G * np.sin(p[L.P_BATON_TILT] - th3)
    )
    stretch = p[L.P_BATON_CABLE_ARM] * th3 - p[L.P_CRANK_BATON_ARM] * th2
    cable = 0.5 * p[L.P_CABLE_STIFFNESS] * np.maximum(stretch, 0.0) ** 2
    spring = _spring_energy(p, p[L.P_CLAPPER_CABLE_ARM] * th1)
    return np.asarray(kinetic + gravity + cable + spring)


def _lossless(params: np.ndarray) -> np.ndarray:
    p = np.array(params)
    p[list(LOSSES + CONTACTS)] = 0.0
    return p


def _free_swing(p: np.ndarray, seconds: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Release every bell from full stroke, the crank where the baton cable is just taut, no
    player force; sample every millisecond. Returns ``(E0, energy, stretch)``, per sample and
    bell (J, J, m)."""
    action = Action(p, REALTIME_STEP_S)
    full = p[L.P_BATON_FULL_STROKE]
    crank = p[L.P_BATON_CABLE_ARM] * full / p[L.P_CRANK_BATON_ARM]
    for b in range(action.n_bells):
        action.place(b, float(crank[b]), float(full[b]))
    action.press(0.0)
    e0 = mechanical_energy(p, action.state)
    n = round(seconds / (SAMPLE_STEPS * action.dt_s))
    energy = np.empty((n, action.n_bells))
    stretch = np.empty((n, action.n_bells))
    for k in range(n):
        action.step_into(SAMPLE_STEPS)
        s = action.state
        energy[k] = mechanical_energy(p, s)
        stretch[k] = (
            p[L.P_BATON_CABLE_ARM] * s[L.S_BATON_ANGLE]
            - p[L.P_CRANK_BATON_ARM] * s[L.S_CRANK_ANGLE]
        )
    return e0, energy, stretch


def test_energy_is_conserved_without_losses(canberra_params: np.ndarray) -> None:
    p = _lossless(canberra_params)
    e0, energy, stretch = _free_swing(p)
    slack_taut = (np.diff(np.sign(stretch), axis=0) != 0).sum(axis=0)
    assert (slack_taut >= 20).all(), "the cable should go slack and taut again repeatedly"
    scale = np.abs(e0)
    # a moment's error peaks while the cable snaps taut (its stiff mode holds the energy then);
    # the light batons of the top bells, their weight helping, meet it hardest: 2.1e-3
    assert (np.abs(energy - e0) <= 3e-3 * scale).all()
    tenth = energy.shape[0] // 10
    drift = energy[-tenth:].mean(axis=0) - energy[:tenth].mean(axis=0)
    assert (np.abs(drift) <= 2.5e-4 * scale).all(), "energy error should not grow"


def test_damping_loses_energy(canberra_params: np.ndarray) -> None:
    """Viscous loss at the tip and cable damping (as calibrated) drain the same free swing."""
    p = _lossless(canberra_params)
    p[[L.P_VISCOUS, L.P_CABLE_DAMPING]] = canberra_params[[L.P_VISCOUS, L.P_CABLE_DAMPING]]
    assert (p[L.P_VISCOUS] > 0.0).all() and (p[L.P_CABLE_DAMPING] > 0.0).all()
    e0, energy, _ = _free_swing(p)
    assert (energy[-1] < e0 - 2e-3 * np.abs(e0)).all(), "more than the conservation band"
    assert (np.diff(energy, axis=0) <= 1e-6 * np.abs(e0)).all(), "damping never adds energy"


def _pressed_state(params: np.ndarray, dt_s: float, seconds: float) -> np.ndarray:
    action = Action(params, dt_s)
    for b in range(action.n_bells):
        action.place(b, analysis.equilibrium(action.params, b, 0.0).crank_rad, 0.0)
    action.press(40.0)
    action.step_into(round(seconds / dt_s))
    return action.state[[L.S_CRANK_ANGLE, L.S_CRANK_RATE, L.S_BATON_ANGLE, L.S_BATON_RATE]]


def test_first_order_convergence(canberra_params: np.ndarray) -> None:
    """A 40 N press from détente for 20 ms (friction sliding, the damper releasing, before any
    strike): each halving of the step halves the error against a 1 µs run."""
    p = np.ascontiguousarray(canberra_params[:, [0, 3, 27, 54]])
    reference = _pressed_state(p, 1e-6, 0.02)
    errors = np.array(
        [np.abs(_pressed_state(p, dt, 0.02) - reference).max(axis=1) for dt in (4e-5, 2e-5, 1e-5)]
    )  # (step, quantity)
    ratios = errors[:-1] / errors[1:]
    assert ((ratios > 1.7) & (ratios < 2.5)).all(), ratios
