"""Can the fixed step integrate these stiffnesses? The test behind a refused profile.

For each stiff element of each bell the check takes the lightest mass it acts on and the hardest
event it must survive (a ``MAX_STRIKE_M_S`` impact), and computes ``omega · dt``. Semi-implicit
Euler is stable below 2; accuracy (and contact times resolved in tens of steps) wants far less,
hence ``OMEGA_DT_LIMIT``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import layout as L

MAX_STRIKE_M_S = 3.0
OMEGA_DT_LIMIT = 0.5


@dataclass(frozen=True)
class Stiffness:
    """``omega_dt`` (dimensionless) of one element of bell column ``index``; ``field`` names the
    stiffness parameter it comes from."""

    index: int
    field: str
    omega_dt: float


def _hertz_omega(k: float, n: float, mass: float, speed: float) -> float:
    """Highest angular frequency (rad/s) of a Hunt–Crossley contact ``k d^n`` met at ``speed``."""
    if k <= 0.0 or mass <= 0.0:
        return 0.0
    depth = ((n + 1.0) * mass * speed**2 / (2.0 * k)) ** (1.0 / (n + 1.0))
    k_eff = n * k * depth ** (n - 1.0)
    return float(np.sqrt(k_eff / mass))


def stiffnesses(params: np.ndarray, dt_s: float) -> list[Stiffness]:
    """Every element's ``omega · dt`` for every bell."""
    out: list[Stiffness] = []
    for b in range(params.shape[1]):
        p = params[:, b]
        rho = p[L.P_CRANK_CLAPPER_ARM] / p[L.P_CLAPPER_CABLE_ARM]
        j = p[L.P_CRANK_INERTIA] + rho * rho * p[L.P_CLAPPER_INERTIA]
        m_ball = j / (rho * p[L.P_CLAPPER_BALL_ARM]) ** 2  # crank + clapper, seen at the ball
        m_cable_point = j / (rho * p[L.P_CLAPPER_CABLE_ARM]) ** 2
        m_tip = p[L.P_BATON_INERTIA] / p[L.P_BATON_TIP_ARM] ** 2  # the baton alone, cable slack
        m_baton_cable = p[L.P_BATON_INERTIA] / p[L.P_BATON_CABLE_ARM] ** 2
        m_crank_cable = j / p[L.P_CRANK_BATON_ARM] ** 2
        m_cable = 1.0 / (1.0 / m_baton_cable + 1.0 / m_crank_cable)
        elements = (
            ("bell_k", _hertz_omega(p[L.P_BELL_K], p[L.P_BELL_N], m_ball, MAX_STRIKE_M_S)),
            (
                "damper_k",
                _hertz_omega(p[L.P_DAMPER_K], p[L.P_DAMPER_N], m_cable_point, MAX_STRIKE_M_S),
            ),
            (
                "upper_felt_k",
                _hertz_omega(p[L.P_UPPER_FELT_K], p[L.P_UPPER_FELT_N], m_tip, MAX_STRIKE_M_S),
            ),
            (
                "lower_felt_k",
                _hertz_omega(p[L.P_LOWER_FELT_K], p[L.P_LOWER_FELT_N], m_tip, MAX_STRIKE_M_S),
            ),
            ("cable_stiffness", float(np.sqrt(p[L.P_CABLE_STIFFNESS] / m_cable))),
            # a viscous element c is stable in explicit form while c dt / m < 2: report it as
            # an equivalent omega dt so that one limit serves
            ("cable_damping", p[L.P_CABLE_DAMPING] / m_cable * 0.5),
        )
        out.extend(Stiffness(b, name, float(omega * dt_s)) for name, omega in elements)
    return out


def unstable(params: np.ndarray, dt_s: float, limit: float = OMEGA_DT_LIMIT) -> list[Stiffness]:
    """The elements whose ``omega · dt`` exceeds ``limit``, worst first."""
    with np.errstate(all="ignore"):  # absurd values overflow to inf or nan: unstable, named
        bad = [s for s in stiffnesses(params, dt_s) if not s.omega_dt <= limit]
    return sorted(bad, key=lambda s: -s.omega_dt if s.omega_dt == s.omega_dt else -math.inf)
