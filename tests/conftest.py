"""Fixtures shared across the suite: the shipped instruments and their parameters, and one real
``carillon serve`` per module that asks for ``served``."""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
import pytest

import profiles
from server.tools.serve_process import ServeProcess
from tests.server.serving import serving

# pytest-xdist gives out whole files, in the order they were collected. The browser's files come
# first: their Chromium and server are package-scoped (Playwright's sync API keeps an event loop
# running on the thread while it is open, which no later asyncio.run could share), and a worker
# that has moved on to other files is given no browser file again, so each worker starts them
# once. Within each part, the longest files first (docs/benchmarks.md, "make test"): one of them
# left to the end would keep one worker busy while the other has nothing left to do.
LONGEST_FIRST = (
    "tests/browser/test_network_lights.py",
    "tests/browser/test_view3d.py",
    "tests/browser/test_player.py",
    "tests/browser/test_listener.py",
    "tests/browser/test_editor.py",
    "tests/browser/test_teacher.py",
    "tests/browser/test_csp_live.py",
    "tests/browser/test_sound_parity.py",
    "tests/server/test_serve_recording.py",
    "tests/server/test_bench_loop.py",
    "tests/server/test_engine.py",
    "tests/server/test_serve.py",
    "tests/server/test_faults.py",
    "tests/server/test_disk_full.py",
    "tests/server/test_bench_fanout.py",
    "tests/server/test_bench_sound.py",
    "tests/server/test_soak.py",
    "tests/server/test_device_faults.py",
    "tests/server/test_rooms_inprocess.py",
    "tests/server/test_trust.py",
)


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist, the controller compiles (or loads from Numba's cache) the engine's
    kernels once before the workers start: on a fresh clone each worker and each engine child
    started in the first minute would otherwise compile the same kernels side by side, some
    14 s of a core each."""
    workers = config.getoption("numprocesses", None)
    if hasattr(config, "workerinput") or not workers or os.environ.get("NUMBA_DISABLE_JIT"):
        return
    from server.engine.core import Engine, EngineConfig

    Engine(profiles.load("canberra"), EngineConfig(realtime=False)).warm_up()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}

    def order(item: pytest.Item) -> tuple[bool, int]:
        path = item.nodeid.partition("::")[0]
        return not path.startswith("tests/browser/"), rank.get(path, len(rank))

    items.sort(key=order)


@pytest.fixture(scope="module")
def served(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServeProcess]:
    """A real ``carillon serve`` for the module's tests (those of the process itself: most run
    the app in process, ``tests/server/inprocess.py``), in a data folder of its own, with its
    engine child, without viser and SCHED_FIFO. At the end its stderr must hold no traceback."""
    name = request.module.__name__.rpartition(".")[2].removeprefix("test_")
    with serving(tmp_path_factory.mktemp(name)) as s:
        yield s


@pytest.fixture(scope="session")
def canberra() -> profiles.Instrument:
    return profiles.load("canberra")


@pytest.fixture(scope="session")
def loughborough() -> profiles.Instrument:
    return profiles.load("loughborough")


@pytest.fixture(scope="session")
def canberra_params(canberra: profiles.Instrument) -> np.ndarray:
    """``(N_PARAMS, 55)`` parameters of the Canberra carillon (read-only: copy before editing)."""
    params = np.ascontiguousarray(profiles.to_params(canberra), dtype=np.float64)
    params.setflags(write=False)
    return params


@pytest.fixture(scope="session")
def canberra_slice(canberra_params: np.ndarray) -> np.ndarray:
    """Bells 1 (forward spring), 28 (no spring) and 55 (return spring): small enough for the
    pure-Python pass under ``NUMBA_DISABLE_JIT=1``."""
    params = np.ascontiguousarray(canberra_params[:, [0, 27, 54]])
    params.setflags(write=False)
    return params
