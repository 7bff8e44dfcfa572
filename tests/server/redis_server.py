"""A real ``redis-server`` for the tests of rooms shared by several processes: on a free
loopback port, in a temporary directory, with nothing saved; ready once it answers PING (its
socket polled, no fixed sleep), stopped at the end. ``RedisServer`` can be killed (SIGKILL) and
started again on the same port, as an outage does (empty again: nothing was saved)."""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

REDIS_SERVER = "/usr/bin/redis-server"
START_TIMEOUT_S = 20.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def answers_ping(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0) as s:
            s.sendall(b"PING\r\n")
            return s.recv(16).startswith(b"+PONG")
    except OSError:
        return False


class RedisServer:
    """One ``redis-server`` on a port of its own, which stays its across restarts."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.starts = 0
        self._proc: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    def start(self) -> None:
        """Started (again), once it answers PING."""
        assert self._proc is None, "already running"
        self.starts += 1
        log_path = self.tmp / f"redis-server-{self.starts}.log"
        self._log = log_path.open("wb")
        self._proc = subprocess.Popen(
            [
                REDIS_SERVER,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--dir",
                str(self.tmp),
                "--save",
                "",
                "--appendonly",
                "no",
            ],
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while not answers_ping(self.port):
            assert self._proc.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline, "redis-server did not answer PING"
            time.sleep(0.01)  # polling the socket: the server has no event to await

    def kill(self) -> None:
        """SIGKILL: gone at once, nothing kept."""
        assert self._proc is not None, "not running"
        self._proc.kill()
        self._proc.wait(10.0)
        self._closed()

    def stop(self) -> None:
        if self._proc is None:
            return
        self._proc.terminate()
        try:
            self._proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._closed()

    def _closed(self) -> None:
        self._proc = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> RedisServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@contextmanager
def redis_server(tmp: Path) -> Iterator[str]:
    """A running ``redis-server``'s URL (``redis://127.0.0.1:PORT/0``)."""
    with RedisServer(tmp) as server:
        yield server.url
