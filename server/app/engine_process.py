"""A room's engine as a child process (``carillon engine``), kept running.

The server writes the room's profile to a file, starts ``python -m server engine --profile FILE
--server LINK`` (the link token in the environment, not on the command line where ``ps``
shows it) in its own session (Ctrl-C reaches the server, which stops the engine in order; the
engine is told to die with the server) and reads its standard output until ``ready``. If the
engine exits while the room is open it is started again (after 0.2 s, then longer if it keeps
failing); the room's strike numbering runs on. ``stop`` sends SIGTERM, waits, and kills what
does not stop.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import os
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("carillon.engine")

RESTART_DELAYS_S = (0.2, 0.5, 1.0, 2.0, 5.0)


@dataclass
class EngineSpec:
    profile_path: Path
    link_url: str
    token: str
    device: str | None = None
    device_bells: str = "1,4,28,55"
    realtime: bool = True
    extra_args: list[str] = field(default_factory=list)

    def argv(self) -> list[str]:
        argv = [
            sys.executable,
            "-m",
            "server",
            "engine",
            "--profile",
            str(self.profile_path),
            "--server",
            self.link_url,
            "--midi-in",
            "auto",
        ]
        if self.device:
            argv += ["--device", self.device, "--device-bells", self.device_bells]
        if not self.realtime:
            argv.append("--no-realtime")
        return argv + self.extra_args


class EngineProcess:
    """Start, watch and restart one engine process."""

    def __init__(self, name: str, spec: EngineSpec) -> None:
        self.name = name
        self.spec = spec
        self.ready = asyncio.Event()
        self.spawned = asyncio.Event()  # its first process exists (it may not be ready yet)
        self.starts = 0
        self.exits: list[int] = []
        self.proc: asyncio.subprocess.Process | None = None
        self._stopping = False
        self._task: asyncio.Task[None] | None = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def start(self) -> None:
        self._task = asyncio.create_task(self._keep_running(), name=f"engine-{self.name}")

    async def wait_ready(self, timeout_s: float) -> None:
        await asyncio.wait_for(self.ready.wait(), timeout_s)

    async def restart(self) -> None:
        """Stop the present process; the watcher starts a new one (with the spec as it is)."""
        proc = self.proc
        if proc is not None and proc.returncode is None:
            self.ready.clear()
            await _terminate(proc)

    async def stop(self) -> None:
        self._stopping = True
        if self.proc is not None and self.proc.returncode is None:
            await _terminate(self.proc)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    async def _keep_running(self) -> None:
        failures = 0
        while not self._stopping:
            env = {**os.environ, "CARILLON_LINK_TOKEN": self.spec.token}
            try:
                self.proc = await asyncio.create_subprocess_exec(
                    *self.spec.argv(),
                    stdin=asyncio.subprocess.DEVNULL,
                    stdout=asyncio.subprocess.PIPE,
                    env=env,
                    start_new_session=True,
                    preexec_fn=functools.partial(die_with_parent, os.getpid()),
                )
            finally:  # (a failure to start is the room's wait_ready's to report)
                self.spawned.set()
            self.starts += 1
            was_ready = await self._read(self.proc)
            code = await self.proc.wait()
            self.exits.append(code)
            self.ready.clear()
            if self._stopping:
                return
            failures = 0 if was_ready else failures + 1
            delay = RESTART_DELAYS_S[min(failures, len(RESTART_DELAYS_S) - 1)]
            log.warning(
                "engine %s exited (%d); starting it again in %.1f s", self.name, code, delay
            )
            await asyncio.sleep(delay)  # back-off between restarts, not synchronisation

    async def _read(self, proc: asyncio.subprocess.Process) -> bool:
        assert proc.stdout is not None
        was_ready = False
        async for raw in proc.stdout:
            line = raw.decode(errors="replace").rstrip()
            if line == "ready":
                was_ready = True
                self.ready.set()
            else:
                log.debug("engine %s: %s", self.name, line)
        return was_ready


def die_with_parent(server_pid: int) -> None:
    """In the child before exec: SIGTERM it if the server dies (even by SIGKILL), so no engine
    is left running without its server (Linux; elsewhere the link's back-off just spins). A
    server that died between the fork and this call sends nothing: then the child ends here."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != server_pid:
        os._exit(1)


async def _terminate(proc: asyncio.subprocess.Process, grace_s: float = 5.0) -> None:
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGTERM)
    try:
        await asyncio.wait_for(proc.wait(), grace_s)
    except TimeoutError:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()
