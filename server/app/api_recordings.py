"""REST for recordings: list, read, replay, export (MIDI, WAV), start and stop.

A token sees the recordings of its own room. Performers and teachers start, stop, replay and
delete; everyone in the room may list, read and export. WAV export renders with the bell
sound model (``server.sound.model``) on the recording's own profile, or on another (``?profile=``):
re-rendering a performance on another instrument.
"""

from __future__ import annotations

import asyncio
import io
import math
import os
import tempfile
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.background import BackgroundTask

import profiles
from server.app.auth import Principal, require
from server.app.recordings import RecordingStore
from server.app.rooms import Room
from server.link.protocol import jsonable

router = APIRouter(tags=["recordings"])
_PLAYERS = ("performer", "teacher")
PROFILE_NAME = r"^[a-z0-9][a-z0-9_-]{0,63}$"


class RecordingAction(BaseModel):
    model_config = ConfigDict(extra="forbid")
    action: str = Field(pattern="^(start|stop)$")
    title: str | None = Field(None, max_length=200)


def _store(request: Request) -> RecordingStore:
    store: RecordingStore = request.app.state.recordings
    return store


def _room(request: Request, room_id: str) -> Room:
    room: Room | None = request.app.state.rooms.get(room_id)
    if room is None:
        raise HTTPException(404, f"there is no room {room_id!r}")
    return room


def _recording(request: Request, rec_id: int, who: Principal) -> dict[str, Any]:
    if not 0 < rec_id < 2**63:  # beyond SQLite's integers: no recording has such an id
        raise HTTPException(404, f"there is no recording {rec_id}")
    try:
        rec = _store(request).get(rec_id)
    except KeyError:
        raise HTTPException(404, f"there is no recording {rec_id}") from None
    if rec["room"] != who.room:
        raise HTTPException(404, f"there is no recording {rec_id} in room {who.room!r}")
    return rec


@router.post("/api/rooms/{room}/recording")
async def recording_control(
    room: str,
    body: RecordingAction,
    request: Request,
    who: Annotated[Principal, require(*_PLAYERS)],
) -> dict[str, Any]:
    the_room = _room(request, room)
    err = (
        the_room.start_recording(who.role, body.title)
        if body.action == "start"
        else the_room.stop_recording(who.role)
    )
    if err is not None:
        raise HTTPException(409, err["message"])
    return {"recording": the_room.recording}


@router.get("/api/recordings")
async def list_recordings(
    request: Request, who: Annotated[Principal, require()]
) -> list[dict[str, Any]]:
    return await asyncio.to_thread(_store(request).list, who.room)


@router.get("/api/recordings/{rec_id}")
async def get_recording(
    rec_id: int, request: Request, who: Annotated[Principal, require()]
) -> dict[str, Any]:
    rec = _recording(request, rec_id, who)
    return {k: v for k, v in rec.items() if k != "profile_json"}


@router.get("/api/recordings/{rec_id}/strikes")
async def recording_strikes(
    rec_id: int, request: Request, who: Annotated[Principal, require()]
) -> list[dict[str, Any]]:
    _recording(request, rec_id, who)
    answer: list[dict[str, Any]] = jsonable(
        await asyncio.to_thread(_store(request).strikes, rec_id)
    )
    return answer


@router.get("/api/recordings/{rec_id}/inputs")
async def recording_inputs(
    rec_id: int, request: Request, who: Annotated[Principal, require()]
) -> list[dict[str, Any]]:
    _recording(request, rec_id, who)
    return await asyncio.to_thread(_store(request).inputs, rec_id)


@router.get("/api/recordings/{rec_id}/trace")
async def recording_trace(
    rec_id: int, request: Request, who: Annotated[Principal, require()]
) -> dict[str, Any]:
    """``t`` (engine s per frame), ``baton_rad`` (per frame, per bell) and ``force_n`` (the
    same shape, N): null if the recording has frames but no forces (recorded before they were
    kept), a null force where a frame has none."""
    _recording(request, rec_id, who)
    times, angles, forces = await asyncio.to_thread(_store(request).trace_with_force, rec_id)
    return {"t": times.tolist(), "baton_rad": _nulls(angles), "force_n": _forces(forces)}


def _forces(forces: np.ndarray) -> list[list[float | None]] | None:
    """Forces for JSON: null for frames none of which has any (recorded before they were
    kept), else per frame with null where a frame has none."""
    return None if forces.size and np.isnan(forces).all() else _nulls(forces)


def _nulls(values: np.ndarray) -> list[list[float | None]]:
    """Per-frame values for JSON, NaN (a bell a frame lacks, a force not kept) as null."""
    return [[None if math.isnan(f) else f for f in row] for row in values.tolist()]


@router.delete("/api/recordings/{rec_id}", status_code=204)
async def delete_recording(
    rec_id: int, request: Request, who: Annotated[Principal, require(*_PLAYERS)]
) -> None:
    _recording(request, rec_id, who)
    room = request.app.state.rooms.get(who.room)
    if room is not None and room.recording is not None and room.recording["id"] == rec_id:
        raise HTTPException(409, f"recording {rec_id} is running: stop it first")
    await asyncio.to_thread(_store(request).delete, rec_id)


@router.post("/api/recordings/{rec_id}/replay")
async def replay(
    rec_id: int, request: Request, who: Annotated[Principal, require(*_PLAYERS)]
) -> dict[str, Any]:
    _recording(request, rec_id, who)
    room = _room(request, who.room)
    if room.elsewhere is not None:  # only the owner numbers the room's strikes (a cluster)
        raise HTTPException(409, f"room {who.room!r} is played by another server process")
    strikes = await asyncio.to_thread(_store(request).strikes, rec_id)
    room.replay(strikes)
    return {"room": who.room, "recording": rec_id, "strikes": len(strikes)}


def _instruments(
    request: Request, rec: dict[str, Any], profile: str | None
) -> tuple[profiles.Instrument, profiles.Instrument | None]:
    """The instrument to render on, and the recorded one if that is another (re-rendering)."""
    recorded = profiles.resolve(rec["profile"], source=f"recording {rec['id']}")
    if profile is None or profile == recorded.id:
        return recorded, None
    try:
        inst: profiles.Instrument = request.app.state.library.instrument(profile)
    except KeyError:
        raise HTTPException(404, f"there is no profile {profile!r}") from None
    return inst, recorded


async def _to_export(
    request: Request, rec_id: int, who: Principal, profile: str | None
) -> tuple[dict[str, Any], profiles.Instrument, profiles.Instrument | None, list[dict[str, Any]]]:
    """The recording, the instrument to export on (and the recorded one if that is another),
    the strikes."""
    rec = _recording(request, rec_id, who)
    inst, recorded = _instruments(request, rec, profile)
    strikes = await asyncio.to_thread(_store(request).strikes, rec_id)
    return rec, inst, recorded, [dict(s) for s in strikes]


@router.get("/api/recordings/{rec_id}/export.mid")
async def export_midi(
    rec_id: int,
    request: Request,
    who: Annotated[Principal, require()],
    profile: Annotated[str | None, Query(pattern=PROFILE_NAME)] = None,
) -> Response:
    rec, inst, recorded, strikes = await _to_export(request, rec_id, who, profile)
    # numpy/scipy/mido work: imported when first asked, not at start
    from server.sound import export

    skipped: list[int] = []
    if recorded is not None:
        strikes, skipped = export.retarget(strikes, recorded, inst)
    data = await asyncio.to_thread(_midi_bytes, rec, strikes, inst)
    return Response(
        data,
        media_type="audio/midi",
        headers={
            "Content-Disposition": f'attachment; filename="recording-{rec_id}-{inst.id}.mid"',
            "X-Skipped-Strikes": str(len(skipped)),
        },
    )


def _midi_bytes(
    rec: dict[str, Any], strikes: list[dict[str, Any]], inst: profiles.Instrument
) -> bytes:
    from server.sound import export

    buf = io.BytesIO()
    export.to_midi(rec, strikes, inst).save(file=buf)
    return buf.getvalue()


@router.get("/api/recordings/{rec_id}/export.wav")
async def export_wav(
    rec_id: int,
    request: Request,
    who: Annotated[Principal, require()],
    profile: Annotated[str | None, Query(pattern=PROFILE_NAME)] = None,
) -> FileResponse:
    rec, inst, recorded, strikes = await _to_export(request, rec_id, who, profile)
    if not strikes:
        raise HTTPException(409, f"recording {rec_id} has no strikes to render")
    from server.sound import export

    fd, name = tempfile.mkstemp(suffix=".wav")
    os.close(fd)
    report = await asyncio.to_thread(
        export.to_wav, name, strikes, inst, t0=rec["t0"], source=recorded
    )
    return FileResponse(
        name,
        media_type="audio/wav",
        filename=f"recording-{rec_id}-{inst.id}.wav",
        headers={"X-Skipped-Strikes": str(report.skipped)},
        background=BackgroundTask(Path(name).unlink, missing_ok=True),
    )
