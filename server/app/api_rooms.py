"""REST for rooms and invites: ``/api/rooms``.

A room is one instrument with its own engine. Performers and editors may open a new room
(the answer carries its invite links); anyone in a room may see it.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from server.app.auth import ROLES, AuthError, Authority, Principal, require, revocation_key
from server.app.rooms import ROOM_ID, RoomExists, RoomManager
from server.link.protocol import jsonable

router = APIRouter(prefix="/api/rooms", tags=["rooms"])

PAGES = {"performer": "play", "teacher": "teach", "listener": "listen", "editor": "edit"}


class NewRoom(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str = Field(pattern=ROOM_ID)
    profile: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$")


class Revocation(BaseModel):
    """The invite to revoke: the token itself, or (editors only) its id."""

    model_config = ConfigDict(extra="forbid")
    token: str | None = Field(default=None, min_length=1, max_length=4096)
    id: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_-]{1,64}$")


def invites_for(app: Any, room: str) -> dict[str, str]:
    """The four invite links of a room, each with its own signed token."""
    authority: Authority = app.state.authority
    base = app.state.settings.base_url
    return {
        role: f"{base}/{PAGES[role]}/{room}?token={authority.issue(role, room)}" for role in ROLES
    }


def _rooms(request: Request) -> RoomManager:
    rooms: RoomManager = request.app.state.rooms
    return rooms


@router.get("")
async def list_rooms(
    request: Request, who: Annotated[Principal, require()]
) -> list[dict[str, Any]]:
    return [r.summary() for r in _rooms(request).rooms.values()]


NO_STORE = "no-store"  # answers that carry invite tokens are kept in no cache


@router.post("", status_code=201)
async def create_room(
    body: NewRoom,
    request: Request,
    response: Response,
    who: Annotated[Principal, require("performer", "editor")],
) -> dict[str, Any]:
    """A new room on a profile. The answer carries its invites: all four for an editor; a
    performer gets no editor invite (that would be a way to editor powers)."""
    response.headers["Cache-Control"] = NO_STORE
    rooms = _rooms(request)
    if rooms.get(body.id) is not None:
        raise HTTPException(409, f"room {body.id!r} exists already")
    library = request.app.state.library
    try:
        instrument = library.instrument(body.profile)
    except KeyError:
        raise HTTPException(404, f"there is no profile {body.profile!r}") from None
    try:
        room = await rooms.create(body.id, instrument)
    except RoomExists as e:  # (made meanwhile, here or by another process of the cluster)
        raise HTTPException(409, str(e)) from None
    links = invites_for(request.app, body.id)
    if who.role != "editor":
        del links["editor"]
    return {**room.summary(), "invites": links}


@router.get("/{room}/invites/listener")
async def listener_invite(
    room: str,
    request: Request,
    response: Response,
    who: Annotated[Principal, require("performer", "teacher", "editor")],
) -> dict[str, str]:
    """A fresh listener invite to share with an audience."""
    response.headers["Cache-Control"] = NO_STORE
    if _rooms(request).get(room) is None:
        raise HTTPException(404, f"there is no room {room!r}")
    return {"listener": invites_for(request.app, room)["listener"]}


@router.post("/{room}/invites/revoke")
async def revoke_invite(
    room: str,
    body: Revocation,
    request: Request,
    who: Annotated[Principal, require("performer", "editor")],
) -> dict[str, Any]:
    """Refuse an invite of ``room`` from now on, on every route, and close its open WebSockets
    (4401). A performer names the invite by its token and may not revoke an editor's; an
    editor may name it by token or by id. Only this room's invites: an id names an invite of
    this room's present instance, never another room's. Kept across restarts
    (``revoked.json``). In a cluster (``--redis``) it is refused on every process at once and
    each closes its own connections of it; ``closed`` counts this process's."""
    authority: Authority = request.app.state.authority
    found = _rooms(request).get(room)
    if found is None:
        raise HTTPException(404, f"there is no room {room!r}")
    if (body.token is None) == (body.id is None):
        raise HTTPException(422, "give the invite to revoke as 'token' or as 'id' (one of them)")
    if body.token is not None:
        try:
            target = authority.claims(body.token)
        except AuthError as e:
            raise HTTPException(422, f"token: {e}") from None
        if target.room != room:
            raise HTTPException(
                403, f"the token to revoke is for room {target.room!r}, not {room!r}"
            )
        if target.role == "editor" and who.role != "editor":
            raise HTTPException(403, "a performer may not revoke an editor's invite")
        token_id, role, expires_at = target.token_id, target.role, target.expires_at
        key = target.key
    else:
        if who.role != "editor":
            raise HTTPException(
                403,
                "a performer names the invite to revoke by its token "
                "(only an editor may revoke by id)",
            )
        assert body.id is not None
        token_id, role, expires_at = body.id, None, None
        key = revocation_key(found.instance, body.id)
    try:
        closed, already = await authority.revoke_everywhere(key, expires_at)
    except OSError as e:  # (in a cluster, also a Redis that did not take it)
        raise HTTPException(
            503, f"the revocation could not be saved ({e.strerror or e}); it was not made"
        ) from None
    return {"revoked": token_id, "role": role, "room": room, "already": already, "closed": closed}


@router.get("/{room}")
async def get_room(
    room: str, request: Request, who: Annotated[Principal, require()]
) -> dict[str, Any]:
    found = _rooms(request).get(room)
    if found is None:
        raise HTTPException(404, f"there is no room {room!r}")
    return {**found.summary(), "instrument": found.describe(), "health": jsonable(found.health)}


@router.delete("/{room}", status_code=204)
async def delete_room(
    room: str, request: Request, who: Annotated[Principal, require("performer", "editor")]
) -> None:
    rooms = _rooms(request)
    if rooms.get(room) is None:
        raise HTTPException(404, f"there is no room {room!r}")
    if room == request.app.state.settings.default_room:
        raise HTTPException(409, "the default room stays open while the server runs")
    await rooms.delete(room)
