"""A resolved bell's schema values as the dynamics' parameter column (``dynamics.layout``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dynamics import layout as L

from .schema import Bell

_SENSE = {"forward": 1.0, "return": -1.0, "none": 0.0}

# dynamics parameter name -> dotted schema path it comes from (for error messages and write-back)
SOURCE = {
    "spring_preload": "spring.preload_n",
    "spring_stiffness": "spring.stiffness_n_per_m",
    "clapper_rest": "clapper.rest_rad",
    "bell_k": "contacts.bell.stiffness",
    "damper_k": "contacts.damper.stiffness",
    "upper_felt_k": "contacts.upper_felt.stiffness",
    "lower_felt_k": "contacts.lower_felt.stiffness",
    "cable_stiffness": "cable.stiffness_n_per_m",
    "cable_damping": "cable.damping_n_s_per_m",
}


def clapper_inertia(
    ball_kg: float, rod_kg: float, flight_kg: float, ball_arm_m: float, cable_arm_m: float
) -> tuple[float, float]:
    """Moment of inertia (kg·m²) and first moment (kg·m) of a clapper about its pivot: the ball
    a point mass, the rod (pivot to ball) and the flight (ball to cable) uniform."""
    r = ball_arm_m
    f = max(cable_arm_m - r, 0.0)
    inertia = ball_kg * r * r + rod_kg * r * r / 3.0 + flight_kg * (r * r + r * f + f * f / 3.0)
    moment = ball_kg * r + rod_kg * r / 2.0 + flight_kg * (r + f / 2.0)
    return inertia, moment


def column(bell: Bell) -> np.ndarray:
    """The ``(N_PARAMS,)`` parameter column of one bell."""
    p = np.zeros(L.N_PARAMS)
    b, k, c = bell.baton, bell.crank, bell.clapper
    p[L.P_BATON_TIP_ARM] = b.tip_arm_m
    p[L.P_BATON_CABLE_ARM] = b.cable_arm_m
    p[L.P_BATON_INERTIA] = b.inertia_kg_m2
    p[L.P_BATON_MOMENT] = b.moment_kg_m
    p[L.P_BATON_TILT] = b.tilt_rad
    p[L.P_BATON_FULL_STROKE] = b.full_stroke_rad
    p[L.P_CRANK_BATON_ARM] = k.baton_arm_m
    p[L.P_CRANK_CLAPPER_ARM] = k.clapper_arm_m
    p[L.P_CRANK_INERTIA] = k.inertia_kg_m2
    p[L.P_CRANK_MOMENT] = k.moment_kg_m
    p[L.P_CRANK_REST] = k.rest_rad
    p[L.P_CLAPPER_CABLE_ARM] = c.cable_arm_m
    p[L.P_CLAPPER_BALL_ARM] = c.ball_arm_m
    p[L.P_CLAPPER_INERTIA], p[L.P_CLAPPER_MOMENT] = clapper_inertia(
        c.ball_kg, c.rod_kg, c.flight_kg, c.ball_arm_m, c.cable_arm_m
    )
    p[L.P_CLAPPER_REST] = c.rest_rad
    p[L.P_CLAPPER_BELL] = c.bell_rad
    p[L.P_CLAPPER_DAMPER] = c.damper_rad
    p[L.P_SPRING_SENSE] = _SENSE[bell.spring.kind]
    p[L.P_SPRING_PRELOAD] = bell.spring.preload_n
    p[L.P_SPRING_STIFFNESS] = bell.spring.stiffness_n_per_m
    p[L.P_FRICTION_BREAKAWAY] = bell.friction.breakaway_n
    p[L.P_FRICTION_GROWTH] = bell.friction.growth_n_per_rad
    p[L.P_VISCOUS] = bell.friction.viscous_n_s_per_m
    p[L.P_CABLE_STIFFNESS] = bell.cable.stiffness_n_per_m
    p[L.P_CABLE_DAMPING] = bell.cable.damping_n_s_per_m
    for name, contact in (
        ("UPPER_FELT", bell.contacts.upper_felt),
        ("LOWER_FELT", bell.contacts.lower_felt),
        ("BELL", bell.contacts.bell),
        ("DAMPER", bell.contacts.damper),
    ):
        p[getattr(L, f"P_{name}_K")] = contact.stiffness
        p[getattr(L, f"P_{name}_N")] = contact.exponent
        p[getattr(L, f"P_{name}_A")] = contact.damping_s_per_m
    p[L.P_RESTING_AFTER] = bell.resting_after_s
    return p


def params_of(bells: Sequence[Bell]) -> np.ndarray:
    """The ``(N_PARAMS, n_bells)`` array of an instrument's bells, in their order."""
    return np.ascontiguousarray(np.stack([column(b) for b in bells], axis=1))
