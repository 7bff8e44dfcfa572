"""Rules the kernels live by: one place for Numba's flags, a layout with no gaps."""

from __future__ import annotations

import ast
import re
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
                name = (
                    target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")
                )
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
    return not (
        len(unpacked) == 1
        and isinstance(unpacked[0].value, ast.Name)
        and unpacked[0].value.id == "JIT"
    ) or bool(others)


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
    for prefix, names in (
        ("P_", L.PARAM_NAMES),
        ("S_", L.STATE_NAMES),
        ("U_", L.INPUT_NAMES),
        ("O_", L.OUTPUT_NAMES),
    ):
        for i, name in enumerate(names):
            assert getattr(L, prefix + name.upper()) == i, prefix + name
    counts = (L.N_PARAMS, L.N_STATE, L.N_INPUTS, L.N_OUTPUTS)
    tables = (L.PARAM_NAMES, L.STATE_NAMES, L.INPUT_NAMES, L.OUTPUT_NAMES)
    assert counts == tuple(len(t) for t in tables)


def test_kernel_reads_every_input_row() -> None:
    # _inputs() holds the input column as a literal tuple: it must cover every U_ row
    source = (DYNAMICS / "_kernels.py").read_text()
    literal = "(" + ", ".join(f"U[{i}, bell]" for i in range(L.N_INPUTS)) + ")"
    assert literal in source


def _functions(source: str) -> dict[str, ast.FunctionDef]:
    return {n.name: n for n in ast.parse(source).body if isinstance(n, ast.FunctionDef)}


def _inlined(fn: ast.FunctionDef) -> bool:
    """Decorated ``njit(inline="always", **JIT)``."""
    return any(
        isinstance(d, ast.Call)
        and any(
            k.arg == "inline" and isinstance(k.value, ast.Constant) and k.value.value == "always"
            for k in d.keywords
        )
        for d in fn.decorator_list
    )


def test_kernels_call_only_inlined_helpers() -> None:
    # a helper jitted without inline="always" stays a call in the step loop: measured (issue 13),
    # the step then costs twice as much and rounds differently (no fused multiply-add across it)
    functions = _functions((DYNAMICS / "_kernels.py").read_text())
    jitted = {name for name, fn in functions.items() if _njit_decorators(ast.unparse(fn))}
    for name, fn in functions.items():
        for node in ast.walk(fn):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in jitted
                and node.func.id != name
            ):
                assert _inlined(functions[node.func.id]), f"{name} calls {node.func.id}"


def test_the_inline_rule_catches_a_plain_helper() -> None:
    source = "@njit(**JIT)\ndef h(x):\n    return x\n\n@njit(**JIT)\ndef k(x):\n    return h(x)\n"
    assert not _inlined(_functions(source)["h"])
    source = source.replace("@njit(**JIT)\ndef h", '@njit(inline="always", **JIT)\ndef h')
    assert _inlined(_functions(source)["h"])


def test_no_kernel_speaks_in_angle_numbers() -> None:
    # the kernels' names are the carillon's parts (crank_angle, baton_rate...), not th2 or w3
    tree = ast.parse((DYNAMICS / "_kernels.py").read_text())
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    names |= {a.arg for n in ast.walk(tree) if isinstance(n, ast.arguments) for a in n.args}
    cryptic = {n for n in names if re.fullmatch(r"(th|w|tau|acc|torque)\d", n)}
    assert not cryptic, sorted(cryptic)
