"""REST for the bells' sound: ``GET /api/rooms/{room}/sound``.

The answer is ``server.sound.model.voices`` of the room's instrument: what the browser's
AudioWorklet (``web/js/bell_model.js``) needs to compute every strike's modes itself, by the same
formulas as ``server/sound/model.py``. Any role of the room may read it (a listener plays the bells
too). The encoded answer is kept per room until the room's instrument changes: an audience of a
thousand opening the page costs one computation (about 5 ms), not a thousand."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Request, Response

from server.app.auth import Principal, require
from server.sound import model as sound

router = APIRouter(prefix="/api/rooms", tags=["sound"])

_encoded: dict[str, tuple[Any, bytes]] = {}  # room id → (its instrument, the voices as JSON)


@router.get(
    "/{room}/sound", response_class=Response, responses={200: {"content": {"application/json": {}}}}
)
async def room_sound(room: str, request: Request, who: Annotated[Principal, require()]) -> Response:
    """The voices of the room's bells (``server.sound.model.voices``)."""
    found = request.app.state.rooms.get(room)
    if found is None:
        _encoded.pop(room, None)
        raise HTTPException(404, f"there is no room {room!r}")
    cached = _encoded.get(room)
    if cached is None or cached[0] is not found.instrument:
        body = json.dumps(sound.voices(found.instrument), allow_nan=False).encode()
        cached = _encoded[room] = (found.instrument, body)
    return Response(cached[1], media_type="application/json", headers={"Cache-Control": "no-store"})
