"""``carillon serve --workers N --redis URL``: N server processes on one port, sharing rooms.

The command binds the port (it holds it, not listening) and starts N ``carillon serve``
children that each listen on a socket of their own on that port (SO_REUSEPORT: the kernel
spreads new connections over them by their addresses), so a listener, teacher or performer
lands on any of them; through Redis each sees exactly what one
process would show (``server/app/cluster/``). The children sign and check invites with one
secret (``CARILLON_SECRET``, or one made here for the run), so a link works on every process.

It prints the first child's invites and ``ready`` once every child is ready, as one process
does. A child that dies (a crash, a ``kill -9``) is started again, after a pause that doubles
while it keeps dying young; its rooms meanwhile pass to another process when their lease runs
out. SIGINT or SIGTERM stops every child (SIGTERM, then SIGKILL past ``STOP_TIMEOUT_S``) and
exits with status 0. A child that fails before it is ready fails the whole command (status 2).
"""

from __future__ import annotations

import argparse
import functools
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from typing import Any

STOP_TIMEOUT_S = 10.0
RESTART_PAUSE_S = (0.5, 10.0)  # the first pause before a dead child is started again, the most
YOUNG_S = 30.0  # a child that dies younger than this doubles the next pause


def child_argv(args: argparse.Namespace, parser: argparse.ArgumentParser, port: int) -> list[str]:
    """The command line of one child: every option of ``args`` that differs from its default,
    written back, with the bound ``port`` shared (``--reuse-port``) instead of ``--workers``."""
    argv = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--reuse-port"]
    for action in parser._actions:  # (argparse keeps no raw argv: the options, read back)
        dest = action.dest
        if not action.option_strings or dest in ("help", "port", "workers", "reuse_port"):
            continue
        value = getattr(args, dest, action.default)
        if value == action.default or value is None:
            continue
        flag = action.option_strings[-1]
        if isinstance(action, argparse._StoreTrueAction):
            argv.append(flag)
        else:
            argv += [flag, str(value)]
    return argv


class _Child:
    """One child process, its stdout read on a thread: the lines before ``ready`` kept."""

    def __init__(self, argv: list[str], env: dict[str, str]) -> None:
        self.started = time.monotonic()
        from server.app.engine_process import die_with_parent

        self.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            bufsize=1,
            preexec_fn=functools.partial(die_with_parent, os.getpid()),  # none outlives it
        )
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.ended = threading.Event()
        threading.Thread(target=self._read, daemon=True, name=f"worker-{self.proc.pid}").start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if not self.ready.is_set():
                if line.strip() == "ready":
                    self.ready.set()
                else:
                    self.lines.append(line.rstrip("\n"))
        self.ended.set()


def supervise(args: argparse.Namespace, parser: argparse.ArgumentParser, sock: Any) -> int:
    """Run ``args.workers`` children on the port of ``sock`` (bound with SO_REUSEPORT, held
    here so that nothing else takes the port) until a signal."""
    from server.tools.report import CommandError

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("CARILLON_SECRET", secrets.token_urlsafe(32))
    argv = child_argv(args, parser, sock.getsockname()[1])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    children = [_Child(argv, env) for _ in range(args.workers)]
    try:
        for child in children:
            while not (child.ready.wait(0.1) or child.ended.is_set() or stop.is_set()):
                pass
            if stop.is_set():
                return 0
            if not child.ready.is_set():
                raise CommandError(
                    f"a worker exited with status {child.proc.wait()} before it was ready"
                )
        for line in children[0].lines:
            print(line, flush=True)
        print("ready", flush=True)
        pause = RESTART_PAUSE_S[0]
        while not stop.wait(0.2):
            for k, child in enumerate(children):
                code = child.proc.poll()
                if code is None:
                    continue
                young = time.monotonic() - child.started < YOUNG_S
                pause = min(2 * pause, RESTART_PAUSE_S[1]) if young else RESTART_PAUSE_S[0]
                print(
                    f"carillon: worker {child.proc.pid} exited with status {code}; "
                    f"starting another in {pause:.1f} s",
                    file=sys.stderr,
                    flush=True,
                )
                if stop.wait(pause):
                    break
                children[k] = _Child(argv, env)
        return 0
    finally:
        _stop(children)
        sock.close()


def _stop(children: list[_Child]) -> None:
    for child in children:
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for child in children:
        try:
            child.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.proc.kill()
            child.proc.wait()
