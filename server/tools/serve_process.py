"""``carillon serve`` as a child process, for benches and tests: start it on a free loopback
port, read its invite links, wait for ``ready``, stop it (SIGTERM, or SIGKILL for fault tests).
"""

from __future__ import annotations

import os
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

ROLES = ("performer", "teacher", "listener", "editor")


class ServeProcess:
    def __init__(
        self,
        data_dir: Path,
        *extra: str,
        secret: str | None = None,
        ready_timeout_s: float = 120.0,
        file_size_limit: int | None = None,
    ) -> None:
        """``file_size_limit``: RLIMIT_FSIZE (bytes) for the server, so a larger write fails
        with EFBIG (Python ignores SIGXFSZ): a full disk for fault tests without root."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if secret is not None:
            env["CARILLON_SECRET"] = secret
        self.data_dir = data_dir
        self.argv = [
            sys.executable,
            "-m",
            "server",
            "serve",
            "--port",
            "0",
            "--data-dir",
            str(data_dir),
            *extra,
        ]

        def limit() -> None:
            if file_size_limit is not None:
                resource.setrlimit(resource.RLIMIT_FSIZE, (file_size_limit, file_size_limit))

        self.proc = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            preexec_fn=limit,
        )
        self.invites: dict[str, str] = {}
        self.lines: list[str] = []
        self.stderr_lines: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._readers = [
            threading.Thread(target=self._pump, args=(self.proc.stdout, self._lines), daemon=True),
            threading.Thread(target=self._drain_stderr, daemon=True),
        ]
        for reader in self._readers:
            reader.start()
        self.started_at = time.monotonic()
        self.ready_after_s = self._wait_ready(ready_timeout_s)

    def _pump(self, stream: Any, out: queue.Queue[str | None]) -> None:
        with stream:  # closed by its reader at the end (closing it under a read would block)
            for line in stream:
                out.put(line.rstrip("\n"))
        out.put(None)

    def _drain_stderr(self) -> None:
        assert self.proc.stderr is not None
        with self.proc.stderr:
            for line in self.proc.stderr:
                self.stderr_lines.append(line.rstrip("\n"))

    def _wait_ready(self, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.kill()
                raise TimeoutError(
                    f"carillon serve not ready in {timeout_s:g} s; "
                    f"stderr: {self.stderr_lines[-20:]}"
                ) from None
            if line is None:
                raise RuntimeError(
                    f"carillon serve exited ({self.proc.wait()}): {self.stderr_lines[-20:]}"
                )
            self.lines.append(line)
            role, _, url = line.partition(": ")
            if role in ROLES and url:
                self.invites[role] = url
            if line == "ready":
                return time.monotonic() - self.started_at

    @property
    def base_url(self) -> str:
        u = urlparse(self.invites["listener"])
        return f"{u.scheme}://{u.netloc}"

    @property
    def origin(self) -> str:
        return self.base_url

    def token(self, role: str) -> str:
        return parse_qs(urlparse(self.invites[role]).query)["token"][0]

    def ws_url(self, role: str, room: str = "main") -> str:
        u = urlparse(self.invites[role])
        return f"ws://{u.netloc}/ws/{room}?token={self.token(role)}"

    def stop(self, timeout_s: float = 20.0, sig: int = signal.SIGTERM) -> int:
        """SIGTERM (or ``sig``: SIGINT is Ctrl-C); the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        self._close_pipes()
        return code

    def kill(self) -> None:
        """SIGKILL: nothing is flushed, nothing is stopped in order."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._close_pipes()

    def _close_pipes(self, timeout_s: float = 15.0) -> None:
        """Wait for the readers to reach the end of the process's output. Its children (the
        engines) share its stderr: one still holding it after the server ended is an engine
        that outlived its server, which must not happen (PR_SET_PDEATHSIG), so this says so
        rather than wait for ever."""
        deadline = time.monotonic() + timeout_s
        for reader in self._readers:
            reader.join(max(0.0, deadline - time.monotonic()))
        if any(r.is_alive() for r in self._readers):
            raise RuntimeError(
                f"carillon serve ended ({self.proc.returncode}) but its output "
                f"is still held open {timeout_s:g} s later: a child process "
                "(an engine?) outlived it"
            )

    def __enter__(self) -> ServeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
