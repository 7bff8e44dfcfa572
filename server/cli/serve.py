"""``carillon serve``: a playable, listenable, watchable carillon on this machine.

    carillon serve [--host 127.0.0.1] [--port 8000] [--profile canberra] [--device URL]
                   [--device-bells 1,4,28,55] [--data-dir data] [--no-viser] [--no-realtime]
                   [--outbox-events 4096]
                   [--redis redis://HOST:PORT/DB [--redis-lease-s 3] [--workers N]]

Binds loopback unless told otherwise (and then warns that TLS should front it), spawns the
default room's engine (browser and MIDI input; ``--device`` adds a haptic actuator), starts
viser, prints one invite link per role, exactly ``performer: URL``, ``teacher: URL``,
``listener: URL``, ``editor: URL``, then ``ready`` once the engine answers over its link and
the app answers on its port. SIGINT or SIGTERM stops the engines, flushes any recording and
exits with status 0. Invite tokens are signed with a fresh secret each run, unless
``CARILLON_SECRET`` (16 characters or more) gives one: then links survive a restart.
``--redis``: the rooms are shared with the other processes given the same Redis
(``docs/scaling.md``); a Redis that does not answer at start: exit status 2, naming the URL.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import gc
import ipaddress
import logging
import os
import signal
import socket
import sys
from pathlib import Path
from typing import Any

from server.cli.common import positive_float

READY_TIMEOUT_S = 60.0  # a cold Numba cache compiles for a while; warm, it takes a few s


def add_parser(sub: Any) -> None:
    p = sub.add_parser("serve", help="serve the carillon: rooms, streams, pages, 3D view")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    p.add_argument("--port", type=int, default=8000, help="0 picks a free port")
    p.add_argument("--profile", default="canberra", help="the default room's profile")
    p.add_argument(
        "--device", help="haptic device: sim://NAME, serial:///dev/ttyACM0, udp://HOST:PORT"
    )
    p.add_argument(
        "--device-bells",
        default="1,4,28,55",
        help="the bells the device's batons play, in baton order",
    )
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path("data"),
        help="edited profiles and recordings (default ./data)",
    )
    p.add_argument("--no-viser", action="store_true", help="no 3D view")
    p.add_argument("--no-realtime", action="store_true", help="engines do not ask for SCHED_FIFO")
    p.add_argument(
        "--token-ttl-h", type=float, default=12.0, help="how long invite links stay valid (hours)"
    )
    p.add_argument(
        "--outbox-events",
        type=int,
        default=4096,
        help="strikes and other events a client may fall behind before it is cut off (close 4408)",
    )
    p.add_argument(
        "--redis",
        metavar="URL",
        help="share the rooms with other carillon serve processes through this Redis "
        "(redis://HOST:PORT/DB; docs/scaling.md)",
    )
    p.add_argument(
        "--redis-lease-s",
        type=positive_float,
        default=3.0,
        help="with --redis: a room's owner that stops renewing its lease loses the room after "
        "this many seconds (default 3)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="server processes sharing the port and, through --redis, the rooms (default 1)",
    )
    p.add_argument("--reuse-port", action="store_true", help=argparse.SUPPRESS)  # a worker's
    p.add_argument("--log-level", default="warning")
    p.set_defaults(run=run, serve_parser=p)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app.api_rooms import invites_for
    from server.tools.report import CommandError

    if not 0 <= args.port <= 65535:
        raise CommandError(f"--port must be within 0..65535, got {args.port}")
    if not _is_loopback(args.host):
        print(
            f"carillon: warning: serving on {args.host}, beyond this machine: put a TLS "
            f"proxy in front of it (tokens travel in the links)",
            file=sys.stderr,
            flush=True,
        )
    if not 16 <= args.outbox_events <= 1_000_000:
        raise CommandError(f"--outbox-events must be within 16..1000000, got {args.outbox_events}")
    if args.redis:
        from server.app.cluster import RedisUnreachable, check

        try:
            check(args.redis)
        except RedisUnreachable as e:
            raise CommandError(str(e)) from None
    secret = os.environ.get("CARILLON_SECRET") or None
    if secret is not None and len(secret) < 16:
        raise CommandError("CARILLON_SECRET must be at least 16 characters")
    if not 1 <= args.workers <= 64:
        raise CommandError(f"--workers must be within 1..64, got {args.workers}")
    if args.workers > 1 and not args.redis:
        raise CommandError("--workers above 1 needs --redis: the processes share rooms through it")
    try:
        sock = listening_socket(args.host, args.port, args.reuse_port or args.workers > 1)
    except OSError as e:
        raise CommandError(f"cannot bind {args.host}:{args.port}: {e.strerror}") from None
    if args.workers > 1:
        from server.cli.workers import supervise

        return supervise(args, args.serve_parser, sock)
    try:  # the app needs the bound port; a refusal before serving closes the socket
        app = _app(args, sock.getsockname()[1], secret)
    except BaseException:
        sock.close()
        raise
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    config = uvicorn.Config(
        app,
        log_level=args.log_level,
        ws_per_message_deflate=False,
        ws_max_size=1 << 20,
        ws_ping_interval=20.0,
        ws_ping_timeout=20.0,
        lifespan="on",
        timeout_graceful_shutdown=5,
    )
    server = uvicorn.Server(config)

    async def main() -> None:
        serving = asyncio.create_task(server.serve(sockets=[sock]))
        announced = asyncio.create_task(_announce(server, app, invites_for))
        done, _ = await asyncio.wait({serving, announced}, return_when=asyncio.FIRST_COMPLETED)
        if announced in done and announced.exception() is not None:
            server.should_exit = True
        await serving
        if announced.done() and announced.exception() is not None:
            raise announced.exception()  # type: ignore[misc]
        announced.cancel()

    # uvicorn handles SIGINT/SIGTERM (a graceful shutdown) and then re-raises the signal to
    # the handlers it found: let those be no-ops, so that a clean stop exits with status 0.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)
    asyncio.run(main())
    return 0


def _app(args: argparse.Namespace, port: int, secret: str | None) -> Any:
    """The app ``run`` serves on ``port``; a ``CommandError`` for a damaged file of the data
    directory or an unknown profile."""
    from server.app.app import create_app
    from server.app.settings import Settings
    from server.tools.report import CommandError

    settings = Settings(
        host=args.host,
        port=port,
        data_dir=args.data_dir,
        profile=args.profile,
        device=args.device,
        device_bells=args.device_bells,
        viser=not args.no_viser,
        realtime=not args.no_realtime,
        token_ttl_s=args.token_ttl_h * 3600,
        outbox_events=args.outbox_events,
        redis_url=args.redis,
        redis_lease_s=args.redis_lease_s,
    )
    if secret:
        settings = dataclasses.replace(settings, secret=secret)
    try:
        app = create_app(settings)
    except ValueError as e:  # a damaged file of the data dir (revoked.json): name it
        raise CommandError(str(e)) from None
    try:  # a bad profile is the user's mistake: say so before starting anything
        app.state.library.instrument(args.profile)
    except KeyError as e:
        raise CommandError(str(e.args[0]) if e.args else str(e)) from None
    return app


def listening_socket(host: str, port: int, reuse_port: bool = False) -> socket.socket:
    """The server's socket. IPPROTO_TCP is named: asyncio sets TCP_NODELAY only on sockets made
    so, and without it a strike written behind an unacknowledged state frame waits for the
    peer's delayed ACK (40 ms). ``reuse_port``: the workers of ``--workers`` each listen on a
    socket of their own on the one port, and the kernel spreads the connections over them."""
    sock = socket.socket(
        socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP
    )
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if reuse_port:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


async def _announce(server: Any, app: Any, invites_for: Any) -> None:
    """Print the invites and ``ready`` once the app listens and the default room's engine
    answers."""
    while not server.started:
        await asyncio.sleep(0.01)  # uvicorn sets a flag, it has no event to await
    settings = app.state.settings
    room = app.state.rooms.get(settings.default_room)
    await room.wait_ready(READY_TIMEOUT_S)
    # what start-up made lives as long as the server: out of the collector's sight, so that a
    # full collection during a performance has little to walk (100-250 ms here otherwise)
    gc.collect()
    gc.freeze()
    for role, url in invites_for(app, settings.default_room).items():
        print(f"{role}: {url}", flush=True)
    print("ready", flush=True)
