"""The same model in plain NumPy: the reference the jitted kernels are tested against.

Written from the equations of ``dynamics._kernels`` (MODEL.md §2), not by calling them, and
vectorised over bells: every quantity is a row of ``n_bells`` values and each branch of the
kernel is an ``np.where``. Crank and clapper move as one body (the clapper cable is always taut,
``th1 = rho * th2``, ``rho = l2C / l1``, inertia ``J = I2 + rho² I1`` about the crank corner);
the baton is a second body joined to it by the unilateral baton cable::

    J  th2'' = tau2 + rho tau1 + T l2B
    I3 th3'' = tau3 + Fp L - T l3 + tau_f

Two entry points:

- ``step_numpy``: one semi-implicit Euler step of ``dt`` s for every bell, with the kernel's
  implicit Coulomb friction (the torque that would stop the baton within the step, clipped to
  the friction limit). No strike detector.
- ``rhs``: the continuous-time derivative for an ODE solver such as ``scipy.integrate.
  solve_ivp``. A continuous ODE cannot use the implicit-step friction (it depends on ``dt``),
  so the felt friction is regularised as ``-limit * tanh(v_tip / FRICTION_SPEED_M_S)``.

Gravity uses ``np.sin``/``np.cos``; the kernel's polynomials agree to about 1e-12.
"""

from __future__ import annotations

import numpy as np

from . import layout as L

G = L.GRAVITY_M_S2

FRICTION_SPEED_M_S = 1e-3
"""Tip speed (m/s) over which ``rhs`` ramps the regularised felt friction up to its limit."""


def _hunt_crossley(
    k: np.ndarray, n: np.ndarray, a: np.ndarray, depth: np.ndarray, rate: np.ndarray
) -> np.ndarray:
    """Contact force (N), ``k d^n (1 + a d')`` while ``d > 0``, never pulling."""
    d = np.maximum(depth, 0.0)  # a negative base with n = 1.5 would give nan
    f = k * d**n * (1.0 + a * rate)
    return np.where(depth > 0.0, np.maximum(f, 0.0), 0.0)


def _player_force(
    inputs: np.ndarray, t_rel: float, tip_m: np.ndarray, tip_rate: np.ndarray
) -> np.ndarray:
    """Force (N, down +) at the tip: the commanded force plus the virtual finger, which tracks
    ``target + speed * t_rel`` (m) and can push but never pull."""
    force = inputs[L.U_FORCE]
    k = inputs[L.U_FINGER_STIFFNESS]
    speed = inputs[L.U_FINGER_SPEED]
    target = inputs[L.U_FINGER_TARGET] + speed * t_rel
    with_finger = force + k * (target - tip_m) + inputs[L.U_FINGER_DAMPING] * (speed - tip_rate)
    force_n: np.ndarray = np.where(k > 0.0, np.maximum(with_finger, 0.0), force)
    return force_n


def _torques(
    p: np.ndarray, th2: np.ndarray, w2: np.ndarray, th3: np.ndarray, w3: np.ndarray, fp: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(acc2, torque3, friction_limit)``: the crank+clapper's angular acceleration (rad/s²),
    the baton's torque (N·m) without friction, and the friction limit as a torque (N·m)."""
    f = forces(p, th2, w2, th3, w3, fp)
    return f["acc2"], f["torque3"], f["friction_limit"]


def forces(
    p: np.ndarray, th2: np.ndarray, w2: np.ndarray, th3: np.ndarray, w3: np.ndarray, fp: np.ndarray
) -> dict[str, np.ndarray]:
    """Every torque (N·m) and force (N) at one instant, by name: ``tau1`` (on the clapper),
    ``tension`` (baton cable), ``clapper_tension``, ``f_bell``, ``f_damper``, ``f_upper``,
    ``f_lower``, ``acc2`` (rad/s²), ``torque3`` (baton, without friction), ``friction_limit``."""
    rho = p[L.P_CRANK_CLAPPER_ARM] / p[L.P_CLAPPER_CABLE_ARM]
    inertia = p[L.P_CRANK_INERTIA] + rho * rho * p[L.P_CLAPPER_INERTIA]
    l1 = p[L.P_CLAPPER_CABLE_ARM]
    rb = p[L.P_CLAPPER_BALL_ARM]
    tip = p[L.P_BATON_TIP_ARM]
    l3 = p[L.P_BATON_CABLE_ARM]
    l2b = p[L.P_CRANK_BATON_ARM]
    th1 = rho * th2
    w1 = rho * w2

    # clapper: gravity back toward vertical, spring along the cable (clipped at zero force),
    # bell wall and rubber damper
    tau1 = -p[L.P_CLAPPER_MOMENT] * G * np.sin(p[L.P_CLAPPER_REST] + th1)
    sense = p[L.P_SPRING_SENSE]
    spring = p[L.P_SPRING_PRELOAD] - sense * p[L.P_SPRING_STIFFNESS] * (l1 * th1)
    tau1 = tau1 + sense * np.maximum(spring, 0.0) * l1
    f_bell = _hunt_crossley(
        p[L.P_BELL_K], p[L.P_BELL_N], p[L.P_BELL_A], rb * (th1 - p[L.P_CLAPPER_BELL]), rb * w1
    )
    f_damper = _hunt_crossley(
        p[L.P_DAMPER_K],
        p[L.P_DAMPER_N],
        p[L.P_DAMPER_A],
        l1 * (p[L.P_CLAPPER_DAMPER] - th1),
        -l1 * w1,
    )
    tau1 = tau1 + f_damper * l1 - f_bell * rb

    tau2 = -p[L.P_CRANK_MOMENT] * G * np.sin(p[L.P_CRANK_REST] + th2)

    # baton: its weight helps the player; viscous loss and the two felt beams at the tip
    tau3 = p[L.P_BATON_MOMENT] * G * np.cos(p[L.P_BATON_TILT] - th3)
    tau3 = tau3 - p[L.P_VISCOUS] * tip * tip * w3
    f_upper = _hunt_crossley(
        p[L.P_UPPER_FELT_K], p[L.P_UPPER_FELT_N], p[L.P_UPPER_FELT_A], -tip * th3, -tip * w3
    )
    f_lower = _hunt_crossley(
        p[L.P_LOWER_FELT_K],
        p[L.P_LOWER_FELT_N],
        p[L.P_LOWER_FELT_A],
        tip * (th3 - p[L.P_BATON_FULL_STROKE]),
        tip * w3,
    )
    tau3 = tau3 + (f_upper - f_lower) * tip

    # baton cable: pulls only, and only while stretched
    stretch = l3 * th3 - l2b * th2
    stretch_rate = l3 * w3 - l2b * w2
    pull = p[L.P_CABLE_STIFFNESS] * stretch + p[L.P_CABLE_DAMPING] * stretch_rate
    tension = np.where(stretch > 0.0, np.maximum(pull, 0.0), 0.0)

    acc2 = (tau2 + rho * tau1 + tension * l2b) / inertia
    torque3 = tau3 + fp * tip - tension * l3
    limit = (p[L.P_FRICTION_BREAKAWAY] + p[L.P_FRICTION_GROWTH] * np.maximum(th3, 0.0)) * tip
    clapper_tension = (p[L.P_CLAPPER_INERTIA] * rho * acc2 - tau1) / l1
    return {
        "tau1": tau1,
        "tension": tension,
        "clapper_tension": clapper_tension,
        "f_bell": f_bell,
        "f_damper": f_damper,
        "f_upper": f_upper,
        "f_lower": f_lower,
        "acc2": acc2,
        "torque3": torque3,
        "friction_limit": limit,
    }


def step_numpy(
    params: np.ndarray, state: np.ndarray, inputs: np.ndarray, dt: float, t_rel: float
) -> np.ndarray:
    """One semi-implicit Euler step of ``dt`` s for every bell; returns the new state.

    ``params``, ``state`` and ``inputs`` follow ``dynamics.layout``; ``t_rel`` (s) is the time
    since the start of the current ``advance`` call (it moves the virtual finger's target). Only
    the crank and baton angles (rad) and rates (rad/s) and the ``PLAYER_FORCE`` and
    ``FRICTION_FORCE`` rows (N at the tip) change; the strike detector's rows are copied as they
    are. ``state`` is not modified.
    """
    p = params
    th2 = state[L.S_CRANK_ANGLE]
    w2 = state[L.S_CRANK_RATE]
    th3 = state[L.S_BATON_ANGLE]
    w3 = state[L.S_BATON_RATE]
    tip = p[L.P_BATON_TIP_ARM]
    i3 = p[L.P_BATON_INERTIA]

    fp = _player_force(inputs, t_rel, tip * th3, tip * w3)
    acc2, torque3, limit = _torques(p, th2, w2, th3, w3, fp)
    # implicit Coulomb friction: the torque that would stop the baton within this step
    friction = np.clip(-i3 / dt * w3 - torque3, -limit, limit)
    acc3 = (torque3 + friction) / i3

    new = np.array(state, dtype=np.float64, copy=True)
    w2 = w2 + acc2 * dt  # velocities first, then positions with the new velocities
    w3 = w3 + acc3 * dt
    new[L.S_CRANK_RATE] = w2
    new[L.S_BATON_RATE] = w3
    new[L.S_CRANK_ANGLE] = th2 + w2 * dt
    new[L.S_BATON_ANGLE] = th3 + w3 * dt
    new[L.S_PLAYER_FORCE] = fp
    new[L.S_FRICTION_FORCE] = friction / tip
    return new


def rhs(t: float, y: np.ndarray, params: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """``dy/dt`` for ``y = [th2, w2, th3, w3]`` (each ``n_bells`` long, rad and rad/s).

    ``t`` (s) plays the part of ``t_rel`` for the virtual finger. The felt friction is
    ``-limit * tanh(v_tip / FRICTION_SPEED_M_S)`` (N at the tip): an ODE cannot use the
    kernel's implicit-step friction, so a baton "at rest" here creeps slowly instead of sticking.
    """
    n = params.shape[1]
    th2, w2, th3, w3 = y[:n], y[n : 2 * n], y[2 * n : 3 * n], y[3 * n :]
    tip = params[L.P_BATON_TIP_ARM]
    fp = _player_force(inputs, t, tip * th3, tip * w3)
    acc2, torque3, limit = _torques(params, th2, w2, th3, w3, fp)
    friction = -limit * np.tanh(tip * w3 / FRICTION_SPEED_M_S)
    acc3 = (torque3 + friction) / params[L.P_BATON_INERTIA]
    return np.concatenate((w2, acc2, w3, acc3))
