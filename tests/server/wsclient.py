"""A browser stand-in for tests: one WebSocket to a room, everything it receives collected on a
thread, with waits on conditions (never sleeps)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect


class Peer:
    def __init__(self, url: str, origin: str | None) -> None:
        self.ws: ClientConnection = connect(
            url,
            origin=origin,  # type: ignore[arg-type]
            compression=None,
            open_timeout=10,
            max_size=2**22,
        )
        self.messages: list[dict[str, Any]] = []
        self.frames: list[bytes] = []
        self.close_code: int | None = None
        self.close_reason: str | None = None
        self.closed = threading.Event()
        self.changed = threading.Condition()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for raw in self.ws:
                with self.changed:
                    if isinstance(raw, bytes):
                        self.frames.append(raw)
                    else:
                        self.messages.append(json.loads(raw))
                    self.changed.notify_all()
        except ConnectionClosed:
            pass
        finally:
            with self.changed:
                rcvd = self.ws.protocol.close_rcvd
                self.close_code = rcvd.code if rcvd else None
                self.close_reason = rcvd.reason if rcvd else None
                self.closed.set()
                self.changed.notify_all()

    def send(self, msg: dict[str, Any] | str) -> None:
        self.ws.send(msg if isinstance(msg, str) else json.dumps(msg))

    def of(self, kind: str) -> list[dict[str, Any]]:
        with self.changed:
            return [m for m in self.messages if m["type"] == kind]

    def wait(self, predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        with self.changed:
            return self.changed.wait_for(predicate, timeout_s)

    def wait_for(
        self,
        kind: str,
        where: Callable[[dict[str, Any]], bool] = lambda m: True,
        timeout_s: float = 10.0,
    ) -> dict[str, Any]:
        found: list[dict[str, Any]] = []

        def seen() -> bool:
            found[:] = [m for m in self.messages if m["type"] == kind and where(m)]
            return bool(found) or self.closed.is_set()

        with self.changed:
            self.changed.wait_for(seen, timeout_s)
        if not found:
            raise AssertionError(
                f"no {kind!r} within {timeout_s} s; got "
                f"{[m['type'] for m in self.messages][-20:]}, "
                f"closed {self.close_code} {self.close_reason}"
            )
        return found[0]

    def round_trip(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """A ping answered: everything this client sent before was handled."""
        ident = int(time.monotonic_ns() % 2**52)
        self.send({"type": "ping", "id": ident, "client_t": 0.0})
        return self.wait_for("pong", lambda m: m["id"] == ident, timeout_s)

    def wait_closed(self, timeout_s: float = 10.0) -> int | None:
        self.closed.wait(timeout_s)
        return self.close_code

    def close(self) -> None:
        self.ws.close()
        self._thread.join(5.0)
