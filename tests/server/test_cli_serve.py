"""``carillon serve``'s own pieces: its socket and its refusals."""

from __future__ import annotations

import asyncio
import socket

from server.cli import main
from server.cli.serve import listening_socket


def test_connections_it_accepts_send_without_nagle() -> None:
    """A strike must not wait behind an unacknowledged state frame for a delayed ACK."""
    sock = listening_socket("127.0.0.1", 0)
    port = sock.getsockname()[1]
    seen: list[int] = []

    async def main_() -> None:
        accepted = asyncio.Event()

        def on_connect(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            peer = writer.get_extra_info("socket")
            seen.append(peer.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            writer.close()
            accepted.set()

        server = await asyncio.start_server(on_connect, sock=sock)
        _, w = await asyncio.open_connection("127.0.0.1", port)
        await asyncio.wait_for(accepted.wait(), 5.0)
        w.close()
        server.close()
        await server.wait_closed()

    asyncio.run(main_())
    assert seen and seen[0] != 0


def test_a_port_in_use_is_a_clear_error(capsys: object) -> None:
    taken = listening_socket("127.0.0.1", 0)
    taken.listen()
    try:
        port = taken.getsockname()[1]
        assert main(["serve", "--port", str(port), "--no-viser"]) == 2
    finally:
        taken.close()
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert f"cannot bind 127.0.0.1:{port}" in err
