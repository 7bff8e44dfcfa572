"""Rules the kernels live by: one place for Numba's flags, a layout with no gaps."""

from __future__ import annotations

import ast
from pathlib import Path

import dynamics
from dynamics import layout as L

DYNAMICS = Path(dynamics.__file__).parent


def _njit_decorators(source: str) -> list[ast.Call | ast.Name | ast.Attribute]:
    found: list[ast.Call | ast.Name | ast.Attribute] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef):
            for dec in node.decorator_list:
                target = dec.func if isinstance(dec, ast.Call) else dec
                name = target.attr if isinstance(target, ast.Attribute) else getattr(
                    target, "id", "")
                if name in ("njit", "jit", "vectorize", "guvectorize", "cfunc"):
                    found.append(dec)  # type: ignore[arg-type]
    return found


def _spells_own_flags(dec: ast.AST) -> bool:
    """A decorator that is not ``njit(**JIT)`` (optionally with ``inline=...``)."""
    if not isinstance(dec, ast.Call):
        return True
    if dec.args:
        return True
    unpacked = [k for k in dec.keywords if k.arg is None]
    others = [k.arg for k in dec.keywords if k.arg is not None and k.arg != "inline"]
    return not (len(unpacked) == 1 and isinstance(unpacked[0].value, ast.Name)
                and unpacked[0].value.id == "JIT") or bool(others)


def test_every_kernel_takes_its_flags_from_the_config_module() -> None:
    kernels = 0
    for path in DYNAMICS.glob("*.py"):
        for dec in _njit_decorators(path.read_text()):
            kernels += 1
            assert not _spells_own_flags(dec), f"{path.name}: {ast.unparse(dec)}"
    assert kernels >= 5


def test_the_rule_catches_a_kernel_with_its_own_flags() -> None:
    bad = "@njit(cache=False)\ndef f(x):\n    return x\n"
    good = "@njit(inline='always', **JIT)\ndef f(x):\n    return x\n"
    assert _spells_own_flags(_njit_decorators(bad)[0])
    assert not _spells_own_flags(_njit_decorators(good)[0])


def test_layout_rows_are_consecutive_and_named() -> None:
    for prefix, names in (("P_", L.PARAM_NAMES), ("S_", L.STATE_NAMES), ("U_", L.INPUT_NAMES),
                          ("O_", L.OUTPUT_NAMES)):
        for i, name in enumerate(names):
            assert getattr(L, prefix + name.upper()) == i, prefix + name
    counts = (L.N_PARAMS, L.N_STATE, L.N_INPUTS, L.N_OUTPUTS)
    names = (L.PARAM_NAMES, L.STATE_NAMES, L.INPUT_NAMES, L.OUTPUT_NAMES)
    assert counts == tuple(len(n) for n in names)


def test_kernel_reads_every_input_row() -> None:
    # advance() holds the input column as a literal tuple: it must cover every U_ row
    source = (DYNAMICS / "_kernels.py").read_text()
    literal = "(" + ", ".join(f"U[{i}, b]" for i in range(L.N_INPUTS)) + ")"
    assert literal in source
