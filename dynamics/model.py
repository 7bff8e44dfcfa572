"""The carillon action of a whole instrument, stepped at a fixed rate: the public wrapper.

``Action`` owns the parameter, state and input arrays of ``dynamics.layout`` and calls the jitted
kernels. ``Action.step_into`` is the allocation-free call the real-time loop uses; ``advance``
is the convenient one for analysis and tests, returning ``Strike`` records.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _kernels as K
from . import layout as L

REALTIME_STEP_S = 2e-5
"""The fixed physics step (s) of the real-time loop: 50 sub-steps per 1 kHz control tick."""

MAX_STEP_S = 1e-4
"""The coarsest step (s) the model accepts (MODEL: 0.1 ms or finer)."""


@dataclass(frozen=True)
class Strike:
    """One clapper–bell contact.

    ``index`` is the bell's column (0-based); ``time_s`` the engine time of the onset (s);
    ``impact_velocity_m_s`` the ball's speed as it met the bell; ``contact_s`` how long it stayed
    (s; for a resting clapper, how long until it was declared resting); ``still_moving`` whether
    the baton had not settled at détente since the previous strike; ``resting`` whether the
    clapper stayed on the bell, damping it.
    """

    index: int
    time_s: float
    impact_velocity_m_s: float
    contact_s: float
    still_moving: bool
    resting: bool


def check_params(params: np.ndarray) -> None:
    """Raise ``ValueError`` naming the first bell column and quantity that cannot be simulated."""
    if params.ndim != 2 or params.shape[0] != L.N_PARAMS:
        raise ValueError(f"params must have shape ({L.N_PARAMS}, n_bells), got {params.shape}")
    if params.shape[1] == 0:
        raise ValueError("params describes no bell")
    bad = ~np.isfinite(params)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(f"bell column {col}: {L.PARAM_NAMES[row]} is not finite")
    positive = (
        L.P_BATON_TIP_ARM,
        L.P_BATON_CABLE_ARM,
        L.P_BATON_INERTIA,
        L.P_CRANK_BATON_ARM,
        L.P_CRANK_CLAPPER_ARM,
        L.P_CRANK_INERTIA,
        L.P_CLAPPER_CABLE_ARM,
        L.P_CLAPPER_BALL_ARM,
        L.P_CLAPPER_INERTIA,
        L.P_BATON_FULL_STROKE,
        L.P_CLAPPER_BELL,
        L.P_CABLE_STIFFNESS,
        L.P_RESTING_AFTER,
    )
    for row in positive:
        cols = np.flatnonzero(params[row] <= 0.0)
        if cols.size:
            raise ValueError(f"bell column {cols[0]}: {L.PARAM_NAMES[row]} must be > 0")
    sense = params[L.P_SPRING_SENSE]
    cols = np.flatnonzero((sense != 1.0) & (sense != 0.0) & (sense != -1.0))
    if cols.size:
        raise ValueError(f"bell column {cols[0]}: spring_sense must be -1, 0 or +1")


class Action:
    """The mechanism of every bell of one instrument, at rest at détente until played.

    ``params`` is ``(N_PARAMS, n_bells)`` (copied); ``dt_s`` the fixed step (s).
    """

    def __init__(self, params: np.ndarray, dt_s: float = REALTIME_STEP_S) -> None:
        params = np.ascontiguousarray(params, dtype=np.float64)
        check_params(params)
        if not 0.0 < dt_s <= MAX_STEP_S:
            raise ValueError(f"dt_s must be in (0, {MAX_STEP_S}] s, got {dt_s}")
        self.params = params.copy()
        self.dt_s = float(dt_s)
        n = params.shape[1]
        self.state = np.zeros((L.N_STATE, n))
        self.state[L.S_SETTLED] = 1.0
        self.inputs = np.zeros((L.N_INPUTS, n))
        self.outputs = np.zeros((L.N_OUTPUTS, n))
        self.time_s = 0.0
        self.events_i, self.events_f = K.empty_events()
        self.overflows = 0

    @property
    def n_bells(self) -> int:
        return int(self.params.shape[1])

    def set_params(self, params: np.ndarray) -> None:
        """Swap in new parameters (same bell count) without disturbing the motion."""
        params = np.ascontiguousarray(params, dtype=np.float64)
        check_params(params)
        if params.shape != self.params.shape:
            raise ValueError(f"params shape {params.shape} differs from {self.params.shape}")
        self.params[...] = params

    def step_into(self, n_steps: int) -> int:
        """Advance ``n_steps`` fixed steps; strikes land in ``events_i/events_f``. Returns how
        many. Allocates nothing: this is the real-time loop's call."""
        status, n = K.advance(
            self.params,
            self.state,
            self.inputs,
            n_steps,
            self.dt_s,
            self.time_s,
            self.events_i,
            self.events_f,
        )
        self.time_s += n_steps * self.dt_s
        if status != L.OK:
            self.overflows += n - self.events_i.shape[0]
            n = self.events_i.shape[0]
        return int(n)

    def advance(self, duration_s: float) -> list[Strike]:
        """Advance by ``duration_s`` (rounded to whole steps); return the strikes that ended
        (left the bell or came to rest on it), whole, in time order."""
        if not duration_s >= 0.0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        n_steps = int(round(duration_s / self.dt_s))
        n = self.step_into(n_steps)
        strikes = [
            Strike(
                index=int(self.events_i[k, L.EV_BELL]),
                time_s=float(self.events_f[k, L.EV_TIME]),
                impact_velocity_m_s=float(self.events_f[k, L.EV_VELOCITY]),
                contact_s=float(self.events_f[k, L.EV_DURATION]),
                still_moving=bool(self.events_i[k, L.EV_FLAGS] & L.FLAG_STILL_MOVING),
                resting=bool(self.events_i[k, L.EV_FLAGS] & L.FLAG_RESTING),
            )
            for k in range(n)
            if self.events_i[k, L.EV_KIND] == L.KIND_END
        ]
        strikes.sort(key=lambda s: s.time_s)
        return strikes

    def press(self, force_n: np.ndarray | float) -> None:
        """Set the force (N, down +) at every baton tip, or one value for all."""
        self.inputs[L.U_FORCE] = force_n
        self.inputs[L.U_FINGER_STIFFNESS] = 0.0

    def follow(
        self,
        index: int,
        target_m: float,
        speed_m_s: float,
        stiffness_n_m: float,
        damping_n_s_m: float,
    ) -> None:
        """Drive bell ``index`` with a virtual finger tracking ``target_m + speed_m_s·t`` (m)."""
        u = self.inputs
        u[L.U_FORCE, index] = 0.0
        u[L.U_FINGER_TARGET, index] = target_m
        u[L.U_FINGER_SPEED, index] = speed_m_s
        u[L.U_FINGER_STIFFNESS, index] = stiffness_n_m
        u[L.U_FINGER_DAMPING, index] = damping_n_s_m

    def observe(self) -> np.ndarray:
        """The ``(N_OUTPUTS, n_bells)`` observable quantities now (a view, refreshed)."""
        K.observe(self.params, self.state, self.outputs)
        return self.outputs

    def place(self, index: int, crank_rad: float, baton_rad: float) -> None:
        """Put bell ``index`` at rest at the given angles (rad)."""
        s = self.state
        s[L.S_CRANK_ANGLE, index] = crank_rad
        s[L.S_BATON_ANGLE, index] = baton_rad
        s[L.S_CRANK_RATE, index] = 0.0
        s[L.S_BATON_RATE, index] = 0.0
        s[L.S_IN_CONTACT, index] = 0.0
        s[L.S_REPORTED, index] = 0.0
