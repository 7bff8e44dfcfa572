"""The browsers' WebSocket: ``/ws/{room}?token=T``.

A connection is a small state machine: *authorising* (Origin, token, role, room: a refusal
closes with 4401/4403 and the reason), *welcomed* (the room's ``welcome`` and its current state
go first), then *live* until either side closes. Every message is size-limited, rate-limited
(a token bucket per connection), validated against ``server.app.messages`` and checked against the
role's permissions; a refused message gets an ``error`` back and changes nothing. Work a message
triggers is charged to its sender: a ``resync`` answer of n strikes costs ``1 + n / 64`` of the
bucket. One rule for every flood, whatever its messages: each message refused for the rate
takes one from a second bucket (``FLOOD_REFUSALS``, refilled ``FLOOD_FORGIVEN_PER_S``), and the
connection is closed (4429) when it is empty. A client that falls too far behind the strikes is
closed (4408) and resynchronises when it reconnects. A connection whose token is revoked
(``POST /api/rooms/{room}/invites/revoke``) or expires is closed (4401).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from server.app import messages as M
from server.app import wire
from server.app.auth import AuthError, Authority, Ending, Principal, authorize
from server.app.fanout import Outbox, TooSlow
from server.app.ratelimit import TokenBucket
from server.app.rooms import Room, RoomManager
from server.app.settings import Settings

log = logging.getLogger("carillon.streams")
router = APIRouter()

FLOOD_REFUSALS = 500  # messages refused for the rate before the connection closes ...
FLOOD_FORGIVEN_PER_S = 50.0  # ... less these a second (a flood over 250 a second is closed)
TOO_SLOW_CLOSE_S = 2.0  # then a too-slow client's connection is dropped with its buffers
RATE_ERRORS_EVERY_S = 1.0  # at most one rate-limit error a second (no echo amplification)


@router.websocket("/ws/{room}")
async def stream(websocket: WebSocket, room: str) -> None:
    settings: Settings = websocket.app.state.settings
    authority: Authority = websocket.app.state.authority
    rooms: RoomManager = websocket.app.state.rooms
    try:
        who = authorize(websocket, settings, authority, M.ROLES, room)
        await authority.confirm(who)  # (revoked by another process of a cluster)
    except AuthError as e:
        await _refuse(websocket, e.close_code, str(e))
        return
    the_room = await rooms.find(room)
    if the_room is None:
        await _refuse(websocket, M.CLOSE_CODES["no_room"], f"there is no room {room!r}")
        return
    await websocket.accept()
    outbox = Outbox(
        websocket.send_text,
        websocket.send_bytes,
        settings.outbox_events,
        M.STATE_BY_DEFAULT[who.role],
        wire.raw_writer(websocket.scope),
        settings.outbox_bytes,
    )
    client = the_room.join(who, outbox)
    sender = asyncio.create_task(outbox.run(), name=f"send-{who.role}")
    receiver = asyncio.create_task(_receive(websocket, the_room, client.who, outbox, settings))
    ended = Ending()
    ending = asyncio.create_task(ended.wait())
    try:
        with authority.watching(who, ended.revoked, ended.expired):
            done, _ = await asyncio.wait(
                {sender, receiver, ending}, return_when=asyncio.FIRST_COMPLETED
            )
        if ending in done:
            the_room.leave(client)  # nothing more for an invite that no longer holds
            await _close(websocket, M.CLOSE_CODES["unauthorised"], ending.result())
        elif sender in done and isinstance(sender.exception(), TooSlow):
            the_room.leave(client)  # off the fan-out at once, not when the close is written
            try:  # a client that stopped reading cannot take the close frame either
                await asyncio.wait_for(
                    _close(
                        websocket,
                        M.CLOSE_CODES["too_slow"],
                        f"too slow: {sender.exception()}; reconnect and resync",
                    ),
                    TOO_SLOW_CLOSE_S,
                )
            except TimeoutError:
                wire.abort(websocket.scope)
        elif receiver in done and isinstance(receiver.exception(), _Flooding):
            await _close(websocket, M.CLOSE_CODES["flooding"], "flooding: too many messages")
        elif sender in done and outbox.closed:
            code, reason = outbox.close_with or (M.CLOSE_CODES["shutdown"], "the room was closed")
            await _close(websocket, code, reason)
    finally:
        if client in the_room.clients:
            the_room.leave(client)
        for task in (sender, receiver, ending):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task


class _Flooding(Exception):
    pass


async def _receive(
    ws: WebSocket, room: Room, who: Principal, outbox: Outbox, settings: Settings
) -> None:
    bucket = TokenBucket(settings.rate_per_s, settings.rate_burst)
    flood = TokenBucket(FLOOD_FORGIVEN_PER_S, FLOOD_REFUSALS)
    last_rate_error = 0.0
    while True:
        try:
            event = await ws.receive()
        except WebSocketDisconnect:
            return
        if event["type"] == "websocket.disconnect":
            return
        if not bucket.take():
            if not flood.take():
                raise _Flooding()
            now = time.monotonic()
            if now - last_rate_error >= RATE_ERRORS_EVERY_S:
                last_rate_error = now
                outbox.event(
                    M.dumps(
                        M.Error(
                            message=(
                                f"rate limit: at most {settings.rate_per_s:g} messages a second "
                                f"(bursts of {settings.rate_burst}); messages are being dropped"
                            )
                        )
                    )
                )
            continue
        text = event.get("text")
        if text is None:
            outbox.event(M.dumps(M.Error(message="binary messages are not accepted from browsers")))
            continue
        try:
            msg = M.parse(text, who.role)
        except M.MessageError as e:
            outbox.event(M.dumps(M.Error(message=str(e), in_reply_to=_type_of(text))))
            continue
        if msg.type == "subscribe":
            outbox.wants_state = msg.state
            if msg.state and room.latest_state is not None:
                outbox.state(room.latest_state)
            continue
        if msg.type == "resync":
            page, n = room.resync(msg.from_seq)
            bucket.charge(n / M.RESYNC_STRIKES_PER_TOKEN)
            outbox.event(page)
            continue
        try:
            reply = await room.command(who, msg)
        except Exception as e:  # the room must survive whatever a message provokes
            log.exception("room %s: %s failed", room.id, msg.type)
            reply = M.Error(
                message=f"{msg.type}: failed inside the server: {e}", in_reply_to=msg.type
            )
        if reply is not None:
            outbox.event(M.dumps(reply))


def _type_of(text: str) -> str | None:
    import json

    try:
        raw = json.loads(text)
    except (ValueError, RecursionError):
        return None
    kind = raw.get("type") if isinstance(raw, dict) else None
    return kind[:40] if isinstance(kind, str) else None


async def _refuse(ws: WebSocket, code: int, reason: str) -> None:
    """Accept, then close with the code and reason: a page can read why (a refused handshake
    would only show it an anonymous failure)."""
    await ws.accept()
    await _close(ws, code, reason)


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    with contextlib.suppress(Exception):
        await ws.close(code, reason[:120])
