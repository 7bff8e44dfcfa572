"""What a command prints: aligned tables, JSON, and the one-line error of a user's mistake.

Shared by the command line and the benchmarks (which the command line runs).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

from server.link.protocol import jsonable


class CommandError(Exception):
    """A mistake in what the user asked for: reported in one line, exit status 2."""


def print_json(value: Any) -> None:
    print(json.dumps(jsonable(value), indent=2, allow_nan=False))


def table(
    headers: Sequence[str], rows: Sequence[Sequence[object]], right: Sequence[bool] | None = None
) -> str:
    """Rows aligned under their headers: numbers to the right, text to the left (or as ``right``
    says, column by column). Floats should arrive already formatted (as strings) when their
    precision matters."""
    cells = [[str(h) for h in headers]] + [[_cell(v) for v in row] for row in rows]
    if right is None:
        right = [all(_is_number(r[i]) for r in rows) and bool(rows) for i in range(len(headers))]
    widths = [max(len(c[i]) for c in cells) for i in range(len(headers))]
    lines = []
    for k, c in enumerate(cells):
        parts = [
            c[i].rjust(widths[i]) if right[i] else c[i].ljust(widths[i])
            for i in range(len(headers))
        ]
        lines.append("  ".join(parts).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _cell(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.4g}"
    return str(v)


def _is_number(v: object) -> bool:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return True
    try:
        float(str(v))
    except ValueError:
        return v is None
    return True
