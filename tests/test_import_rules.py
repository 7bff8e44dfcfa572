"""Architectural import rules, checked by parsing source (never importing it).

* ``dynamics`` is pure numerics: it may import only a small allowlist and does no I/O.
* ``hw_bridge`` may import only the standard library, ``serial`` (pyserial) and itself;
  it must not reach into the rest of the project.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

DYNAMICS_ALLOWED = frozenset(
    {
        "numpy",
        "numba",
        "math",
        "__future__",
        "typing",
        "dataclasses",
        "collections",
        "enum",
        "functools",
        "itertools",
        "dynamics",
    }
)
DYNAMICS_IO_MODULES = frozenset({"os", "pathlib", "io", "json", "socket"})
DYNAMICS_FORBIDDEN_CALLS = frozenset({"open"})

PROJECT_PACKAGES = frozenset({"dynamics", "hw_bridge", "server", "profiles", "web"})
HW_BRIDGE_ALLOWED_EXTRA = frozenset({"serial", "hw_bridge"})


def iter_imports(source: str, filename: str = "<string>") -> Iterator[tuple[str, str]]:
    """Yield ``(filename, module)`` for every import anywhere in ``source``.

    Relative imports are yielded with their leading dots (e.g. ``".kernels"``, ``".."``).
    """
    tree = ast.parse(source, filename=filename)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield filename, alias.name
        elif isinstance(node, ast.ImportFrom):
            yield filename, "." * node.level + (node.module or "")


def iter_file_imports(package: str) -> Iterator[tuple[str, str]]:
    """Yield ``(file, module)`` pairs for every ``.py`` file under ``ROOT / package``."""
    for path in package_files(package):
        yield from iter_imports(path.read_text(encoding="utf-8"), str(path.relative_to(ROOT)))


def package_files(package: str) -> list[Path]:
    base = ROOT / package
    return sorted(p for p in base.rglob("*.py") if "__pycache__" not in p.parts)


def _root(module: str) -> str:
    return module.split(".", 1)[0]


def _is_relative(module: str) -> bool:
    return module.startswith(".")


def dynamics_violations(source: str, filename: str = "<string>") -> list[str]:
    problems: list[str] = []
    for fname, module in iter_imports(source, filename):
        if _is_relative(module):
            continue
        root = _root(module)
        if root in DYNAMICS_IO_MODULES:
            problems.append(f"{fname}: dynamics must do no I/O, but imports {module!r}")
        elif root not in DYNAMICS_ALLOWED:
            problems.append(f"{fname}: dynamics imports {module!r}, not in the allowlist")
    for node in ast.walk(ast.parse(source, filename=filename)):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in DYNAMICS_FORBIDDEN_CALLS
        ):
            problems.append(
                f"{filename}:{node.lineno}: dynamics must do no I/O, calls {node.func.id}()"
            )
    return problems


def hw_bridge_violations(source: str, filename: str = "<string>") -> list[str]:
    problems: list[str] = []
    for fname, module in iter_imports(source, filename):
        if _is_relative(module):
            continue
        root = _root(module)
        if root in HW_BRIDGE_ALLOWED_EXTRA:
            continue
        if root in PROJECT_PACKAGES:
            problems.append(f"{fname}: hw_bridge must not import project package {module!r}")
        elif root not in sys.stdlib_module_names:
            problems.append(f"{fname}: hw_bridge imports non-stdlib {module!r}")
    return problems


# --- the checkers can fail ---------------------------------------------------------------


def test_checkers_flag_bad_sources() -> None:
    assert hw_bridge_violations("import server")
    assert hw_bridge_violations("from dynamics.kernels import step")
    assert hw_bridge_violations("import numpy")
    assert dynamics_violations("import server")
    assert dynamics_violations("import os")
    assert dynamics_violations("from pathlib import Path")
    assert dynamics_violations("def f():\n    return open('x')\n")
    assert dynamics_violations("def f():\n    import json\n")


def test_checkers_accept_good_sources() -> None:
    assert not hw_bridge_violations(
        "from __future__ import annotations\nimport struct, asyncio\nimport serial\n"
        "from . import protocol\nfrom hw_bridge.safety import Limits\n"
    )
    assert not dynamics_violations(
        "from __future__ import annotations\nimport numpy as np\nfrom numba import njit\n"
        "from collections.abc import Sequence\nfrom .state import State\nimport dynamics.bells\n"
    )


def test_iter_imports_yields_file_module_pairs() -> None:
    src = "import a.b, c\nfrom d.e import f\nfrom . import g\nfrom ..h import i\n"
    assert list(iter_imports(src, "x.py")) == [
        ("x.py", "a.b"),
        ("x.py", "c"),
        ("x.py", "d.e"),
        ("x.py", "."),
        ("x.py", "..h"),
    ]


# --- the real tree ---------------------------------------------------------------------


@pytest.mark.parametrize("package", ["dynamics", "hw_bridge"])
def test_package_has_sources(package: str) -> None:
    # Guards against the rules below passing vacuously.
    assert package_files(package), f"no .py files found under {package}/"


@pytest.mark.parametrize(
    "path", package_files("dynamics"), ids=lambda p: str(p.relative_to(ROOT))
)
def test_dynamics_imports_and_no_io(path: Path) -> None:
    source = path.read_text(encoding="utf-8")
    assert dynamics_violations(source, str(path.relative_to(ROOT))) == []


@pytest.mark.parametrize(
    "path", package_files("hw_bridge"), ids=lambda p: str(p.relative_to(ROOT))
)
def test_hw_bridge_imports(path: Path) -> None:
    source = path.read_text(encoding="utf-8")
    assert hw_bridge_violations(source, str(path.relative_to(ROOT))) == []
