"""The figures a curator reads of a profile's bell: MODEL.md section 4's static row, and the
defaults of the strike-response survey (shared by ``carillon simulate`` and the editor's API)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from dynamics import analysis as A

if TYPE_CHECKING:
    from profiles import Instrument

DEFAULT_PRESS_S = (0.05, 0.1, 0.2, 0.4)
STRIKE_FORCE_SPAN = (0.5, 4.0)  # default peak forces, as multiples of the bell's holding force
N_STRIKE_FORCES = 8


def static_row(params: np.ndarray, instrument: Instrument, index: int) -> dict[str, Any]:
    """The figures MODEL.md §4 asks of one bell (forces N, angles in degrees)."""
    bell = instrument.bells[index]
    curve = A.static_curve(params, index, n_points=2)
    return {
        "bell": bell.bell,
        "note": bell.note,
        "spring": bell.spring.kind,
        "break_force_n": curve.break_force_n,
        "hold_force_n": curve.hold_force_n,
        "baton_deg": math.degrees(curve.baton_rad),
        "crank_deg": math.degrees(curve.crank_rad),
        "clapper_deg": math.degrees(curve.clapper_rad),
        "clapper_hold_n": A.clapper_hold_force_n(params, index, with_spring=True),
    }
