"""The carillon action: a physical model of baton, crank and clapper for every bell at once.

``Action`` steps all bells of an instrument at a fixed rate (jitted kernels); ``analysis`` gives
the figures a curator asks for; ``calibrate`` fits springs and rest angles to static forces;
``stability`` says whether a stiffness can be integrated at the fixed step. Imports only numpy
and numba, does no I/O.
"""

from __future__ import annotations

from . import analysis, calibrate, layout, stability
from .model import MAX_STEP_S, REALTIME_STEP_S, Action, Strike, check_params

__all__ = [
    "MAX_STEP_S",
    "REALTIME_STEP_S",
    "Action",
    "Strike",
    "analysis",
    "calibrate",
    "check_params",
    "layout",
    "stability",
]
