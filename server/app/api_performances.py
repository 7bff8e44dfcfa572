"""REST for performances: a MIDI file played into a room, ``/api/rooms/{room}/performances``.

``POST`` (performer, editor) with a standard MIDI file as the body: each note-on's written key,
moved by ``transpose`` semitones and with ``fold`` by octaves onto the clavier, becomes a stroke
of the bell that key plays (``server.music.score``: the engine's own MIDI mapping), and the
whole piece goes to the room's engine as one command; the answer says what falls outside the
instrument. With ``on_time`` (the default) each stroke starts ahead of its note by the model's
own press-to-strike time, so that the bells sound on the file's rhythm (a bass bell's press
takes four times a treble bell's). ``GET`` (any role): what plays, and where it is.
``DELETE`` (performer, editor): stop it at once, every baton let go. ``docs/api.md`` has the
answers and the refusals.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request

from dynamics.analysis import first_strike_times
from server.app.api_profiles import bounded_body
from server.app.auth import Principal, require
from server.app.rooms import Room, RoomManager
from server.app.rooms.performance import PerformanceRefused
from server.link.protocol import MAX_PERFORMANCE_S, MAX_PERFORMANCE_STROKES, jsonable
from server.music.score import (
    MAX_TRANSPOSE,
    Clavier,
    MidiMapping,
    Placement,
    Stroke,
    notes_of,
    place,
    read_midi,
    strokes,
)
from server.music.score import on_time as on_time_strokes

router = APIRouter(prefix="/api/rooms", tags=["performances"])

MAX_MIDI_BYTES = 1024 * 1024  # a MIDI file of 4,000 notes is some tens of kB
MIDI_TYPES = ("audio/midi", "audio/x-midi", "audio/mid", "application/octet-stream")
MIDI_BODY = {
    "requestBody": {
        "required": True,
        "content": {t: {"schema": {"type": "string", "format": "binary"}} for t in MIDI_TYPES},
    }
}

Player = Annotated[Principal, require("performer", "editor")]


def _room(request: Request, room_id: str) -> Room:
    rooms: RoomManager = request.app.state.rooms
    room = rooms.get(room_id)
    if room is None:
        raise HTTPException(404, f"there is no room {room_id!r}")
    return room


def _placed(body: bytes, clavier: Clavier, transpose: int, fold: bool) -> Placement:
    """The file read and its notes placed on the clavier (in a thread: mido is slow on a large
    file); HTTPException naming what is wrong with it."""
    try:
        midi = read_midi(body, "the MIDI file")
    except ValueError as e:
        raise HTTPException(400, str(e)) from None
    notes = notes_of(midi)
    if not notes:
        raise HTTPException(422, "the MIDI file has no notes (no note-on of velocity above 0)")
    if len(notes) > MAX_PERFORMANCE_STROKES:
        raise HTTPException(
            413, f"the MIDI file has {len(notes)} notes, over {MAX_PERFORMANCE_STROKES}"
        )
    if notes[-1].t_s > MAX_PERFORMANCE_S:
        raise HTTPException(
            413,
            f"the MIDI file lasts {notes[-1].t_s:.0f} s, over {MAX_PERFORMANCE_S:.0f} s "
            f"({MAX_PERFORMANCE_S / 60:.0f} minutes)",
        )
    return place(notes, clavier, transpose, fold)


def _on_time(
    played: list[Stroke], params: np.ndarray, column_of: Callable[[int], int]
) -> list[Stroke]:
    """The strokes started ahead of their notes by the model's own time from a press to its
    strike (each bell's distinct presses simulated at once, from rest: at most one column per
    velocity a bell is played at), so that the bells sound on the file's rhythm."""
    leads: dict[tuple[int, float, float], float] = {}
    by_bell: dict[tuple[int, float], set[float]] = {}
    for s in played:
        by_bell.setdefault((s.bell, s.press_s), set()).add(s.peak_n)
    for (bell, press), peaks in by_bell.items():
        ordered = sorted(peaks)
        times = first_strike_times(params, column_of(bell), np.array(ordered), press)
        leads.update({(bell, press, p): float(t) for p, t in zip(ordered, times, strict=True)})
    return on_time_strokes(played, lambda s: leads[(s.bell, s.press_s, s.peak_n)])


@router.post("/{room}/performances", status_code=201, openapi_extra=MIDI_BODY)
async def start_performance(
    room: str,
    request: Request,
    who: Player,
    transpose: Annotated[int, Query(ge=-MAX_TRANSPOSE, le=MAX_TRANSPOSE)] = 0,
    fold: bool = False,
    on_time: bool = True,
) -> dict[str, Any]:
    """Play a MIDI file into the room's engine, through the model."""
    found = _room(request, room)
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind and kind not in MIDI_TYPES:
        raise HTTPException(
            415, f"the body is {kind}; a performance is a MIDI file ({', '.join(MIDI_TYPES)})"
        )
    playing = found.performances.current
    if playing is not None:
        raise HTTPException(
            409,
            f"performance {playing.id} is playing in room {room!r} (by the {playing.by}); "
            "stop it first (DELETE .../performances)",
        )
    body = await bounded_body(request, MAX_MIDI_BYTES)
    instrument = found.instrument
    clavier = Clavier.of(instrument)
    placement = await asyncio.to_thread(_placed, body, clavier, transpose, fold)
    if not placement.played:
        raise HTTPException(
            422,
            f"none of the file's {placement.notes} notes is on {instrument.id}'s clavier "
            f"({clavier.range_names}) after transposing by {transpose}; "
            f"{placement.outside_line(instrument.id)} (try transpose or fold)",
        )
    hold = found.profile.hold_force_n
    if any(p.bell not in hold for p in placement.played):
        raise HTTPException(503, f"room {room!r} is starting (its bells' forces are not ready)")
    mapping = MidiMapping()  # the engine's own, as its MIDI notes are played
    played = strokes(placement, hold, mapping)
    if on_time:
        params = instrument.params()
        played = await asyncio.to_thread(_on_time, played, params, instrument.bell_index)
    try:
        started, event = await found.performances.start(who.role, played)
    except PerformanceRefused as e:
        raise HTTPException(e.status, str(e)) from None
    answer: dict[str, Any] = jsonable(
        {
            "id": started.id,
            "room": room,
            "by": who.role,
            "state": "playing",
            "notes": len(placement.played),
            "file_notes": placement.notes,
            "bells": sorted({p.bell for p in placement.played}),
            "duration_s": started.duration_s,
            "start_t": event["start_s"],
            "transpose": transpose,
            "fold": fold,
            "on_time": on_time,
            "outside": placement.outside_report(),
        }
    )
    return answer


@router.get("/{room}/performances")
async def current_performance(
    room: str, request: Request, who: Annotated[Principal, require()]
) -> dict[str, Any] | None:
    """What plays in the room (null: nothing), and where it is on the engine's clock."""
    status = _room(request, room).performances.status()
    return None if status is None else jsonable(status)


@router.delete("/{room}/performances")
async def stop_performance(room: str, request: Request, who: Player) -> dict[str, Any]:
    """Stop the performance at once: every stroke under way ends, every baton is let go."""
    found = _room(request, room)
    try:
        stopped, event = await found.performances.stop(who.role)
    except PerformanceRefused as e:
        raise HTTPException(e.status, str(e)) from None
    t = event["t"] if event is not None else None
    answer: dict[str, Any] = jsonable(
        {
            "id": stopped.id,
            "room": room,
            "state": "stopped",
            "stopped_by": who.role,
            "notes": len(stopped.strokes),
            "played": stopped.played,
            "t": t,
            "position_s": None if t is None or stopped.start_t is None else t - stopped.start_t,
        }
    )
    return answer
