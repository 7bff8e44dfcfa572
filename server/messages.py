"""Browser ↔ server messages, version 1: the one source of truth.

Every message is a JSON object with a ``type``; state frames are binary (the engine's own frame,
``server.link_protocol.encode_state``, relayed unchanged). What a browser may send is a pydantic
model here, and ``PERMISSIONS`` says which role may send which; ``parse`` validates one message
and raises ``MessageError`` naming what is wrong. What the server sends is built by the small
functions below. ``web/js/protocol.js`` is generated from this module (``python -m
server.messages``) and a test keeps the two in sync; ``docs/protocol.md`` documents them.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
)
from pydantic_core import PydanticCustomError

from . import link_protocol as link

PROTOCOL_VERSION = 1
ROLES = ("performer", "teacher", "listener", "editor")
MAX_MESSAGE_BYTES = 64 * 1024
RESYNC_KEPT = 10_000  # strikes a room keeps for clients resynchronising after a gap
RESYNC_PAGE = 256  # strikes in one ``strikes`` answer at most (continued from ``next_seq``)
RESYNC_STRIKES_PER_TOKEN = 64  # a resync costs 1 + strikes sent / this of the rate budget
CLOSE_CODES = {
    "unauthorised": 4401,  # no, forged, expired or revoked token
    "forbidden": 4403,  # wrong role, room or Origin
    "no_room": 4404,
    "too_slow": 4408,  # fell too far behind the strikes: reconnect and resync
    "flooding": 4429,  # kept sending far over the rate limit
    "shutdown": 1001,
    "too_big": 1009,  # a frame over the WebSocket layer's limit (1 MiB), before it is read
}


class MessageError(ValueError):
    """A browser message that cannot be accepted; the message says what and why."""


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


BellNumber = Annotated[int, Field(ge=1, le=128)]
Force = Annotated[float, Field(ge=0.0, le=link.MAX_FORCE_N)]


class Ping(_Msg):
    """Clock sync: the server answers ``pong`` with its monotonic and the engine's time."""

    type: Literal["ping"]
    id: int = Field(ge=0, le=2**53)
    client_t: float = Field(description="the client's clock when sent (its own units)")


class Subscribe(_Msg):
    """Turn the binary state stream on or off for this connection."""

    type: Literal["subscribe"]
    state: bool


class Resync(_Msg):
    """Ask for the strikes numbered ``from_seq`` and after (a gap was seen)."""

    type: Literal["resync"]
    from_seq: int = Field(ge=1, le=2**53)


_NO_FORCE = object()  # a force message without force_n


class ForceMsg(_Msg):
    """Press, hold, release or drag a baton: ``docs/protocol.md`` of the engine link.
    ``force_n`` is required to press or drag (a press without a force is no press at all, not
    0 N); hold and release take none (it is 0)."""

    type: Literal["force"]
    bell: BellNumber
    action: Literal["press", "hold", "release", "drag"]
    force_n: Force = Field(_NO_FORCE, validate_default=True)

    @field_validator("force_n", mode="before")
    @classmethod
    def _force_to_press(cls, value: Any, info: ValidationInfo) -> Any:
        if value is not _NO_FORCE:
            return value
        if info.data.get("action") in ("press", "drag"):
            raise PydanticCustomError("missing", "field required to {action}",
                                      {"action": info.data["action"]})
        return 0.0


class StrokeMsg(_Msg):
    """A half-sine press of ``peak_n`` lasting ``press_s``."""

    type: Literal["stroke"]
    bell: BellNumber
    peak_n: Force
    press_s: float = Field(ge=0.01, le=2.0)


class NoteMsg(_Msg):
    """A key of the clavier by its written MIDI number, as a MIDI note (velocity 0 = off)."""

    type: Literal["note"]
    key: int = Field(ge=0, le=127)
    velocity: int = Field(ge=0, le=127)


class CueMsg(_Msg):
    """A teacher's cue: one tick, a metronome at ``bpm``, or stop the metronome."""

    type: Literal["cue"]
    kind: Literal["tick", "metronome", "stop"]
    bpm: float = Field(120.0, ge=20.0, le=300.0)


class RecordingMsg(_Msg):
    """Start or stop this room's recording."""

    type: Literal["recording"]
    action: Literal["start", "stop"]
    title: str | None = Field(None, max_length=200)


ClientMessage = Annotated[Ping | Subscribe | Resync | ForceMsg | StrokeMsg | NoteMsg | CueMsg
                          | RecordingMsg, Field(discriminator="type")]
_adapter: TypeAdapter[Any] = TypeAdapter(ClientMessage)
CLIENT_TYPES = ("ping", "subscribe", "resync", "force", "stroke", "note", "cue", "recording")

_EVERYONE = ("ping", "subscribe", "resync")
PERMISSIONS: dict[str, tuple[str, ...]] = {
    "performer": (*_EVERYONE, "force", "stroke", "note", "recording"),
    "teacher": (*_EVERYONE, "cue", "recording"),
    "listener": _EVERYONE,
    "editor": _EVERYONE,
}
# who gets the binary state stream unless they ask otherwise
STATE_BY_DEFAULT = {"performer": True, "teacher": True, "listener": False, "editor": True}

SERVER_TYPES = ("welcome", "strike", "strikes", "cue", "health", "fault", "engine", "recording",
                "profile_applied", "select", "pong", "error")


def parse(text: str | bytes, role: str) -> Any:
    """One message from a browser, checked for size, shape, fields and the role's permission."""
    raw = link.loads(text, MAX_MESSAGE_BYTES, MessageError)
    kind = raw["type"]
    if kind not in CLIENT_TYPES:
        raise MessageError(f"unknown message type {kind[:40]!r} (expected one of "
                           f"{', '.join(CLIENT_TYPES)})")
    if kind not in PERMISSIONS[role]:
        raise MessageError(f"a {role} may not send '{kind}' (a {role} may send "
                           f"{', '.join(PERMISSIONS[role])})")
    try:
        return _adapter.validate_python(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"][1:]) or "message"
        raise MessageError(f"{kind}: '{where}' {first['msg'].lower()}") from None


# -- what the server sends ------------------------------------------------------------------

def dumps(message: dict[str, Any]) -> str:
    return json.dumps(message, allow_nan=False, separators=(",", ":"))


def error(message: str, in_reply_to: str | None = None) -> dict[str, Any]:
    return {"type": "error", "message": message, "in_reply_to": in_reply_to}


def strike(room: str, seq: int, engine_msg: dict[str, Any], server_t: float,
           source: str = "engine") -> dict[str, Any]:
    """A strike for browsers: the room's own number ``seq`` (it runs on across engine restarts
    and replays, so a gap always means a missed strike), the engine's fields as they came, and
    ``server_t``, the server's monotonic clock (s) when it sent it on (pong gives the same
    clock)."""
    return {"type": "strike", "room": room, "seq": seq, "server_t": server_t,
            "bell": engine_msg["bell"],
            "t": engine_msg["t"], "velocity_m_s": engine_msg["velocity_m_s"],
            "contact_s": engine_msg["contact_s"],
            "still_moving": engine_msg["still_moving"], "resting": engine_msg["resting"],
            "engine_seq": engine_msg.get("seq"), "source": source}


def strikes_page(from_seq: int, first_held: int, next_seq: int | None, last_seq: int,
                 texts: list[str]) -> str:
    """A ``strikes`` answer, as text, around strike messages already serialised (the room's
    held texts: a resync encodes nothing again)."""
    head = dumps({"type": "strikes", "from_seq": from_seq, "first_held": first_held,
                  "next_seq": next_seq, "last_seq": last_seq})
    return f'{head[:-1]},"strikes":[{",".join(texts)}]}}'


def pong(msg_id: int, client_t: float, server_t: float, engine_t: float | None
         ) -> dict[str, Any]:
    """``engine_t``: the engine time now, as the server estimates it (None with no engine)."""
    return {"type": "pong", "id": msg_id, "client_t": client_t, "server_t": server_t,
            "engine_t": engine_t}


def select(bell: int, engine_t: float | None) -> dict[str, Any]:
    """A bell clicked in the room's 3D view (pages showing one bell follow it)."""
    return {"type": "select", "bell": bell, "t": engine_t}


def welcome(role: str, room: str, instrument: dict[str, Any], last_seq: int,
            engine: dict[str, Any], recording: dict[str, Any] | None, state: bool,
            limits: dict[str, Any]) -> dict[str, Any]:
    return {"type": "welcome", "version": PROTOCOL_VERSION, "role": role, "room": room,
            "may_send": list(PERMISSIONS[role]), "instrument": instrument,
            "last_seq": last_seq, "engine": engine, "recording": recording,
            "state_stream": state, "limits": limits}


def finite(value: float | None) -> float | None:
    return value if value is None or math.isfinite(value) else None


# -- the generated JavaScript ---------------------------------------------------------------

def javascript() -> str:
    """``web/js/protocol.js``: the constants a page needs, from this module."""
    consts = {
        "PROTOCOL_VERSION": PROTOCOL_VERSION,
        "ROLES": list(ROLES),
        "CLIENT_TYPES": list(CLIENT_TYPES),
        "SERVER_TYPES": list(SERVER_TYPES),
        "PERMISSIONS": {r: list(p) for r, p in PERMISSIONS.items()},
        "CLOSE_CODES": CLOSE_CODES,
        "MAX_MESSAGE_BYTES": MAX_MESSAGE_BYTES,
        "MAX_FORCE_N": link.MAX_FORCE_N,
        "STATE_FRAME": {"magic": link.STATE_MAGIC.decode(), "version": link.LINK_VERSION,
                        "kind": link.STATE_KIND, "header_bytes": link.STATE_HEADER_BYTES,
                        "flag_resting": link.STATE_FLAG_RESTING,
                        "flag_contact": link.STATE_FLAG_CONTACT},
        "CLIENT_FIELDS": {name: list(m.model_fields) for name, m in _client_models().items()},
    }
    lines = ["// Generated by `python -m server.messages` from server/messages.py: do not edit.",
             ""]
    for name, value in consts.items():
        text = json.dumps(value)
        if isinstance(value, dict | list):
            text = f"Object.freeze({text})"
        lines.append(f"export const {name} = {text};")
    return "\n".join(lines) + "\n"


def _client_models() -> dict[str, type[BaseModel]]:
    models = (Ping, Subscribe, Resync, ForceMsg, StrokeMsg, NoteMsg, CueMsg, RecordingMsg)
    return {m.model_fields["type"].annotation.__args__[0]: m  # type: ignore[union-attr]
            for m in models}


if __name__ == "__main__":
    sys.stdout.write(javascript())
