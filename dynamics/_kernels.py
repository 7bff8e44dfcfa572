"""The jitted kernels of the carillon action: private, unchecked, allocation-free.

Equations (MODEL.md §2), per bell, with the clapper–crank cable always taut (clapper angle
``th1 = rho * th2``) so that crank and clapper are one body of inertia ``J = I2 + rho² I1`` about
the crank corner, and the baton a second body joined to it by the baton cable::

    J  th2'' = tau2 + rho tau1 + T l2B          (crank + clapper, by virtual work)
    I3 th3'' = tau3 + Fp L - T l3 + tau_f        (baton; tau_f is the felt friction)
    T = max(0, k_c s + c_c s'),  s = l3 th3 - l2B th2   (while s > 0; T = 0 while slack)

``tau1`` holds the clapper's gravity, the spring and the bell and rubber-damper contacts;
``tau2`` the crank's gravity; ``tau3`` the baton's gravity, viscous loss and both felt beams.
Contacts are Hunt–Crossley penalties ``F = k d^n (1 + a d')`` clipped at zero, so a contact never
pulls and dissipates ``a``-proportional energy with a restitution that falls as speed rises.

Integrator: semi-implicit (symplectic) Euler, velocities first then positions, at a fixed step.
It is symplectic for the conservative part, so with friction, damping and contacts switched off
the energy error stays bounded (no drift) instead of growing as with explicit Euler or RK4, it is
stable for ``omega dt < 2`` (the profile check demands far less), and it costs one force
evaluation per step, which is what makes 55 bells at 20 µs affordable in real time. Accuracy at
the real-time step is shown against a 1 µs reference in the tests (strike velocity, contact time).

Felt friction is Coulomb friction solved implicitly for the baton: the friction torque is the one
that would stop the baton within this step, clipped to the friction limit. The baton therefore
sticks for real (no creep at rest, no chatter), and slides with ``-limit * sign`` otherwise.

Kernels take arrays and scalars, write into preallocated outputs and return status codes; they
never validate (``dynamics.model`` does).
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

if config.DISABLE_JIT:  # pure-Python runs (coverage of the kernel bodies): a plain tuple
    def to_fixed_tuple(array, length):  # type: ignore[no-untyped-def]
        return tuple(array[:length])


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
    f = k * power * (1.0 + a * rate)
    return f if f > 0.0 else 0.0


@njit(inline="always", **JIT)
def _sin_cos(x: float) -> tuple[float, float]:
    """``(sin x, cos x)``; Taylor polynomials for the small angles the action turns through
    (error below 1e-12 for |x| < 0.5 rad), the library call beyond."""
    if abs(x) > 0.5:
        return math.sin(x), math.cos(x)
    x2 = x * x
    s = x * (1.0 + x2 * (-1.0 / 6 + x2 * (1.0 / 120 + x2 * (-1.0 / 5040 + x2 * (
        1.0 / 362880 + x2 * (-1.0 / 39916800 + x2 / 6227020800.0))))))
    c = 1.0 + x2 * (-0.5 + x2 * (1.0 / 24 + x2 * (-1.0 / 720 + x2 * (1.0 / 40320 + x2 * (
        -1.0 / 3628800 + x2 * (1.0 / 479001600 - x2 / 87178291200.0))))))
    return s, c


@njit(inline="always", **JIT)
def _load(P, b):  # type: ignore[no-untyped-def]
    """Bell ``b``'s parameters as a tuple (kept in registers through the step loop) and the
    quantities derived from them: ``(rho, 1/J, sin and cos of the three gravity offsets)``."""
    q = to_fixed_tuple(np.ascontiguousarray(P[:, b]), _N_PARAMS)
    rho = q[L.P_CRANK_CLAPPER_ARM] / q[L.P_CLAPPER_CABLE_ARM]
    inv_j = 1.0 / (q[L.P_CRANK_INERTIA] + rho * rho * q[L.P_CLAPPER_INERTIA])
    s1, c1 = math.sin(q[L.P_CLAPPER_REST]), math.cos(q[L.P_CLAPPER_REST])
    s2, c2 = math.sin(q[L.P_CRANK_REST]), math.cos(q[L.P_CRANK_REST])
    # the baton's weight acts as cos(tilt - th3) = cos(tilt) cos(th3) + sin(tilt) sin(th3)
    s3, c3 = math.sin(q[L.P_BATON_TILT]), math.cos(q[L.P_BATON_TILT])
    return q, (rho, inv_j, s1, c1, s2, c2, s3, c3)


@njit(inline="always", **JIT)
def _clapper_load(q, d, th1, with_spring):  # type: ignore[no-untyped-def]
    """Torque (N·m) on the clapper at ``th1`` from gravity, which pulls it back toward vertical
    as ``sin(rest + th1)``, and from its spring along the cable (contacts aside)."""
    sx, cx = _sin_cos(th1)
    tau = -q[L.P_CLAPPER_MOMENT] * G * (d[2] * cx + d[3] * sx)
    sense = q[L.P_SPRING_SENSE]
    if with_spring and sense != 0.0:
        l1 = q[L.P_CLAPPER_CABLE_ARM]
        fs = q[L.P_SPRING_PRELOAD] - sense * q[L.P_SPRING_STIFFNESS] * (l1 * th1)
        if fs > 0.0:
            tau += sense * fs * l1
    return tau


@njit(inline="always", **JIT)
def _bodies(q, d, th2, w2, th3, w3):  # type: ignore[no-untyped-def]
    """Torques on the three bodies and the forces that make them, at one instant.

    ``q, d`` come from ``_load``. Returns ``(tau1, tau2, tau3, tension, f_bell, f_damper,
    f_upper, f_lower)``: torques in N·m about each pivot, without the player's force and
    friction; forces in N.
    """
    rho = d[0]
    th1 = rho * th2
    w1 = rho * w2
    l1 = q[L.P_CLAPPER_CABLE_ARM]
    rb = q[L.P_CLAPPER_BALL_ARM]
    tip = q[L.P_BATON_TIP_ARM]

    tau1 = _clapper_load(q, d, th1, True)
    f_bell = _hunt_crossley(q[L.P_BELL_K], q[L.P_BELL_N], q[L.P_BELL_A],
                            rb * (th1 - q[L.P_CLAPPER_BELL]), rb * w1)
    f_damper = _hunt_crossley(q[L.P_DAMPER_K], q[L.P_DAMPER_N], q[L.P_DAMPER_A],
                              l1 * (q[L.P_CLAPPER_DAMPER] - th1), -l1 * w1)
    tau1 += f_damper * l1 - f_bell * rb

    # crank
    sx, cx = _sin_cos(th2)
    tau2 = -q[L.P_CRANK_MOMENT] * G * (d[4] * cx + d[5] * sx)

    # baton: its weight helps the player
    sx, cx = _sin_cos(th3)
    tau3 = q[L.P_BATON_MOMENT] * G * (d[7] * cx + d[6] * sx)
    tau3 -= q[L.P_VISCOUS] * tip * tip * w3
    f_upper = _hunt_crossley(q[L.P_UPPER_FELT_K], q[L.P_UPPER_FELT_N], q[L.P_UPPER_FELT_A],
                             -tip * th3, -tip * w3)
    f_lower = _hunt_crossley(q[L.P_LOWER_FELT_K], q[L.P_LOWER_FELT_N], q[L.P_LOWER_FELT_A],
                             tip * (th3 - q[L.P_BATON_FULL_STROKE]), tip * w3)
    tau3 += (f_upper - f_lower) * tip

    # baton cable
    s = q[L.P_BATON_CABLE_ARM] * th3 - q[L.P_CRANK_BATON_ARM] * th2
    tension = 0.0
    if s > 0.0:
        sd = q[L.P_BATON_CABLE_ARM] * w3 - q[L.P_CRANK_BATON_ARM] * w2
        tension = q[L.P_CABLE_STIFFNESS] * s + q[L.P_CABLE_DAMPING] * sd
        if tension < 0.0:
            tension = 0.0
    return tau1, tau2, tau3, tension, f_bell, f_damper, f_upper, f_lower


@njit(inline="always", **JIT)
def _player_force(u, t_rel, x, v):  # type: ignore[no-untyped-def]
    """Force (N) at the tip: the commanded force plus the virtual finger, if engaged.

    ``u`` is the bell's input column as a tuple (``U_*`` order)."""
    f = u[L.U_FORCE]
    k = u[L.U_FINGER_STIFFNESS]
    if k > 0.0:
        speed = u[L.U_FINGER_SPEED]
        target = u[L.U_FINGER_TARGET] + speed * t_rel
        f += k * (target - x) + u[L.U_FINGER_DAMPING] * (speed - v)
        if f < 0.0:  # a finger pushes; it cannot pull the baton up
            f = 0.0
    return f


@njit(inline="always", **JIT)
def _friction_limit(q, th3):  # type: ignore[no-untyped-def]
    """Largest felt friction force (N at the tip) at baton angle ``th3`` (rad)."""
    grow = th3 if th3 > 0.0 else 0.0
    return q[L.P_FRICTION_BREAKAWAY] + q[L.P_FRICTION_GROWTH] * grow


@njit(**JIT)
def advance(P, S, U, n_steps, dt, t0, events_i, events_f):  # type: ignore[no-untyped-def]
    """Integrate every bell for ``n_steps`` steps of ``dt`` s from engine time ``t0`` s.

    Writes strike events into ``events_i``/``events_f`` (unordered across bells) and returns
    ``(status, n_events)``. A strike is reported when the ball leaves the bell, or, for a clapper
    that stays on the bell longer than ``RESTING_AFTER``, at that moment with ``FLAG_RESTING``.
    """
    n_bells = P.shape[1]
    capacity = events_i.shape[0]
    n_events = 0
    status = L.OK
    for b in range(n_bells):
        untouched = U[L.U_FORCE, b] == 0.0 and U[L.U_FINGER_STIFFNESS, b] <= 0.0
        if S[L.S_ASLEEP, b] != 0.0:
            if untouched:
                continue  # at rest on its felt, nothing pushing: nothing to integrate
            S[L.S_ASLEEP, b] = 0.0
            S[L.S_QUIET_TIME, b] = 0.0
        quiet = S[L.S_QUIET_TIME, b]
        th2 = S[L.S_CRANK_ANGLE, b]
        w2 = S[L.S_CRANK_RATE, b]
        th3 = S[L.S_BATON_ANGLE, b]
        w3 = S[L.S_BATON_RATE, b]
        in_contact = S[L.S_IN_CONTACT, b]
        onset_t = S[L.S_ONSET_TIME, b]
        onset_v = S[L.S_ONSET_VELOCITY, b]
        onset_flags = S[L.S_ONSET_FLAGS, b]
        reported = S[L.S_REPORTED, b]
        settled = S[L.S_SETTLED, b]
        calm = S[L.S_CALM_TIME, b]
        fp = 0.0
        ff = 0.0

        q, d = _load(P, b)
        u = (U[0, b], U[1, b], U[2, b], U[3, b], U[4, b])  # held for the call, in registers
        rho = d[0]
        inv_j = d[1]
        i3 = q[L.P_BATON_INERTIA]
        i3_dt = i3 / dt
        inv_i3 = 1.0 / i3
        tip = q[L.P_BATON_TIP_ARM]
        inv_tip = 1.0 / tip
        l3 = q[L.P_BATON_CABLE_ARM]
        l2b = q[L.P_CRANK_BATON_ARM]
        rb = q[L.P_CLAPPER_BALL_ARM]
        th1_bell = q[L.P_CLAPPER_BELL]
        resting_after = q[L.P_RESTING_AFTER]

        for k in range(n_steps):
            t_rel = k * dt
            tau1, tau2, tau3, tension, _fb, _fd, _fu, _fl = _bodies(q, d, th2, w2, th3, w3)
            fp = _player_force(u, t_rel, tip * th3, tip * w3)
            acc2 = (tau2 + rho * tau1 + tension * l2b) * inv_j
            torque3 = tau3 + fp * tip - tension * l3
            # implicit Coulomb friction: the torque that would stop the baton in this step
            stop = -i3_dt * w3 - torque3
            limit = _friction_limit(q, th3) * tip
            if stop > limit:
                stop = limit
            elif stop < -limit:
                stop = -limit
            ff = stop * inv_tip
            acc3 = (torque3 + stop) * inv_i3
            w2 += acc2 * dt
            w3 += acc3 * dt
            th2 += w2 * dt
            th3 += w3 * dt

            # strike detector: the ball against the bell wall
            touching = rb * (rho * th2 - th1_bell) > 0.0
            if touching and in_contact == 0.0:
                t = t0 + (k + 1) * dt
                in_contact = 1.0
                reported = 0.0
                # the ball crossed the wall during this step, moving at this step's rate
                frac = (th1_bell / rho - (th2 - w2 * dt)) / (w2 * dt)
                onset_t = t - dt + frac * dt
                onset_v = rb * rho * w2
                onset_flags = 0.0 if settled != 0.0 else float(L.FLAG_STILL_MOVING)
                settled = 0.0
                calm = 0.0
            elif in_contact != 0.0:
                t = t0 + (k + 1) * dt
                long_contact = t - onset_t >= resting_after
                if (not touching) or (long_contact and reported == 0.0):
                    if reported == 0.0:
                        if n_events < capacity:
                            flags = onset_flags
                            if touching:
                                flags += float(L.FLAG_RESTING)
                            events_i[n_events, L.EV_BELL] = b
                            events_i[n_events, L.EV_FLAGS] = int(flags)
                            events_f[n_events, L.EV_TIME] = onset_t
                            events_f[n_events, L.EV_VELOCITY] = onset_v
                            events_f[n_events, L.EV_DURATION] = t - onset_t
                        else:
                            status = L.EVENT_OVERFLOW
                        n_events += 1
                        reported = 1.0
                    if not touching:
                        in_contact = 0.0
            if untouched:
                if (abs(tip * w3) < L.SLEEP_SPEED_M_S
                        and abs(rb * rho * w2) < L.SLEEP_SPEED_M_S and in_contact == 0.0):
                    quiet += dt
                else:
                    quiet = 0.0
            if settled == 0.0:
                if abs(tip * th3) < L.SETTLE_BAND_M and abs(tip * w3) < L.SETTLE_SPEED_M_S:
                    calm += dt
                    if calm >= L.SETTLE_HOLD_S and in_contact == 0.0:
                        settled = 1.0
                else:
                    calm = 0.0

        S[L.S_CRANK_ANGLE, b] = th2
        S[L.S_CRANK_RATE, b] = w2
        S[L.S_BATON_ANGLE, b] = th3
        S[L.S_BATON_RATE, b] = w3
        S[L.S_PLAYER_FORCE, b] = fp
        S[L.S_FRICTION_FORCE, b] = ff
        S[L.S_IN_CONTACT, b] = in_contact
        S[L.S_ONSET_TIME, b] = onset_t
        S[L.S_ONSET_VELOCITY, b] = onset_v
        S[L.S_ONSET_FLAGS, b] = onset_flags
        S[L.S_REPORTED, b] = reported
        S[L.S_SETTLED, b] = settled
        S[L.S_CALM_TIME, b] = calm
        S[L.S_QUIET_TIME, b] = quiet if untouched else 0.0
        if untouched and quiet >= L.SLEEP_AFTER_S and settled != 0.0:
            S[L.S_ASLEEP, b] = 1.0
            S[L.S_CRANK_RATE, b] = 0.0
            S[L.S_BATON_RATE, b] = 0.0
    return status, n_events


@njit(**JIT)
def observe(P, S, out):  # type: ignore[no-untyped-def]
    """Fill ``out[O_*, bell]`` with the observable quantities of the current state."""
    for b in range(P.shape[1]):
        th2 = S[L.S_CRANK_ANGLE, b]
        w2 = S[L.S_CRANK_RATE, b]
        th3 = S[L.S_BATON_ANGLE, b]
        w3 = S[L.S_BATON_RATE, b]
        q, d = _load(P, b)
        rho = d[0]
        tau1, tau2, _tau3, tension, f_bell, f_damper, f_upper, f_lower = _bodies(
            q, d, th2, w2, th3, w3)
        acc2 = (tau2 + rho * tau1 + tension * q[L.P_CRANK_BATON_ARM]) * d[1]
        tip = q[L.P_BATON_TIP_ARM]
        out[L.O_CLAPPER_ANGLE, b] = rho * th2
        out[L.O_CLAPPER_RATE, b] = rho * w2
        out[L.O_CRANK_ANGLE, b] = th2
        out[L.O_CRANK_RATE, b] = w2
        out[L.O_BATON_ANGLE, b] = th3
        out[L.O_BATON_RATE, b] = w3
        out[L.O_TIP_POSITION, b] = tip * th3
        out[L.O_TIP_VELOCITY, b] = tip * w3
        out[L.O_BATON_CABLE_TENSION, b] = tension
        # the clapper's own equation gives the tension its cable carries
        out[L.O_CLAPPER_CABLE_TENSION, b] = (
            q[L.P_CLAPPER_INERTIA] * rho * acc2 - tau1) / q[L.P_CLAPPER_CABLE_ARM]
        out[L.O_UPPER_FELT_FORCE, b] = f_upper
        out[L.O_LOWER_FELT_FORCE, b] = f_lower
        out[L.O_BELL_FORCE, b] = f_bell
        out[L.O_DAMPER_FORCE, b] = f_damper
        out[L.O_PLAYER_FORCE, b] = S[L.S_PLAYER_FORCE, b]
        out[L.O_FRICTION_FORCE, b] = S[L.S_FRICTION_FORCE, b]
        resting = S[L.S_IN_CONTACT, b] != 0.0 and S[L.S_REPORTED, b] != 0.0
        out[L.O_RESTING, b] = 1.0 if resting else 0.0


@njit(**JIT)
def static_torques(P, b, th2, th3):  # type: ignore[no-untyped-def]
    """At rest at ``(th2, th3)``: the crank's net torque (N·m) and the tip force (N) holding the
    baton, without friction. Used by the equilibrium solver of ``dynamics.analysis``."""
    q, d = _load(P, b)
    rho = d[0]
    tau1, tau2, tau3, tension, _fb, _fd, _fu, _fl = _bodies(q, d, th2, 0.0, th3, 0.0)
    crank_net = tau2 + rho * tau1 + tension * q[L.P_CRANK_BATON_ARM]
    tip_force = (tension * q[L.P_BATON_CABLE_ARM] - tau3) / q[L.P_BATON_TIP_ARM]
    return crank_net, tip_force, tension


@njit(**JIT)
def clapper_torque(P, b, th1, with_spring):  # type: ignore[no-untyped-def]
    """Static torque (N·m) on the clapper of bell ``b`` at angle ``th1`` from gravity and, if
    asked, the spring (no contacts). Negative: it pulls the clapper away from the bell."""
    q, d = _load(P, b)
    return _clapper_load(q, d, th1, with_spring)


@njit(**JIT)
def friction_limit(P, b, th3):  # type: ignore[no-untyped-def]
    """Largest felt friction force (N at the tip) of bell ``b`` at baton angle ``th3``."""
    q, _d = _load(P, b)
    return _friction_limit(q, th3)


def empty_events(capacity: int = L.EVENT_CAPACITY) -> tuple[np.ndarray, np.ndarray]:
    """Preallocated event buffers for ``advance``."""
    return np.zeros((capacity, 2), dtype=np.int64), np.zeros((capacity, 3), dtype=np.float64)
