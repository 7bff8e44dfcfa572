"""What the tests of a real ``carillon serve`` share: the suite's secret, a role's connection,
a key played as a browser plays it, and the process itself (the ``served`` fixture of
``tests/conftest.py`` starts one per module)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from server.tools.serve_process import ServeProcess

from .wsclient import Peer

SECRET = "test-secret-of-this-suite-0123456789"


def peer(s: ServeProcess, role: str, room: str = "main") -> Peer:
    return Peer(s.ws_url(role, room), s.origin)


def play(performer: Peer, bell: int, velocity: int = 100) -> None:
    """A clavier key, as a browser sends it: the bell's written key as a MIDI note."""
    bells = performer.wait_for("welcome")["instrument"]["bells"]
    key = next(b["key_midi"] for b in bells if b["bell"] == bell)
    performer.send({"type": "note", "key": key, "velocity": velocity})


def tracebacks(s: ServeProcess) -> list[str]:
    return [line for line in s.stderr_lines if "Traceback" in line]


@contextmanager
def serving(
    data: Path, *, viser: bool = False, secret: str = SECRET, clean_stderr: bool = True
) -> Iterator[ServeProcess]:
    """A real ``carillon serve`` (its engine child, no SCHED_FIFO; the 3D view only if asked) on
    a free loopback port; with ``clean_stderr``, its stderr must hold no traceback at the end."""
    flags = ["--no-realtime"] if viser else ["--no-realtime", "--no-viser"]
    with ServeProcess(data, *flags, secret=secret) as s:
        yield s
    if clean_stderr:
        assert not tracebacks(s), s.stderr_lines[-40:]
