"""Browser ↔ server messages, version 1: the one source of truth.

Every message is a JSON object with a ``type``; state frames are binary (the engine's own frame,
``server.link.protocol.encode_state``, relayed unchanged). What a browser may send is a pydantic
model here, and ``PERMISSIONS`` says which role may send which; ``parse`` validates one message
and raises ``MessageError`` naming what is wrong. What the server sends is one msgspec struct
per message (``Welcome``, ``Strike`` ..., on ``server.link.protocol.Message``), encoded by the
project's one ``dumps``; ``health``, ``fault`` and the engine's ``cue`` are the link's own
classes, relayed. ``web/js/protocol.js`` is generated from this module (``python -m
server.app.messages``): the constants and every message's fields, both directions; a test
keeps the two in sync; ``docs/protocol.md`` documents them and says why two libraries.
"""

from __future__ import annotations

import json
import sys
import warnings
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import msgspec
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

from server.link import protocol as link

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
    "retracted": 4410,  # strikes after the next welcome's last_seq were retracted: forget them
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
            raise PydanticCustomError(
                "missing", "field required to {action}", {"action": info.data["action"]}
            )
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


ClientMessage = Annotated[
    Ping | Subscribe | Resync | ForceMsg | StrokeMsg | NoteMsg | CueMsg | RecordingMsg,
    Field(discriminator="type"),
]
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


def parse(text: str | bytes, role: str) -> Any:
    """One message from a browser, checked for size, shape, fields and the role's permission."""
    raw = link.loads(text, MAX_MESSAGE_BYTES, MessageError)
    kind = raw["type"]
    if kind not in CLIENT_TYPES:
        raise MessageError(
            f"unknown message type {kind[:40]!r} (expected one of {', '.join(CLIENT_TYPES)})"
        )
    if kind not in PERMISSIONS[role]:
        raise MessageError(
            f"a {role} may not send '{kind}' (a {role} may send {', '.join(PERMISSIONS[role])})"
        )
    try:
        return _adapter.validate_python(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"][1:]) or "message"
        raise MessageError(f"{kind}: '{where}' {first['msg'].lower()}") from None


# -- what the server sends ------------------------------------------------------------------
#
# One msgspec struct per message (``server.link.protocol.Message``: tagged by ``type``, read
# like a dict too), encoded by the one ``dumps``. ``health``, ``fault`` and the engine's ``cue``
# are the link's own messages (``link.Health``, ``link.Fault``, ``link.CueEvent``), relayed
# unchanged.

dumps = link.dumps  # the one JSON encoder (``server.link.protocol``)
dumps_bytes = link.dumps_bytes
jsonable = link.jsonable  # the one finite-number helper
UNSET = msgspec.UNSET


class Welcome(link.Message, tag="welcome", kw_only=True):
    """The first message of every connection. ``engine``: ``connected``, ``t``, ``sched``,
    ``pid``, ``starts``; ``recording``: as the ``recording`` message, or None; ``limits``:
    ``max_message_bytes``, ``outbox_events``, ``outbox_bytes``, ``resync_kept``,
    ``resync_page``."""

    version: int = PROTOCOL_VERSION
    role: str
    room: str
    may_send: list[str]
    instrument: dict[str, Any]
    last_seq: int
    engine: dict[str, Any]
    recording: dict[str, Any] | None
    state_stream: bool
    limits: dict[str, Any]


class Strike(link.Message, tag="strike", kw_only=True):
    """A strike for browsers: the link's strike (``link.Strike``: its fields as the engine
    sent them) with the room's own number ``seq`` (it runs on across engine restarts and
    replays, so a gap always means a missed strike), the engine's number ``engine_seq``,
    ``room``, ``server_t`` (the server's monotonic clock, s, when it sent it on; pong gives the
    same clock) and ``source`` (``engine`` or ``replay``). Its fields are ``link.Strike``'s
    plus those (a test holds it), in the order of the wire since version 1: ``room``,
    ``seq`` and ``server_t`` first, which load tools read without parsing the JSON.

    A live strike goes out at its impact, ``contact_s`` and ``resting`` null: a ``strike_end``
    of the same ``seq`` follows with them (sound it at once; damp it from the end if
    resting). A whole strike (a resync's, a replay's) carries them, and no end follows."""

    room: str
    seq: Annotated[int, msgspec.Meta(ge=1)]
    server_t: float
    bell: int
    t: float
    velocity_m_s: float
    contact_s: float | None
    still_moving: bool
    resting: bool | None
    engine_seq: int | None
    source: Literal["engine", "replay"] = "engine"

    @classmethod
    def of(
        cls,
        engine: link.Strike | Mapping[str, Any],
        room: str,
        seq: int,
        server_t: float,
        source: str = "engine",
    ) -> Strike:
        """The browsers' strike of an engine's (a ``link.Strike``, or a recorded one as a
        dict)."""
        return cls(
            room=room,
            seq=seq,
            server_t=server_t,
            bell=engine["bell"],
            t=engine["t"],
            velocity_m_s=engine["velocity_m_s"],
            contact_s=engine.get("contact_s"),
            still_moving=engine["still_moving"],
            resting=engine.get("resting"),
            engine_seq=engine.get("seq"),
            source=source,  # type: ignore[arg-type]
        )


class StrikeEnd(link.Message, tag="strike_end", kw_only=True):
    """The end of the room's strike ``seq`` (of ``bell``): the clapper left the bell after
    ``contact_s``, or stays on it (``resting``: the sound damps from ``t``, engine time, the
    strike's ``t`` + ``contact_s``). Always after its strike; ``engine_seq`` as the strike's."""

    room: str
    seq: Annotated[int, msgspec.Meta(ge=1)]
    bell: int
    t: float
    contact_s: float
    resting: bool
    engine_seq: int | None


class Strikes(link.Message, tag="strikes", kw_only=True):
    """A page of held strikes answering ``resync``; ``next_seq``: the next page's
    ``from_seq``, or None on the last page. ``strikes_page`` builds it around the texts
    already sent (nothing is encoded again)."""

    from_seq: int
    first_held: int
    next_seq: int | None
    last_seq: int
    strikes: list[Strike] = []


class Pong(link.Message, tag="pong", kw_only=True):
    """Answers ``ping``: ``id`` and ``client_t`` echoed, the server's monotonic clock and the
    engine's time now as the server estimates it (None with no engine)."""

    id: int
    client_t: float
    server_t: float
    engine_t: float | None


class CueAnnounce(link.Message, tag="cue", kw_only=True):
    """A teacher's cue, announced by the server to performers and teachers (the engine's own
    ``cue``, ``link.CueEvent``, follows when its tick starts)."""

    kind: Literal["tick", "metronome", "stop"]
    bpm: float
    t: float | None
    by: str
    announce: bool = True


class EngineChanged(link.Message, tag="engine", kw_only=True):
    """The room's engine connected (``sched``: its hello's) or went away."""

    connected: bool
    sched: str | None = None


class Recording(link.Message, tag="recording", kw_only=True):
    """The room's recording started (``state: recording``) or stopped (``stopped_by``)."""

    id: int
    by: str
    title: str | None = None
    state: Literal["recording", "stopped"] = "recording"
    stopped_by: str | msgspec.UnsetType = msgspec.UNSET


class ProfileApplied(link.Message, tag="profile_applied", kw_only=True):
    """A new profile is in force: ``how`` (``live``, ``restarted``, ``stored``) and the
    instrument as ``welcome`` describes it."""

    t: float | None
    profile: str
    how: str
    instrument: dict[str, Any]


class Select(link.Message, tag="select", kw_only=True):
    """A bell clicked in the room's 3D view (pages showing one bell follow it)."""

    bell: int
    t: float | None


class Performance(link.Message, tag="performance", kw_only=True):
    """A piece played into the room (``POST /api/rooms/{room}/performances``): ``playing``
    with its reference ``notes`` (each ``{t, bell}``, ``t`` the engine time its stroke starts),
    then ``finished`` (its last stroke over) or ``stopped`` (``stopped_by``: a role, or
    ``engine`` when the engine went away). ``start_t``: the engine time of its t = 0; ``t``:
    of this event; ``played``: strokes started so far of ``strokes``."""

    id: str
    by: str
    state: Literal["playing", "finished", "stopped"]
    t: float | None
    start_t: float
    duration_s: float
    strokes: int
    played: int
    notes: list[dict[str, Any]] | msgspec.UnsetType = msgspec.UNSET
    stopped_by: str | msgspec.UnsetType = msgspec.UNSET


class Error(link.Message, tag="error", kw_only=True):
    """A refused message (``in_reply_to``: its type, or None) or an engine's error."""

    message: str
    in_reply_to: str | None = None


# every message the server sends, by type (the cue's two shapes share a type)
SERVER_MESSAGES: dict[str, tuple[type[link.Message], ...]] = {
    "welcome": (Welcome,),
    "strike": (Strike,),
    "strike_end": (StrikeEnd,),
    "strikes": (Strikes,),
    "cue": (link.CueEvent, CueAnnounce),
    "health": (link.Health,),
    "fault": (link.Fault,),
    "engine": (EngineChanged,),
    "recording": (Recording,),
    "profile_applied": (ProfileApplied,),
    "select": (Select,),
    "performance": (Performance,),
    "pong": (Pong,),
    "error": (Error,),
}
SERVER_TYPES = tuple(SERVER_MESSAGES)


def to_engine(msg: ForceMsg | StrokeMsg | NoteMsg | CueMsg) -> link.Command:
    """A browser's command as the link's (``link.ForceCommand`` ...): the same fields."""
    return link.decode_command(msg.model_dump())


# constructors kept for callers written before the classes (same fields, same order)


def error(message: str, in_reply_to: str | None = None) -> Error:
    return Error(message=message, in_reply_to=in_reply_to)


def strike(
    room: str,
    seq: int,
    engine_msg: link.Strike | Mapping[str, Any],
    server_t: float,
    source: str = "engine",
) -> Strike:
    return Strike.of(engine_msg, room, seq, server_t, source)


def strikes_page(
    from_seq: int, first_held: int, next_seq: int | None, last_seq: int, texts: list[str]
) -> str:
    """A ``strikes`` answer, as text, around strike messages already serialised (the room's
    held texts: a resync encodes nothing again)."""
    head = dumps(
        Strikes(from_seq=from_seq, first_held=first_held, next_seq=next_seq, last_seq=last_seq)
    )
    assert head.endswith('"strikes":[]}')
    return f"{head[:-3]}[{','.join(texts)}]}}"


def pong(msg_id: int, client_t: float, server_t: float, engine_t: float | None) -> Pong:
    return Pong(id=msg_id, client_t=client_t, server_t=server_t, engine_t=engine_t)


def select(bell: int, engine_t: float | None) -> Select:
    return Select(bell=bell, t=engine_t)


def welcome(
    role: str,
    room: str,
    instrument: dict[str, Any],
    last_seq: int,
    engine: dict[str, Any],
    recording: dict[str, Any] | None,
    state: bool,
    limits: dict[str, Any],
) -> Welcome:
    return Welcome(
        role=role,
        room=room,
        may_send=list(PERMISSIONS[role]),
        instrument=instrument,
        last_seq=last_seq,
        engine=engine,
        recording=recording,
        state_stream=state,
        limits=limits,
    )


# -- the generated JavaScript ---------------------------------------------------------------


def javascript() -> str:
    """``web/js/protocol.js``: the constants a page needs, and every message of both
    directions with its fields (``CLIENT_MESSAGES``, ``SERVER_MESSAGES``), from this module."""
    consts = {
        "PROTOCOL_VERSION": PROTOCOL_VERSION,
        "ROLES": list(ROLES),
        "CLIENT_TYPES": list(CLIENT_TYPES),
        "SERVER_TYPES": list(SERVER_TYPES),
        "PERMISSIONS": {r: list(p) for r, p in PERMISSIONS.items()},
        "CLOSE_CODES": CLOSE_CODES,
        "MAX_MESSAGE_BYTES": MAX_MESSAGE_BYTES,
        "MAX_FORCE_N": link.MAX_FORCE_N,
        "STATE_FRAME": {
            "magic": link.STATE_MAGIC.decode(),
            "version": link.LINK_VERSION,
            "kind": link.STATE_KIND,
            "header_bytes": link.STATE_HEADER_BYTES,
            "flag_resting": link.STATE_FLAG_RESTING,
            "flag_contact": link.STATE_FLAG_CONTACT,
        },
        "CLIENT_FIELDS": {name: list(m.model_fields) for name, m in _client_models().items()},
        "CLIENT_MESSAGES": client_fields(),
        "SERVER_MESSAGES": server_fields(),
    }
    lines = [
        "// Generated by `python -m server.app.messages` from server/app/messages.py: do not edit.",
        "// *_MESSAGES: each message type's fields: {type, required, nullable, min, max, "
        "enum, max_length, default} where simple.",
        "",
    ]
    for name, value in consts.items():
        text = json.dumps(value)
        if isinstance(value, dict | list):
            text = f"Object.freeze({text})"
        lines.append(f"export const {name} = {text};")
    return "\n".join(lines) + "\n"


def _client_models() -> dict[str, type[BaseModel]]:
    models = (Ping, Subscribe, Resync, ForceMsg, StrokeMsg, NoteMsg, CueMsg, RecordingMsg)
    return {
        m.model_fields["type"].annotation.__args__[0]: m  # type: ignore[union-attr]
        for m in models
    }


def client_fields() -> dict[str, dict[str, dict[str, Any]]]:
    """Every browser → server message: its fields (``type`` aside) as ``_field`` describes."""
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ForceMsg's default is a marker, not JSON
        for name, model in _client_models().items():
            out[name] = _fields(model.model_json_schema())
    return out


def server_fields() -> dict[str, dict[str, dict[str, Any]]]:
    """Every server → browser message: its fields (``type`` aside). ``required``: always sent
    (every field is, but those left ``UNSET``). A type of more than one shape (``cue``) has
    the union of their fields, required where every shape has it."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, classes in SERVER_MESSAGES.items():
        shapes = []
        for c in classes:
            shape = _fields(msgspec.json.schema(c))
            for f in msgspec.structs.fields(c):
                shape[f.encode_name].pop("default", None)
                shape[f.encode_name]["required"] = f.default is not msgspec.UNSET
            shapes.append(shape)
        merged: dict[str, dict[str, Any]] = {}
        for shape in shapes:
            for field, spec in shape.items():
                merged.setdefault(field, dict(spec))
                if spec.get("nullable"):
                    merged[field]["nullable"] = True
        for field, spec in merged.items():
            spec["required"] = all(shape.get(field, {}).get("required") for shape in shapes)
        out[name] = merged
    return out


def _fields(schema: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A JSON Schema object's properties, simplified: ``type`` (a JSON type, or ``any``),
    ``required``, and where given ``nullable``, ``min``, ``max``, ``enum``, ``max_length``,
    ``default``."""
    if "$ref" in schema:
        schema = schema["$defs"][schema["$ref"].rsplit("/", 1)[-1]]
    required = set(schema.get("required", ()))
    out = {}
    for field, prop in schema["properties"].items():
        if field == "type":
            continue
        spec: dict[str, Any] = {}
        options = prop.get("anyOf", [prop])
        kinds = [o for o in options if o.get("type") != "null"]
        main = kinds[0] if len(kinds) == 1 else {}
        if "enum" in main or "const" in main:
            spec["type"] = (
                "string"
                if all(isinstance(v, str) for v in main.get("enum", [main.get("const")]))
                else "any"
            )
            spec["enum"] = main.get("enum", [main.get("const")])
        else:
            spec["type"] = main.get("type", "any")
        spec["required"] = field in required
        if len(kinds) < len(options):
            spec["nullable"] = True
        for key, name in (("minimum", "min"), ("maximum", "max"), ("maxLength", "max_length")):
            if key in main:
                spec[name] = main[key]
        if "default" in prop:
            spec["default"] = prop["default"]
        out[field] = spec
    return out


if __name__ == "__main__":
    sys.stdout.write(javascript())
