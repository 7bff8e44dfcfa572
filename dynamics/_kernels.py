"""The jitted kernels of the carillon action: private, unchecked, allocation-free.

Equations (MODEL.md §2), per bell, with θ1 the clapper angle, θ2 the crank angle and θ3 the
baton angle (``clapper_angle``, ``crank_angle``, ``baton_angle`` below). The clapper–crank cable
is always taut (``clapper_angle = rho * crank_angle``, ``rho = l2C / l1``, the clapper ratio), so
that crank and clapper are one body of inertia ``J = I2 + rho² I1`` about the crank corner, and
the baton a second body joined to it by the baton cable::

    J  θ2'' = τ2 + rho τ1 + T l2B          (crank + clapper, by virtual work)
    I3 θ3'' = τ3 + Fp L - T l3 + τf         (baton; τf is the felt friction)
    T = max(0, k_c s + c_c s'),  s = l3 θ3 - l2B θ2   (while s > 0; T = 0 while slack)

``τ1`` (``_torque_on_clapper``) holds the clapper's gravity, the spring and the bell and
rubber-damper contacts; ``τ2`` (``_torque_on_crank``) the crank's gravity; ``τ3``
(``_torque_on_baton``) the baton's gravity, viscous loss and both felt beams; ``T``
(``_baton_cable_tension``) the baton cable. Contacts are Hunt–Crossley penalties
``F = k d^n (1 + a d')`` clipped at zero, so a contact never pulls and dissipates
``a``-proportional energy with a restitution that falls as speed rises.

Integrator (``_step``): semi-implicit (symplectic) Euler, rates first then angles, at a fixed
step. It is symplectic for the conservative part, so with friction, damping and contacts switched
off the energy error stays bounded (no drift) instead of growing as with explicit Euler or RK4, it
is stable for ``omega dt < 2`` (the profile check demands far less), and it costs one force
evaluation per step, which is what makes 55 bells at 20 µs affordable in real time. Accuracy at
the real-time step is shown against a 1 µs reference in the tests (strike velocity, contact time).

Felt friction (``_felt_friction``) is Coulomb friction solved implicitly for the baton: the
friction torque is the one that would stop the baton within this step, clipped to the friction
limit. The baton therefore sticks for real (no creep at rest, no chatter), and slides with
``-limit * sign`` otherwise.

Kernels take arrays and scalars, write into preallocated outputs and return status codes; they
never validate (``dynamics.model`` does). The public ones (``advance``, ``observe``,
``static_torques``, ``clapper_torque``, ``friction_limit``) are built from small helpers, one per
part of the action, that Numba inlines (``inline="always"``) so that a step costs what one
hand-written loop body would.
"""

from __future__ import annotations

import math

import numpy as np
from numba import config, njit
from numba.np.unsafe.ndarray import to_fixed_tuple

from . import layout as L
from ._config import JIT

G = L.GRAVITY_M_S2
_N_PARAMS = L.N_PARAMS

# What ``_load`` derives from a bell's parameters: the indices into its second tuple.
_CLAPPER_RATIO = 0  # rho, clapper angle per crank angle (the clapper–crank cable is taut)
_INV_INERTIA = 1  # 1 / J, crank and clapper as one body about the crank corner
_CLAPPER_REST_SIN, _CLAPPER_REST_COS = 2, 3
_CRANK_REST_SIN, _CRANK_REST_COS = 4, 5
_BATON_TILT_SIN, _BATON_TILT_COS = 6, 7

if config.DISABLE_JIT:  # pure-Python runs (coverage of the kernel bodies): a plain tuple

    def to_fixed_tuple(array, length):  # type: ignore[no-untyped-def]
        return tuple(array[:length])


# --- maths ------------------------------------------------------------------------------------


@njit(inline="always", **JIT)
def _hunt_crossley(k: float, n: float, a: float, depth: float, rate: float) -> float:
    """Contact force (N) for a penetration ``depth`` (m) growing at ``rate`` (m/s)."""
    if depth <= 0.0:
        return 0.0
    # the two exponents in use (felt and rubber 1, Hertzian bronze 1.5) avoid the costly pow
    if n == 1.0:
        power = depth
    elif n == 1.5:
        power = depth * math.sqrt(depth)
    else:
        power = depth**n
    force = k * power * (1.0 + a * rate)
    return force if force > 0.0 else 0.0


@njit(inline="always", **JIT)
def _sin_cos(x: float) -> tuple[float, float]:
    """``(sin x, cos x)``; Taylor polynomials for the small angles the action turns through
    (error below 1e-12 for |x| < 0.5 rad), the library call beyond."""
    if abs(x) > 0.5:
        return math.sin(x), math.cos(x)
    x2 = x * x
    # Horner's rule, innermost (highest) term first
    s = 1.0 / 362880 + x2 * (-1.0 / 39916800 + x2 / 6227020800.0)
    s = 1.0 / 120 + x2 * (-1.0 / 5040 + x2 * s)
    s = x * (1.0 + x2 * (-1.0 / 6 + x2 * s))
    c = 1.0 / 40320 + x2 * (-1.0 / 3628800 + x2 * (1.0 / 479001600 - x2 / 87178291200.0))
    c = 1.0 / 24 + x2 * (-1.0 / 720 + x2 * c)
    c = 1.0 + x2 * (-0.5 + x2 * c)
    return s, c


@njit(inline="always", **JIT)
def _semi_implicit_euler(angle, rate, acceleration, dt):  # type: ignore[no-untyped-def]
    """One body's ``(angle, rate)`` after a step: the rate first, then the angle with it."""
    rate += acceleration * dt
    return angle + rate * dt, rate


# --- one bell's parameters and state ----------------------------------------------------------


@njit(inline="always", **JIT)
def _load(P, bell):  # type: ignore[no-untyped-def]
    """Bell ``bell``'s parameters as a tuple (``P_*`` order, kept in registers through the step
    loop), and the quantities derived from them (``_CLAPPER_RATIO``... order)."""
    action = to_fixed_tuple(np.ascontiguousarray(P[:, bell]), _N_PARAMS)
    clapper_ratio = action[L.P_CRANK_CLAPPER_ARM] / action[L.P_CLAPPER_CABLE_ARM]
    inv_inertia = 1.0 / (
        action[L.P_CRANK_INERTIA] + clapper_ratio * clapper_ratio * action[L.P_CLAPPER_INERTIA]
    )
    clapper_rest = action[L.P_CLAPPER_REST]
    crank_rest = action[L.P_CRANK_REST]
    # the baton's weight acts as cos(tilt - angle) = cos(tilt) cos(angle) + sin(tilt) sin(angle)
    baton_tilt = action[L.P_BATON_TILT]
    return action, (
        clapper_ratio,
        inv_inertia,
        math.sin(clapper_rest),
        math.cos(clapper_rest),
        math.sin(crank_rest),
        math.cos(crank_rest),
        math.sin(baton_tilt),
        math.cos(baton_tilt),
    )


@njit(inline="always", **JIT)
def _step_constants(action, dt):  # type: ignore[no-untyped-def]
    """What a step needs, computed once per call: ``(dt, I3 / dt, 1 / I3, 1 / tip arm)``."""
    inertia = action[L.P_BATON_INERTIA]
    return dt, inertia / dt, 1.0 / inertia, 1.0 / action[L.P_BATON_TIP_ARM]


@njit(inline="always", **JIT)
def _nothing_on_baton(U, bell):  # type: ignore[no-untyped-def]
    """Whether no force and no virtual finger act on bell ``bell``'s baton."""
    return U[L.U_FORCE, bell] == 0.0 and U[L.U_FINGER_STIFFNESS, bell] <= 0.0


@njit(inline="always", **JIT)
def _inputs(U, bell):  # type: ignore[no-untyped-def]
    """Bell ``bell``'s input column as a tuple (``U_*`` order), held in registers for the call."""
    return (U[0, bell], U[1, bell], U[2, bell], U[3, bell], U[4, bell])


@njit(inline="always", **JIT)
def _motion(S, bell):  # type: ignore[no-untyped-def]
    """``(crank angle, crank rate, baton angle, baton rate)`` of bell ``bell``."""
    return (
        S[L.S_CRANK_ANGLE, bell],
        S[L.S_CRANK_RATE, bell],
        S[L.S_BATON_ANGLE, bell],
        S[L.S_BATON_RATE, bell],
    )


@njit(inline="always", **JIT)
def _store_motion(  # type: ignore[no-untyped-def]
    S, bell, crank_angle, crank_rate, baton_angle, baton_rate, player_force, friction_force
):
    S[L.S_CRANK_ANGLE, bell] = crank_angle
    S[L.S_CRANK_RATE, bell] = crank_rate
    S[L.S_BATON_ANGLE, bell] = baton_angle
    S[L.S_BATON_RATE, bell] = baton_rate
    S[L.S_PLAYER_FORCE, bell] = player_force
    S[L.S_FRICTION_FORCE, bell] = friction_force


@njit(inline="always", **JIT)
def _contact(S, bell):  # type: ignore[no-untyped-def]
    """The strike detector's memory of the ball on the bell: ``(in contact, onset time, onset
    velocity, onset flags, reported)``."""
    return (
        S[L.S_IN_CONTACT, bell],
        S[L.S_ONSET_TIME, bell],
        S[L.S_ONSET_VELOCITY, bell],
        S[L.S_ONSET_FLAGS, bell],
        S[L.S_REPORTED, bell],
    )


@njit(inline="always", **JIT)
def _store_contact(S, bell, in_contact, onset_time, onset_velocity, onset_flags, reported):  # type: ignore[no-untyped-def]
    S[L.S_IN_CONTACT, bell] = in_contact
    S[L.S_ONSET_TIME, bell] = onset_time
    S[L.S_ONSET_VELOCITY, bell] = onset_velocity
    S[L.S_ONSET_FLAGS, bell] = onset_flags
    S[L.S_REPORTED, bell] = reported


@njit(inline="always", **JIT)
def _wake(S, bell):  # type: ignore[no-untyped-def]
    S[L.S_ASLEEP, bell] = 0.0
    S[L.S_QUIET_TIME, bell] = 0.0


@njit(inline="always", **JIT)
def _store_rest(S, bell, settled, calm_time, quiet_time, untouched):  # type: ignore[no-untyped-def]
    """Keep the settling and sleep timers; an untouched bell, settled and still for
    ``SLEEP_AFTER_S``, falls asleep with its rates zeroed."""
    S[L.S_SETTLED, bell] = settled
    S[L.S_CALM_TIME, bell] = calm_time
    S[L.S_QUIET_TIME, bell] = quiet_time if untouched else 0.0
    if untouched and quiet_time >= L.SLEEP_AFTER_S and settled != 0.0:
        S[L.S_ASLEEP, bell] = 1.0
        S[L.S_CRANK_RATE, bell] = 0.0
        S[L.S_BATON_RATE, bell] = 0.0


# --- the clapper ------------------------------------------------------------------------------


@njit(inline="always", **JIT)
def _clapper_gravity(action, derived, clapper_angle):  # type: ignore[no-untyped-def]
    """Torque (N·m) of the clapper's weight at ``clapper_angle``: it pulls the clapper back
    toward vertical as ``sin(rest + clapper_angle)``."""
    s, c = _sin_cos(clapper_angle)
    return (
        -action[L.P_CLAPPER_MOMENT]
        * G
        * (derived[_CLAPPER_REST_SIN] * c + derived[_CLAPPER_REST_COS] * s)
    )


@njit(inline="always", **JIT)
def _spring_force(action, clapper_angle):  # type: ignore[no-untyped-def]
    """Force (N) of the clapper's spring along its cable at ``clapper_angle``; 0 without a
    spring. A forward spring relaxes, a return spring stretches, as the clapper nears the bell."""
    sense = action[L.P_SPRING_SENSE]
    if sense == 0.0:
        return 0.0
    travel = action[L.P_CLAPPER_CABLE_ARM] * clapper_angle  # of the cable point
    force = action[L.P_SPRING_PRELOAD] - sense * action[L.P_SPRING_STIFFNESS] * travel
    return force if force > 0.0 else 0.0


@njit(inline="always", **JIT)
def _clapper_load(action, derived, clapper_angle, with_spring):  # type: ignore[no-untyped-def]
    """Torque (N·m) on the clapper at ``clapper_angle`` from gravity and from its spring along
    the cable (contacts aside)."""
    torque = _clapper_gravity(action, derived, clapper_angle)
    if with_spring:
        spring = _spring_force(action, clapper_angle)
        if spring > 0.0:
            torque += action[L.P_SPRING_SENSE] * spring * action[L.P_CLAPPER_CABLE_ARM]
    return torque


@njit(inline="always", **JIT)
def _bell_contact(action, clapper_angle, clapper_rate):  # type: ignore[no-untyped-def]
    """Force (N) of the bell wall on the ball (bronze), once the clapper passes
    ``CLAPPER_BELL``."""
    ball = action[L.P_CLAPPER_BALL_ARM]
    return _hunt_crossley(
        action[L.P_BELL_K],
        action[L.P_BELL_N],
        action[L.P_BELL_A],
        ball * (clapper_angle - action[L.P_CLAPPER_BELL]),
        ball * clapper_rate,
    )


@njit(inline="always", **JIT)
def _damper_contact(action, clapper_angle, clapper_rate):  # type: ignore[no-untyped-def]
    """Force (N) of the rubber damper on the clapper cable's point, once the clapper swings back
    past ``CLAPPER_DAMPER``."""
    cable = action[L.P_CLAPPER_CABLE_ARM]
    return _hunt_crossley(
        action[L.P_DAMPER_K],
        action[L.P_DAMPER_N],
        action[L.P_DAMPER_A],
        cable * (action[L.P_CLAPPER_DAMPER] - clapper_angle),
        -cable * clapper_rate,
    )


@njit(inline="always", **JIT)
def _torque_on_clapper(action, derived, clapper_angle, clapper_rate):  # type: ignore[no-untyped-def]
    """``(torque N·m, bell force N, damper force N)`` on the clapper: weight, spring, bell and
    damper."""
    torque = _clapper_load(action, derived, clapper_angle, True)
    bell_force = _bell_contact(action, clapper_angle, clapper_rate)
    damper_force = _damper_contact(action, clapper_angle, clapper_rate)
    torque += (
        damper_force * action[L.P_CLAPPER_CABLE_ARM] - bell_force * action[L.P_CLAPPER_BALL_ARM]
    )
    return torque, bell_force, damper_force


@njit(inline="always", **JIT)
def _clapper_cable_tension(action, derived, clapper_torque, crank_acceleration):  # type: ignore[no-untyped-def]
    """Tension (N) the clapper cable carries, from the clapper's own equation of motion
    ``I1 rho θ2'' = τ1 + T_C l1``."""
    return (
        action[L.P_CLAPPER_INERTIA] * derived[_CLAPPER_RATIO] * crank_acceleration - clapper_torque
    ) / action[L.P_CLAPPER_CABLE_ARM]


# --- the crank --------------------------------------------------------------------------------


@njit(inline="always", **JIT)
def _torque_on_crank(action, derived, crank_angle):  # type: ignore[no-untyped-def]
    """Torque (N·m) of the crank's weight at ``crank_angle``."""
    s, c = _sin_cos(crank_angle)
    return (
        -action[L.P_CRANK_MOMENT]
        * G
        * (derived[_CRANK_REST_SIN] * c + derived[_CRANK_REST_COS] * s)
    )


@njit(inline="always", **JIT)
def _crank_net_torque(action, derived, clapper_torque, crank_torque, tension):  # type: ignore[no-untyped-def]
    """Torque (N·m) turning the crank with its clapper (virtual work): the crank's own, the
    clapper's through the clapper ratio, and the baton cable's pull."""
    return (
        crank_torque
        + derived[_CLAPPER_RATIO] * clapper_torque
        + tension * action[L.P_CRANK_BATON_ARM]
    )


# --- the baton --------------------------------------------------------------------------------


@njit(inline="always", **JIT)
def _baton_gravity(action, derived, baton_angle):  # type: ignore[no-untyped-def]
    """Torque (N·m) of the baton's weight at ``baton_angle``: it helps the player."""
    s, c = _sin_cos(baton_angle)
    return (
        action[L.P_BATON_MOMENT] * G * (derived[_BATON_TILT_COS] * c + derived[_BATON_TILT_SIN] * s)
    )


@njit(inline="always", **JIT)
def _upper_felt(action, baton_angle, baton_rate):  # type: ignore[no-untyped-def]
    """Force (N) of the détente felt beam on the tip, holding the baton up."""
    tip = action[L.P_BATON_TIP_ARM]
    return _hunt_crossley(
        action[L.P_UPPER_FELT_K],
        action[L.P_UPPER_FELT_N],
        action[L.P_UPPER_FELT_A],
        -tip * baton_angle,
        -tip * baton_rate,
    )


@njit(inline="always", **JIT)
def _lower_felt(action, baton_angle, baton_rate):  # type: ignore[no-untyped-def]
    """Force (N) of the full-stroke felt beam on the tip, past ``BATON_FULL_STROKE``."""
    tip = action[L.P_BATON_TIP_ARM]
    return _hunt_crossley(
        action[L.P_LOWER_FELT_K],
        action[L.P_LOWER_FELT_N],
        action[L.P_LOWER_FELT_A],
        tip * (baton_angle - action[L.P_BATON_FULL_STROKE]),
        tip * baton_rate,
    )


@njit(inline="always", **JIT)
def _torque_on_baton(action, derived, baton_angle, baton_rate):  # type: ignore[no-untyped-def]
    """``(torque N·m, upper felt force N, lower felt force N)`` on the baton: weight, viscous
    loss and both felt beams (the player, the cable and the friction aside)."""
    tip = action[L.P_BATON_TIP_ARM]
    torque = _baton_gravity(action, derived, baton_angle)
    torque -= action[L.P_VISCOUS] * tip * tip * baton_rate
    upper_felt = _upper_felt(action, baton_angle, baton_rate)
    lower_felt = _lower_felt(action, baton_angle, baton_rate)
    torque += (upper_felt - lower_felt) * tip
    return torque, upper_felt, lower_felt


@njit(inline="always", **JIT)
def _baton_net_torque(action, baton_torque, player_force, tension):  # type: ignore[no-untyped-def]
    """Torque (N·m) on the baton with the player's force at the tip and the cable's pull, before
    friction."""
    return (
        baton_torque
        + player_force * action[L.P_BATON_TIP_ARM]
        - tension * action[L.P_BATON_CABLE_ARM]
    )


@njit(inline="always", **JIT)
def _friction_limit(action, baton_angle):  # type: ignore[no-untyped-def]
    """Largest felt friction force (N at the tip) at ``baton_angle`` (rad): the flexure presses
    the guide rod harder as the baton goes down."""
    grow = baton_angle if baton_angle > 0.0 else 0.0
    return action[L.P_FRICTION_BREAKAWAY] + action[L.P_FRICTION_GROWTH] * grow


@njit(inline="always", **JIT)
def _felt_friction(action, baton_angle, baton_rate, net_torque, inertia_per_step):  # type: ignore[no-untyped-def]
    """Friction torque (N·m) of the felt on the baton: the torque that would stop the baton in
    this step (``inertia_per_step = I3 / dt``), clipped to the friction limit."""
    stop = -inertia_per_step * baton_rate - net_torque
    limit = _friction_limit(action, baton_angle) * action[L.P_BATON_TIP_ARM]
    if stop > limit:
        stop = limit
    elif stop < -limit:
        stop = -limit
    return stop


@njit(inline="always", **JIT)
def _player_force(inputs, t_rel, tip_position, tip_velocity):  # type: ignore[no-untyped-def]
    """Force (N) at the tip: the commanded force plus the virtual finger, if engaged.

    ``inputs`` is the bell's input column as a tuple (``U_*`` order)."""
    force = inputs[L.U_FORCE]
    stiffness = inputs[L.U_FINGER_STIFFNESS]
    if stiffness > 0.0:
        speed = inputs[L.U_FINGER_SPEED]
        target = inputs[L.U_FINGER_TARGET] + speed * t_rel
        force += stiffness * (target - tip_position) + inputs[L.U_FINGER_DAMPING] * (
            speed - tip_velocity
        )
        if force < 0.0:  # a finger pushes; it cannot pull the baton up
            force = 0.0
    return force


# --- the baton cable --------------------------------------------------------------------------


@njit(inline="always", **JIT)
def _baton_cable_tension(action, crank_angle, crank_rate, baton_angle, baton_rate):  # type: ignore[no-untyped-def]
    """Tension (N) of the baton cable: a stiff, damped spring while stretched, 0 while slack;
    it only pulls."""
    stretch = action[L.P_BATON_CABLE_ARM] * baton_angle - action[L.P_CRANK_BATON_ARM] * crank_angle
    tension = 0.0
    if stretch > 0.0:
        stretch_rate = (
            action[L.P_BATON_CABLE_ARM] * baton_rate - action[L.P_CRANK_BATON_ARM] * crank_rate
        )
        tension = action[L.P_CABLE_STIFFNESS] * stretch + action[L.P_CABLE_DAMPING] * stretch_rate
        if tension < 0.0:
            tension = 0.0
    return tension


# --- the whole action -------------------------------------------------------------------------


@njit(inline="always", **JIT)
def _torques(action, derived, crank_angle, crank_rate, baton_angle, baton_rate):  # type: ignore[no-untyped-def]
    """Torques on the three bodies and the forces that make them, at one instant.

    ``action, derived`` come from ``_load``. Returns ``(clapper torque, crank torque, baton
    torque, baton cable tension, bell force, damper force, upper felt force, lower felt
    force)``: torques in N·m about each pivot, without the player's force and friction; forces
    in N.
    """
    clapper_ratio = derived[_CLAPPER_RATIO]
    clapper_torque, bell_force, damper_force = _torque_on_clapper(
        action, derived, clapper_ratio * crank_angle, clapper_ratio * crank_rate
    )
    crank_torque = _torque_on_crank(action, derived, crank_angle)
    baton_torque, upper_felt, lower_felt = _torque_on_baton(
        action, derived, baton_angle, baton_rate
    )
    tension = _baton_cable_tension(action, crank_angle, crank_rate, baton_angle, baton_rate)
    return (
        clapper_torque,
        crank_torque,
        baton_torque,
        tension,
        bell_force,
        damper_force,
        upper_felt,
        lower_felt,
    )


@njit(inline="always", **JIT)
def _step(  # type: ignore[no-untyped-def]
    action, derived, constants, inputs, t_rel, crank_angle, crank_rate, baton_angle, baton_rate
):
    """One fixed step of one bell, ``t_rel`` s into the call. Returns ``(crank angle, crank
    rate, baton angle, baton rate, player force N, friction force N)``, the forces at the tip
    during the step; ``constants`` come from ``_step_constants``."""
    dt, inertia_per_step, inv_baton_inertia, inv_tip_arm = constants
    clapper_torque, crank_torque, baton_torque, tension, _bell, _damper, _upper, _lower = _torques(
        action, derived, crank_angle, crank_rate, baton_angle, baton_rate
    )
    tip = action[L.P_BATON_TIP_ARM]
    player_force = _player_force(inputs, t_rel, tip * baton_angle, tip * baton_rate)
    crank_acceleration = (
        _crank_net_torque(action, derived, clapper_torque, crank_torque, tension)
        * derived[_INV_INERTIA]
    )
    baton_net = _baton_net_torque(action, baton_torque, player_force, tension)
    friction = _felt_friction(action, baton_angle, baton_rate, baton_net, inertia_per_step)
    baton_acceleration = (baton_net + friction) * inv_baton_inertia
    crank_angle, crank_rate = _semi_implicit_euler(crank_angle, crank_rate, crank_acceleration, dt)
    baton_angle, baton_rate = _semi_implicit_euler(baton_angle, baton_rate, baton_acceleration, dt)
    return crank_angle, crank_rate, baton_angle, baton_rate, player_force, friction * inv_tip_arm


# --- the strike detector and the timers -------------------------------------------------------


@njit(inline="always", **JIT)
def _ball_on_bell(action, derived, crank_angle):  # type: ignore[no-untyped-def]
    """Whether the ball is against the bell wall at ``crank_angle``."""
    clapper_angle = derived[_CLAPPER_RATIO] * crank_angle
    return action[L.P_CLAPPER_BALL_ARM] * (clapper_angle - action[L.P_CLAPPER_BELL]) > 0.0


@njit(inline="always", **JIT)
def _strike_onset(action, derived, crank_angle, crank_rate, time, dt, settled):  # type: ignore[no-untyped-def]
    """``(onset time s, impact velocity m/s, flags)`` of a contact found at the end of the step
    ending at ``time``: the ball crossed the wall during the step, moving at the step's rate."""
    clapper_ratio = derived[_CLAPPER_RATIO]
    crank_at_wall = action[L.P_CLAPPER_BELL] / clapper_ratio
    crossed = (crank_at_wall - (crank_angle - crank_rate * dt)) / (crank_rate * dt)
    onset_time = time - dt + crossed * dt
    impact_velocity = action[L.P_CLAPPER_BALL_ARM] * clapper_ratio * crank_rate
    flags = 0.0 if settled != 0.0 else float(L.FLAG_STILL_MOVING)
    return onset_time, impact_velocity, flags


@njit(inline="always", **JIT)
def _report_strike(  # type: ignore[no-untyped-def]
    events_i, events_f, n_events, kind, bell, flags, resting, onset_time, impact_velocity, time
):
    """Write the call's event number ``n_events``, a strike's impact or its end (``kind``);
    ``False`` when the buffers are full."""
    if n_events >= events_i.shape[0]:
        return False
    if resting:
        flags += float(L.FLAG_RESTING)
    events_i[n_events, L.EV_BELL] = bell
    events_i[n_events, L.EV_FLAGS] = int(flags)
    events_i[n_events, L.EV_KIND] = kind
    events_f[n_events, L.EV_TIME] = onset_time
    events_f[n_events, L.EV_VELOCITY] = impact_velocity
    events_f[n_events, L.EV_DURATION] = time - onset_time
    return True


@njit(inline="always", **JIT)
def _quiet_time(action, derived, crank_rate, baton_rate, in_contact, quiet_time, dt):  # type: ignore[no-untyped-def]
    """Time (s) the tip and the ball have been almost still with the ball off the bell: the
    sleep timer of an untouched bell."""
    if (
        abs(action[L.P_BATON_TIP_ARM] * baton_rate) < L.SLEEP_SPEED_M_S
        and abs(action[L.P_CLAPPER_BALL_ARM] * derived[_CLAPPER_RATIO] * crank_rate)
        < L.SLEEP_SPEED_M_S
        and in_contact == 0.0
    ):
        return quiet_time + dt
    return 0.0


@njit(inline="always", **JIT)
def _settling(action, baton_angle, baton_rate, in_contact, settled, calm_time, dt):  # type: ignore[no-untyped-def]
    """``(settled, calm time s)``: whether the baton has come to rest at détente since the last
    strike (``SETTLE_HOLD_S`` within the band, the ball off the bell), and for how long it has
    stayed in the band so far."""
    if settled != 0.0:
        return settled, calm_time
    tip = action[L.P_BATON_TIP_ARM]
    if abs(tip * baton_angle) < L.SETTLE_BAND_M and abs(tip * baton_rate) < L.SETTLE_SPEED_M_S:
        calm_time += dt
        if calm_time >= L.SETTLE_HOLD_S and in_contact == 0.0:
            settled = 1.0
    else:
        calm_time = 0.0
    return settled, calm_time


# --- public kernels ---------------------------------------------------------------------------


@njit(**JIT)
def advance(P, S, U, n_steps, dt, t0, events_i, events_f):  # type: ignore[no-untyped-def]
    """Integrate every bell for ``n_steps`` steps of ``dt`` s from engine time ``t0`` s.

    Writes strike events into ``events_i``/``events_f`` (unordered across bells) and returns
    ``(status, n_events)``. A strike's impact is reported the step the ball meets the bell; its
    end when the ball leaves the bell, or, for a clapper that stays on the bell longer than
    ``RESTING_AFTER``, at that moment with ``FLAG_RESTING``.
    """
    n_events = 0
    status = L.OK
    for bell in range(P.shape[1]):
        untouched = _nothing_on_baton(U, bell)
        if S[L.S_ASLEEP, bell] != 0.0:
            if untouched:
                continue  # at rest on its felt, nothing pushing: nothing to integrate
            _wake(S, bell)
        action, derived = _load(P, bell)
        constants = _step_constants(action, dt)
        inputs = _inputs(U, bell)
        crank_angle, crank_rate, baton_angle, baton_rate = _motion(S, bell)
        in_contact, onset_time, onset_velocity, onset_flags, reported = _contact(S, bell)
        settled = S[L.S_SETTLED, bell]
        calm_time = S[L.S_CALM_TIME, bell]
        quiet_time = S[L.S_QUIET_TIME, bell]
        player_force = 0.0
        friction_force = 0.0
        for k in range(n_steps):
            crank_angle, crank_rate, baton_angle, baton_rate, player_force, friction_force = _step(
                action,
                derived,
                constants,
                inputs,
                k * dt,
                crank_angle,
                crank_rate,
                baton_angle,
                baton_rate,
            )
            touching = _ball_on_bell(action, derived, crank_angle)
            if touching and in_contact == 0.0:  # a strike begins: its impact, reported now
                onset_time, onset_velocity, onset_flags = _strike_onset(
                    action, derived, crank_angle, crank_rate, t0 + (k + 1) * dt, dt, settled
                )
                if not _report_strike(
                    events_i,
                    events_f,
                    n_events,
                    L.KIND_IMPACT,
                    bell,
                    onset_flags,
                    False,
                    onset_time,
                    onset_velocity,
                    onset_time,
                ):
                    status = L.EVENT_OVERFLOW
                n_events += 1
                in_contact = 1.0
                reported = 0.0
                settled = 0.0
                calm_time = 0.0
            elif in_contact != 0.0:  # reported when the ball leaves, or once resting
                time = t0 + (k + 1) * dt
                if reported == 0.0 and (
                    not touching or time - onset_time >= action[L.P_RESTING_AFTER]
                ):
                    if not _report_strike(
                        events_i,
                        events_f,
                        n_events,
                        L.KIND_END,
                        bell,
                        onset_flags,
                        touching,
                        onset_time,
                        onset_velocity,
                        time,
                    ):
                        status = L.EVENT_OVERFLOW
                    n_events += 1
                    reported = 1.0
                if not touching:
                    in_contact = 0.0
            if untouched:
                quiet_time = _quiet_time(
                    action, derived, crank_rate, baton_rate, in_contact, quiet_time, dt
                )
            settled, calm_time = _settling(
                action, baton_angle, baton_rate, in_contact, settled, calm_time, dt
            )
        _store_motion(
            S, bell, crank_angle, crank_rate, baton_angle, baton_rate, player_force, friction_force
        )
        _store_contact(S, bell, in_contact, onset_time, onset_velocity, onset_flags, reported)
        _store_rest(S, bell, settled, calm_time, quiet_time, untouched)
    return status, n_events


@njit(**JIT)
def observe(P, S, out):  # type: ignore[no-untyped-def]
    """Fill ``out[O_*, bell]`` with the observable quantities of the current state."""
    for bell in range(P.shape[1]):
        crank_angle, crank_rate, baton_angle, baton_rate = _motion(S, bell)
        action, derived = _load(P, bell)
        clapper_ratio = derived[_CLAPPER_RATIO]
        (
            clapper_torque,
            crank_torque,
            _baton_torque,
            tension,
            bell_force,
            damper_force,
            upper_felt,
            lower_felt,
        ) = _torques(action, derived, crank_angle, crank_rate, baton_angle, baton_rate)
        crank_acceleration = (
            _crank_net_torque(action, derived, clapper_torque, crank_torque, tension)
            * derived[_INV_INERTIA]
        )
        tip = action[L.P_BATON_TIP_ARM]
        out[L.O_CLAPPER_ANGLE, bell] = clapper_ratio * crank_angle
        out[L.O_CLAPPER_RATE, bell] = clapper_ratio * crank_rate
        out[L.O_CRANK_ANGLE, bell] = crank_angle
        out[L.O_CRANK_RATE, bell] = crank_rate
        out[L.O_BATON_ANGLE, bell] = baton_angle
        out[L.O_BATON_RATE, bell] = baton_rate
        out[L.O_TIP_POSITION, bell] = tip * baton_angle
        out[L.O_TIP_VELOCITY, bell] = tip * baton_rate
        out[L.O_BATON_CABLE_TENSION, bell] = tension
        out[L.O_CLAPPER_CABLE_TENSION, bell] = _clapper_cable_tension(
            action, derived, clapper_torque, crank_acceleration
        )
        out[L.O_UPPER_FELT_FORCE, bell] = upper_felt
        out[L.O_LOWER_FELT_FORCE, bell] = lower_felt
        out[L.O_BELL_FORCE, bell] = bell_force
        out[L.O_DAMPER_FORCE, bell] = damper_force
        out[L.O_PLAYER_FORCE, bell] = S[L.S_PLAYER_FORCE, bell]
        out[L.O_FRICTION_FORCE, bell] = S[L.S_FRICTION_FORCE, bell]
        resting = S[L.S_IN_CONTACT, bell] != 0.0 and S[L.S_REPORTED, bell] != 0.0
        out[L.O_RESTING, bell] = 1.0 if resting else 0.0


@njit(**JIT)
def static_torques(P, bell, crank_angle, baton_angle):  # type: ignore[no-untyped-def]
    """At rest at ``(crank_angle, baton_angle)``: the crank's net torque (N·m), the tip force
    (N) holding the baton, without friction, and the baton cable's tension (N). Used by the
    equilibrium solver of ``dynamics.analysis``."""
    action, derived = _load(P, bell)
    clapper_torque, crank_torque, baton_torque, tension, _bell, _damper, _upper, _lower = _torques(
        action, derived, crank_angle, 0.0, baton_angle, 0.0
    )
    crank_net = _crank_net_torque(action, derived, clapper_torque, crank_torque, tension)
    tip_force = (tension * action[L.P_BATON_CABLE_ARM] - baton_torque) / action[L.P_BATON_TIP_ARM]
    return crank_net, tip_force, tension


@njit(**JIT)
def clapper_torque(P, bell, clapper_angle, with_spring):  # type: ignore[no-untyped-def]
    """Static torque (N·m) on the clapper of bell ``bell`` at ``clapper_angle`` from gravity
    and, if asked, the spring (no contacts). Negative: it pulls the clapper away from the bell."""
    action, derived = _load(P, bell)
    return _clapper_load(action, derived, clapper_angle, with_spring)


@njit(**JIT)
def friction_limit(P, bell, baton_angle):  # type: ignore[no-untyped-def]
    """Largest felt friction force (N at the tip) of bell ``bell`` at ``baton_angle``."""
    action, _derived = _load(P, bell)
    return _friction_limit(action, baton_angle)


def empty_events(capacity: int = L.EVENT_CAPACITY) -> tuple[np.ndarray, np.ndarray]:
    """Preallocated event buffers for ``advance``."""
    return np.zeros((capacity, 3), dtype=np.int64), np.zeros((capacity, 3), dtype=np.float64)
