"""One baton's linear actuator: a current-driven voice-coil rod under a position servo.

Pure and steppable (no clock, no I/O): ``Actuator.step(dt_s, ...)`` advances it by ``dt_s``
seconds in fixed internal steps. Positions are tip travel from détente (m, down +), forces in
N (down +), currents in A.

The model, per internal step:

* the servo (a PD on measured position and estimated velocity, plus velocity and inertia
  feed-forward) asks for a current;
* the amplifier delivers it, clipped by the current limit and by what the supply can drive
  against the back-EMF (``|R i + Ke v| <= V``); the winding's inductance is neglected (its time
  constant is far below the internal step);
* the moving mass (rod + baton handle) obeys ``m a = finger + Kt i − c v + end stops``, with a
  little viscous friction ``c`` in the rod's bearings and the end stops stiff spring-dampers at
  the ends of the travel. Gravity is left out: the rod is counterbalanced and the baton's own
  weight belongs to the host's model.

The device does not know the finger's force: ``force_estimate_n()`` reconstructs it from the
current it drives and the acceleration it measures, as the Wollongong prototype did from its
windings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .messages import Status

_TWO_PI = 2.0 * math.pi
_LOOP_HZ = 60.0  # natural frequency of the position loop
_MASS_KG = 0.35


@dataclass(frozen=True)
class ActuatorSpec:
    """The actuator's figures (SI).

    The servo gains give the position loop a natural frequency of 60 Hz, critically damped:
    ``Kp = m ω²`` (49.7 kN/m: a 10 N finger deflects a held baton by 0.2 mm) and
    ``Kd = 2 m ω`` (264 N·s/m). With the feed-forward terms the set-point response is flat
    well beyond that; the 60 Hz is what the player's finger meets.
    """

    mass_kg: float = _MASS_KG  # actuator rod + baton handle
    force_constant_n_per_a: float = 12.0  # Kt
    back_emf_v_s_per_m: float = 12.0  # Ke (= Kt in SI for an ideal motor)
    resistance_ohm: float = 1.5
    supply_v: float = 48.0
    current_limit_a: float = 10.0  # 120 N
    min_position_m: float = -0.005  # mechanical travel: end stops beyond these
    max_position_m: float = 0.075
    position_gain_n_per_m: float = _MASS_KG * (_TWO_PI * _LOOP_HZ) ** 2
    velocity_gain_n_s_per_m: float = 2.0 * _MASS_KG * _TWO_PI * _LOOP_HZ
    end_stop_stiffness_n_per_m: float = 1.0e6
    end_stop_damping_n_s_per_m: float = 600.0  # felt-like: about half of critical
    viscous_damping_n_s_per_m: float = 2.0  # the rod's bearings; calibrated out of the estimate
    encoder_resolution_m: float = 1.0e-7  # measured position is quantised to this
    velocity_filter_s: float = 2.0e-4  # low-pass time constant of the servo's velocity estimate
    acceleration_filter_s: float = 5.0e-4  # low-pass time constant of the force estimate
    internal_step_s: float = 2.0e-4

    def __post_init__(self) -> None:
        for name in (
            "mass_kg",
            "force_constant_n_per_a",
            "back_emf_v_s_per_m",
            "resistance_ohm",
            "supply_v",
            "current_limit_a",
            "internal_step_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ActuatorSpec.{name} must be finite and > 0, got {value!r}")
        if not self.min_position_m < self.max_position_m:
            raise ValueError("ActuatorSpec: min_position_m must be below max_position_m")

    @property
    def max_force_n(self) -> float:
        """The most force the motor can make (N): ``Kt × current limit``."""
        return self.force_constant_n_per_a * self.current_limit_a

    @property
    def max_velocity_m_s(self) -> float:
        """No-load speed (m/s): where the back-EMF eats the whole supply."""
        return self.supply_v / self.back_emf_v_s_per_m

    @property
    def travel_m(self) -> float:
        return self.max_position_m - self.min_position_m


class Actuator:
    """One baton's actuator. Starts enabled, at rest at ``position_m``."""

    def __init__(
        self, spec: ActuatorSpec | None = None, position_m: float = 0.0, velocity_m_s: float = 0.0
    ) -> None:
        self.spec = spec if spec is not None else ActuatorSpec()
        self._x = float(position_m)
        self._v = float(velocity_m_s)
        self._i = 0.0
        self._enabled = True
        self._at_limit = False
        self._x_meas = self._measure(self._x)
        self._v_meas = self._v  # filtered first difference: the servo's velocity
        self._v_diff = self._v  # raw first difference of the previous step
        self._f_est = 0.0
        self._v_ff_prev: float | None = None

    # --- readings --------------------------------------------------------------------------

    @property
    def position_m(self) -> float:
        """Measured (quantised) tip position, m."""
        return self._x_meas

    @property
    def velocity_m_s(self) -> float:
        """Estimated tip velocity, m/s (the servo's own estimate)."""
        return self._v_meas

    @property
    def true_position_m(self) -> float:
        return self._x

    @property
    def true_velocity_m_s(self) -> float:
        return self._v

    @property
    def current_a(self) -> float:
        """The winding current, A (positive pushes the baton down)."""
        return self._i

    @property
    def motor_force_n(self) -> float:
        return self.spec.force_constant_n_per_a * self._i

    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def at_limit(self) -> bool:
        """True if the current or the supply clipped the servo during the last ``step``."""
        return self._at_limit

    @property
    def flags(self) -> Status:
        """``ENABLED`` or ``LIMP``, with ``AT_LIMIT`` if the last ``step`` clipped."""
        status = Status.ENABLED if self._enabled else Status.LIMP
        if self._at_limit:
            status |= Status.AT_LIMIT
        return status

    def force_estimate_n(self) -> float:
        """The player's force as the device sees it (N, down +): ``m a − Kt i`` (plus the
        calibrated bearing friction ``c v``), with ``a`` the second difference of the measured
        position, through a light low-pass.

        The motor's force goes through the same low-pass as the acceleration (a disturbance
        observer), so it cancels even while the servo accelerates the baton hard; filtering
        only the acceleration would report the filter's lag times the servo's force as a
        phantom finger. Wrong while the baton is on an end stop (its force is not measured).
        """
        return self._f_est

    # --- control ---------------------------------------------------------------------------

    def limp(self) -> None:
        """Zero current: the baton is free (only the finger and the end stops act on it)."""
        self._enabled = False
        self._i = 0.0

    def engage(self) -> None:
        """Drive again; the inertia feed-forward restarts from the next set-point."""
        if not self._enabled:
            self._enabled = True
            self._v_ff_prev = None

    def step(
        self, dt_s: float, position_set_m: float, velocity_ff_m_s: float, finger_force_n: float
    ) -> None:
        """Advance ``dt_s`` seconds (rounded to whole internal steps, at least one).

        Over the call the set-point moves on at ``velocity_ff_m_s`` from ``position_set_m``
        (a first-order hold: the host sends where the baton should be now and how fast it is
        going); its acceleration, for the inertia feed-forward, is the change of
        ``velocity_ff_m_s`` since the previous call divided by ``dt_s``.
        """
        spec = self.spec
        h = spec.internal_step_s
        n = max(1, round(dt_s / h))
        a_ff = 0.0
        if self._v_ff_prev is not None and dt_s > 0.0:
            a_ff = (velocity_ff_m_s - self._v_ff_prev) / dt_s
        self._v_ff_prev = velocity_ff_m_s
        self._at_limit = False
        for k in range(n):
            x_ref = position_set_m + velocity_ff_m_s * (k * h)
            self._substep(h, x_ref, velocity_ff_m_s, a_ff, finger_force_n)

    # --- internals -------------------------------------------------------------------------

    def _measure(self, x: float) -> float:
        q = self.spec.encoder_resolution_m
        return round(x / q) * q if q > 0.0 else x

    def _drive_current(self, x_ref: float, v_ref: float, a_ff: float) -> float:
        spec = self.spec
        force = (
            spec.position_gain_n_per_m * (x_ref - self._x_meas)
            + spec.velocity_gain_n_s_per_m * (v_ref - self._v_meas)
            + spec.mass_kg * a_ff
        )
        demand = force / spec.force_constant_n_per_a
        # What the supply can push through the winding against the back-EMF.
        emf = spec.back_emf_v_s_per_m * self._v
        hi = min(spec.current_limit_a, (spec.supply_v - emf) / spec.resistance_ohm)
        lo = max(-spec.current_limit_a, (-spec.supply_v - emf) / spec.resistance_ohm)
        if lo > hi:
            # Driven so fast that even the full supply against the back-EMF leaves more than
            # the current limit flowing (braking): the least the amplifier can get.
            self._at_limit = True
            return lo if emf < 0.0 else hi
        if demand > hi:
            self._at_limit = True
            return hi
        if demand < lo:
            self._at_limit = True
            return lo
        return demand

    def _substep(self, h: float, x_ref: float, v_ref: float, a_ff: float, finger_n: float) -> None:
        spec = self.spec
        self._i = self._drive_current(x_ref, v_ref, a_ff) if self._enabled else 0.0
        force = (
            finger_n
            + spec.force_constant_n_per_a * self._i
            - spec.viscous_damping_n_s_per_m * self._v
            + self._end_stop_n()
        )
        # Semi-implicit Euler: stable for the stiff end stops at this step.
        self._v += force / spec.mass_kg * h
        self._x += self._v * h
        # What the device's sensors make of it.
        x_meas = self._measure(self._x)
        v_diff = (x_meas - self._x_meas) / h
        a_diff = (v_diff - self._v_diff) / h
        self._x_meas, self._v_diff = x_meas, v_diff
        self._v_meas += (v_diff - self._v_meas) * _blend(h, spec.velocity_filter_s)
        f_raw = (
            spec.mass_kg * a_diff
            - spec.force_constant_n_per_a * self._i
            + spec.viscous_damping_n_s_per_m * v_diff
        )
        self._f_est += (f_raw - self._f_est) * _blend(h, spec.acceleration_filter_s)

    def _end_stop_n(self) -> float:
        spec = self.spec
        if self._x > spec.max_position_m:
            depth = self._x - spec.max_position_m
            return -max(
                0.0,
                spec.end_stop_stiffness_n_per_m * depth + spec.end_stop_damping_n_s_per_m * self._v,
            )
        if self._x < spec.min_position_m:
            depth = spec.min_position_m - self._x
            return max(
                0.0,
                spec.end_stop_stiffness_n_per_m * depth - spec.end_stop_damping_n_s_per_m * self._v,
            )
        return 0.0


def _blend(h: float, tau: float) -> float:
    """The weight of a new sample in a first-order low-pass of time constant ``tau``."""
    return 1.0 if tau <= 0.0 else h / (h + tau)
