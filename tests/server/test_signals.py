"""Signals stop the engine and the simulated device at once, in order, with status 0: Ctrl-C,
and a burst of SIGTERMs.

An engine whose server was SIGKILLed once received two SIGTERMs and hung for good: its handler
called ``Event.set`` inside another call of it (``server/engine/signals.py``). Real processes, real
signals, as many as the kernel will queue while the first is being handled.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

import pytest

from server.engine.signals import stop_on_signals

COMMANDS = {
    "engine": ["engine", "--profile", "canberra", "--no-realtime", "--seconds", "60"],
    "device-sim": ["device-sim", "--udp", "0", "--seconds", "60"],
}


def until_ready(proc: subprocess.Popen[str], name: str) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:  # until it says ready (a cold Numba cache compiles first)
        if line.strip() == "ready":
            return
    raise AssertionError(f"{name} exited ({proc.wait()}) before ready")


@pytest.mark.parametrize(
    ("name", "sig", "count"),
    [
        ("device-sim", signal.SIGINT, 1),  # Ctrl-C
        ("device-sim", signal.SIGTERM, 200),
        ("engine", signal.SIGINT, 1),
        ("engine", signal.SIGTERM, 200),
    ],
)
def test_signals_stop_it_at_once_and_cleanly(name: str, sig: signal.Signals, count: int) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "server", *COMMANDS[name]], stdout=subprocess.PIPE, text=True
    )
    try:
        until_ready(proc, name)
        for _ in range(count):
            proc.send_signal(sig)
        # (a hung process fails here, not for ever; 60 s: stopped by --seconds, not the signal)
        rest, _ = proc.communicate(timeout=30.0)
        assert proc.returncode == 0, rest
        said = rest.strip().splitlines()
        assert said and (
            said[-1].startswith('{"type": "summary"')
            if name == "engine"
            else said[-1].startswith("stopped: ")
        ), rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


def test_sigusr1_prints_the_engines_threads_and_it_plays_on() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "server", *COMMANDS["engine"]],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        until_ready(proc, "engine")
        proc.send_signal(signal.SIGUSR1)  # what a stuck engine is doing: every thread's stack
        assert proc.stderr is not None
        stacks = []
        for line in proc.stderr:  # the main thread's stack comes last, innermost first
            stacks.append(line)
            if "_run_module_as_main" in line:
                break
        assert proc.poll() is None, "SIGUSR1 ended the engine"
        text = "".join(stacks)
        assert "Current thread" in text and "cli/engine.py" in text, text
        assert "in watch" in text, text  # the other threads too (here, the signal watcher)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=30.0)
        assert proc.returncode == 0 and rest.strip().splitlines()[-1].startswith(
            '{"type": "summary"'
        ), rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()


def test_off_the_main_thread_nothing_is_installed() -> None:
    before = signal.getsignal(signal.SIGTERM)
    seen: list[object] = []

    def elsewhere() -> None:
        with stop_on_signals(lambda: None):
            seen.append(signal.getsignal(signal.SIGTERM))

    t = threading.Thread(target=elsewhere)
    t.start()
    t.join(5.0)
    assert seen == [before]


def test_a_signal_that_lands_while_the_stop_is_busy_does_not_deadlock() -> None:
    """The hazard itself: the signal handled while this (the main) thread holds a lock that
    ``stop`` needs, as an interrupted ``Event.wait`` holds the Event's. A handler calling
    ``stop`` would wait on its own thread; here ``stop`` runs on the watcher and waits its
    turn."""
    lock = threading.Lock()
    stopped = threading.Event()
    refused: list[str] = []

    def stop() -> None:
        if not lock.acquire(timeout=2.0):
            refused.append(threading.current_thread().name)
            return
        try:
            stopped.set()
        finally:
            lock.release()

    with stop_on_signals(stop):
        with lock:
            signal.raise_signal(signal.SIGTERM)  # handled here, before this line returns
            assert not stopped.is_set()
        assert stopped.wait(5.0)
    assert refused == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # put back as it was
