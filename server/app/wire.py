"""A strike framed once, written to every listener's socket as the same bytes.

Fanning one strike out to a thousand clients through starlette → uvicorn → websockets costs
about 17–20 µs a client (each client's copy is encoded and framed again); writing a frame made
once straight to each connection's transport costs about 8 µs, nearly all of it the kernel's
(docs/benchmarks.md). ``capture_send`` (ASGI middleware) keeps the server's own ``send`` of
each WebSocket in its scope; ``raw_writer`` turns it into a writer of pre-made frames when, and
only while, that is safe: uvicorn's websockets-sansio connection, open, no extension
negotiated (no deflate: a frame's bytes are the same for everyone), its transport not paused.
Otherwise the writer declines and the message takes the normal path, so order and
back-pressure hold: a frame is written raw only when the normal path would have written it at
once too.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from websockets.frames import Frame, Opcode

SCOPE_KEY = "carillon.asgi_send"
RawWrite = Callable[[bytes], bool]


def text_frame(text: str) -> bytes:
    """An unmasked, unfragmented server → client text frame."""
    return Frame(Opcode.TEXT, text.encode()).serialize(mask=False, extensions=[])


class capture_send:
    """ASGI middleware: puts the server's ``send`` of each WebSocket into its scope."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "websocket":
            scope[SCOPE_KEY] = send
        await self.app(scope, receive, send)


def raw_writer(scope: Any) -> RawWrite | None:
    """A writer of pre-made frames for this connection, or None where it cannot be one."""
    send = scope.get(SCOPE_KEY)
    proto = getattr(send, "__self__", None)
    needed = ("transport", "conn", "writable", "disconnected", "close_sent")
    if proto is None or not all(hasattr(proto, a) for a in needed):
        return None  # another server or WebSocket implementation: the normal path only

    def write(frame: bytes) -> bool:
        if (
            proto.disconnected
            or proto.close_sent
            or not proto.writable.is_set()
            or proto.conn.extensions
            or proto.transport.is_closing()
        ):
            return False
        proto.transport.write(frame)
        return True

    return write


def abort(scope: Any) -> bool:
    """Drop this WebSocket's connection at once, with whatever its buffers hold (a client that
    stopped reading: even a close frame cannot reach it); False where it cannot be done."""
    transport = getattr(getattr(scope.get(SCOPE_KEY), "__self__", None), "transport", None)
    if transport is None or not hasattr(transport, "abort"):
        return False
    transport.abort()
    return True
