"""What the ``carillon`` verbs share: opening a profile, finding a bell, argument types."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from server.tools.report import CommandError

if TYPE_CHECKING:
    from profiles import Instrument


def open_profile(name: str) -> Instrument:
    """A shipped profile by name, or a profile file by path."""
    import profiles

    names = profiles.shipped()
    if name not in names and not Path(name).exists():
        raise CommandError(
            f"unknown profile {name!r} (shipped: {', '.join(names)}; "
            "or give the path of a profile file)"
        )
    return profiles.load(name)


def bell_column(instrument: Instrument, number: int) -> int:
    """The params column of bell ``number`` (1 = bourdon)."""
    numbers = [b.bell for b in instrument.bells]
    if number not in numbers:
        raise CommandError(
            f"profile {instrument.id!r} has no bell {number} "
            f"(its bells are {min(numbers)}..{max(numbers)})"
        )
    return instrument.bell_index(number)


# --- argument types -------------------------------------------------------------------------


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def positive_floats(text: str) -> list[float]:
    """A comma-separated list such as ``5,10,20``."""
    items = [t for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return [positive_float(t.strip()) for t in items]
