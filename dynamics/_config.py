"""Numba compilation flags: the one place they are set.

Every kernel module decorates with ``njit(**JIT)``, its helpers with ``njit(inline="always",
**JIT)``; ``tests/dynamics/test_kernel_rules.py`` fails any kernel that spells its own flags or
calls a helper that is not inlined (a real call in the step loop doubles the step's cost and rounds
differently, no fused multiply–add across it). ``cache=True`` keeps compiled kernels on disk so the
engine's second start skips compilation; ``error_model="numpy"`` lets a division by zero give inf
rather than raise inside the loop. Of the fast-math relaxations only two are allowed: ``contract``
(fused multiply–add) and ``arcp`` (division by reciprocal): together they halve the step's cost and
change results by an ulp or so. No ``nnan``/``ninf``/``reassoc``: the kernels must still see a NaN
and keep the order of the sums the NumPy reference uses.
"""

from __future__ import annotations

JIT: dict[str, bool | str | set[str]] = {
    "cache": True,
    "nogil": True,
    "error_model": "numpy",
    "boundscheck": False,
    "fastmath": {"contract", "arcp"},
}
