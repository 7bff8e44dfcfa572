"""Instrument profiles: the schema, the shipped profiles, generation and calibration.

Exceptions::

    ValueError
     └── ProfileError     a profile that cannot be used; the message names the bell and field
"""

from __future__ import annotations

import numpy as np

from .calibrate import calibrate, target_figures, targets_n
from .generate import generate, keyboard, read_bell_list
from .measured import read_measured, with_targets
from .schema import Bell, ProfileFile
from .store import (
    Instrument,
    ProfileError,
    dump_json,
    json_schema,
    load,
    path_of,
    resolve,
    save,
    shipped,
)


def to_params(instrument: Instrument) -> np.ndarray:
    """The dynamics parameter array ``(N_PARAMS, n_bells)`` of an instrument."""
    return instrument.params()


__all__ = [
    "Bell",
    "Instrument",
    "ProfileError",
    "ProfileFile",
    "calibrate",
    "dump_json",
    "generate",
    "json_schema",
    "keyboard",
    "load",
    "path_of",
    "read_bell_list",
    "resolve",
    "save",
    "shipped",
    "read_measured",
    "target_figures",
    "targets_n",
    "with_targets",
    "to_params",
]
