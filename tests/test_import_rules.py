"""Architectural import rules, checked by parsing source (never importing it).

* ``dynamics`` is pure numerics: it may import only a small allowlist and does no I/O.
* ``hw_bridge`` may import only the standard library, ``serial`` (pyserial), ``numpy`` (the
  device host hands the engine arrays) and itself; it must not reach into the rest of the project.
* ``server`` is split by process: see "the processes and the module graph" below.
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
HW_BRIDGE_ALLOWED_EXTRA = frozenset({"serial", "numpy", "hw_bridge"})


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
    assert hw_bridge_violations("import scipy")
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


@pytest.mark.parametrize("path", package_files("dynamics"), ids=lambda p: str(p.relative_to(ROOT)))
def test_dynamics_imports_and_no_io(path: Path) -> None:
    source = path.read_text(encoding="utf-8")
    assert dynamics_violations(source, str(path.relative_to(ROOT))) == []


@pytest.mark.parametrize("path", package_files("hw_bridge"), ids=lambda p: str(p.relative_to(ROOT)))
def test_hw_bridge_imports(path: Path) -> None:
    source = path.read_text(encoding="utf-8")
    assert hw_bridge_violations(source, str(path.relative_to(ROOT))) == []


# --- the processes and the module graph -------------------------------------------------------
#
# server/ is split by the process a line runs in (docs/protocol.md, README "What is here"):
# the web server (server.app), the real-time engine (server.engine), the link between them
# (server.link, the only thing both import), the bells' sound (server.sound), and the people's
# entry points: the command line (server.cli), the benchmarks (server.bench) and the tools
# (server.tools). Nothing of the product imports those three: the command line may import
# everything, the benchmarks and tools each other and the product.

GRAPH_PACKAGES = ("dynamics", "hw_bridge", "profiles", "server")
ENTRY_POINTS = ("server.cli", "server.bench", "server.tools")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def module_graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """Each module's imports of other modules in ``sources`` (``name -> (source, is_package)``).

    Every import counts, at the top or deferred into a function: a deferred import does not
    make a cycle go away. ``from a import b`` is an edge to ``a.b`` when that is a module.
    """
    graph: dict[str, set[str]] = {name: set() for name in sources}

    def known(name: str) -> str | None:
        while name and name not in sources:
            name = name.rpartition(".")[0]
        return name or None

    for name, (source, is_package) in sources.items():
        for node in ast.walk(ast.parse(source)):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, is_package, node)
                targets = [f"{base}.{alias.name}" for alias in node.names]
            for target in targets:
                found = known(target)
                if found is not None and found != name:
                    graph[name].add(found)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def _in(module: str, package: str | tuple[str, ...]) -> bool:
    packages = (package,) if isinstance(package, str) else package
    return any(module == p or module.startswith(p + ".") for p in packages)


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    problems: list[str] = []
    for importer, targets in sorted(graph.items()):
        for target in sorted(targets):
            edge = f"{importer} imports {target}"
            if _in(importer, "server.app") and _in(target, "server.engine"):
                problems.append(f"{edge}: the web server never imports the engine")
            if _in(importer, "server.engine") and _in(target, "server.app"):
                problems.append(f"{edge}: the engine never imports the web server")
            if (
                _in(importer, "server.link")
                and _in(target, "server")
                and not _in(target, "server.link")
            ):
                problems.append(f"{edge}: the link imports nothing of either process")
            if _in(importer, "server.sound") and any(
                _in(target, p) for p in ("server.app", "server.engine")
            ):
                problems.append(f"{edge}: the sound model belongs to no process")
            if _in(target, "server.cli") and not _in(importer, ("server.cli", "server.__main__")):
                problems.append(f"{edge}: nothing imports the command line")
            if any(_in(target, p) for p in ENTRY_POINTS[1:]) and not any(
                _in(importer, p) for p in ENTRY_POINTS
            ):
                problems.append(f"{edge}: nothing of the product imports the benchmarks or tools")
    return problems


def project_sources() -> dict[str, tuple[str, bool]]:
    sources: dict[str, tuple[str, bool]] = {}
    for package in GRAPH_PACKAGES:
        for path in package_files(package):
            sources[_module_name(path)] = (
                path.read_text(encoding="utf-8"),
                path.name == "__init__.py",
            )
    return sources


def test_the_graph_checks_can_fail() -> None:
    cyclic = {
        "server.app.a": ("from server.app import b\n", False),
        "server.app.b": ("def f():\n    from .c import x\n", False),
        "server.app.c": ("import server.app.a\n", False),
        "server.engine.e": ("from server.app.a import thing\n", False),
        "server.cli.command": ("from server.bench import loop\n", False),
        "server.bench.loop": ("from server.cli.command import table\n", False),
    }
    graph = module_graph(cyclic)
    assert find_cycle(graph) == ["server.app.a", "server.app.b", "server.app.c", "server.app.a"]
    problems = layer_violations(graph)
    assert any("the engine never imports the web server" in p for p in problems)
    assert any("server.bench.loop imports server.cli.command" in p for p in problems)
    assert not any(p.startswith("server.cli.command") for p in problems)
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle_in_the_project() -> None:
    cycle = find_cycle(module_graph(project_sources()))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_tree_shows_the_processes() -> None:
    graph = module_graph(project_sources())
    assert {"server.app.app", "server.engine.core", "server.link.protocol"} <= graph.keys()
    assert layer_violations(graph) == []
