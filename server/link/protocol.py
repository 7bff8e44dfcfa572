"""The engine ↔ server link, version 1: the one source of truth for its messages.

A WebSocket that the engine opens to the server (``ws://HOST:PORT/engine``), so that an engine
beside the actuator can dial a server anywhere. Text messages are JSON objects with a ``type``,
each defined once below as a msgspec struct (``Strike``, ``Health``, ``ForceCommand`` ...):
senders build the struct and ``dumps`` it, receivers ``decode_engine`` / ``decode_command``
it (``LinkError`` naming what is wrong). State frames are binary (``encode_state``).
``docs/protocol.md`` documents every message. ``dumps`` and ``jsonable`` are the project's one
JSON encoder and one finite-number helper (the browser protocol, ``server.app.messages``,
uses them too).

Engine → server: ``Hello`` (first; carries the token), ``Strike`` (the tick the clapper meets
the bell, numbered from 1) and its ``StrikeEnd`` (when it leaves or rests: both kept until
acknowledged and resent after a reconnect: never dropped), binary state (about 60 Hz while
anything moves, newest wins; with each health only while everything is still), ``Health``
(every 0.5 s), ``Fault`` (as it happens), ``CueEvent``, ``Pong``, ``ProfileApplied``,
``Error``. Server → engine: ``Welcome`` (answers hello: where to
resume strikes), ``Ack``, ``ForceCommand``, ``StrokeCommand``, ``NoteCommand``,
``CueCommand``, ``Profile``, ``Ping``, ``Error`` (a refused hello).
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
from dataclasses import dataclass
from typing import Annotated, Any, Literal, cast

import msgspec
import numpy as np

LINK_VERSION = 1
MAX_TEXT_BYTES = 256 * 1024  # a profile document fits; anything larger is refused
STATE_MAGIC = b"CS"
STATE_KIND = 1
_STATE_HEADER = struct.Struct("<2sBBIdH")  # magic, version, kind, seq, engine time s, n bells
STATE_HEADER_BYTES = _STATE_HEADER.size
STATE_FLAG_RESTING = 1
STATE_FLAG_CONTACT = 2


class LinkError(ValueError):
    """A link message that cannot be accepted; the message says what and why."""


@dataclass(frozen=True)
class StateFrame:
    """The action of every bell at one engine time: angles (rad), player force (N), flags."""

    seq: int
    time_s: float
    baton_rad: np.ndarray
    crank_rad: np.ndarray
    clapper_rad: np.ndarray
    force_n: np.ndarray
    flags: np.ndarray


def encode_state(
    seq: int,
    time_s: float,
    baton: np.ndarray,
    crank: np.ndarray,
    clapper: np.ndarray,
    force: np.ndarray,
    flags: np.ndarray,
) -> bytes:
    """A binary state frame: header, then four float32 arrays and one uint8 array of n bells."""
    n = baton.size
    head = _STATE_HEADER.pack(STATE_MAGIC, LINK_VERSION, STATE_KIND, seq & 0xFFFFFFFF, time_s, n)
    body = np.concatenate([baton, crank, clapper, force]).astype("<f4").tobytes()
    return head + body + flags.astype(np.uint8).tobytes()


def decode_state(data: bytes) -> StateFrame:
    """Parse a binary state frame; ``LinkError`` if it is not one."""
    if len(data) < _STATE_HEADER.size:
        raise LinkError(f"state frame: {len(data)} bytes is shorter than its header")
    magic, version, kind, seq, t, n = _STATE_HEADER.unpack_from(data)
    if magic != STATE_MAGIC or kind != STATE_KIND:
        raise LinkError("binary message: not a state frame")
    if version != LINK_VERSION:
        raise LinkError(f"state frame: version {version}, expected {LINK_VERSION}")
    expect = _STATE_HEADER.size + 17 * n
    if len(data) != expect:
        raise LinkError(f"state frame: {len(data)} bytes for {n} bells, expected {expect}")
    arrays = np.frombuffer(data, dtype="<f4", count=4 * n, offset=_STATE_HEADER.size)
    flags = np.frombuffer(data, dtype=np.uint8, count=n, offset=_STATE_HEADER.size + 16 * n)
    a = arrays.astype(np.float64).reshape(4, n)
    return StateFrame(seq, t, a[0], a[1], a[2], a[3], flags.copy())


def _encode_other(value: Any) -> Any:
    """What msgspec does not encode by itself: numpy scalars and arrays."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot encode {type(value).__name__} as JSON")


_encoder = msgspec.json.Encoder(enc_hook=_encode_other)


def dumps(message: Message | dict[str, Any]) -> str:
    """The one JSON encoder of both processes: a message (or a plain dict) as compact JSON
    text. Non-finite floats become ``null`` (JSON has no NaN: the same rule as ``jsonable``);
    numpy scalars and arrays become numbers and lists. A string that is not valid Unicode (a
    lone surrogate a browser sent, echoed in an error) is written escaped, ``\\ud800``."""
    try:
        return _encoder.encode(message).decode()
    except UnicodeEncodeError:
        return _escaped(message)


def dumps_bytes(message: Message | dict[str, Any]) -> bytes:
    """``dumps`` as UTF-8 bytes."""
    try:
        return _encoder.encode(message)
    except UnicodeEncodeError:
        return _escaped(message).encode()


def _escaped(message: Message | dict[str, Any]) -> str:
    """The rare message holding lone surrogates: ASCII JSON, every other character escaped."""
    return json.dumps(jsonable(message), separators=(",", ":"))


def loads(
    text: str | bytes, max_bytes: int = MAX_TEXT_BYTES, error: type[ValueError] = LinkError
) -> dict[str, Any]:
    """Parse a text message into a dict with a string ``type``; ``error`` (``LinkError``)
    naming what is wrong otherwise. The browser protocol parses its messages with it (and
    validates them with its pydantic models)."""
    size = (
        len(text)
        if isinstance(text, bytes) or text.isascii()
        else len(text.encode("utf-8", "surrogatepass"))
    )  # the limit is in bytes, not characters
    if size > max_bytes:
        raise error(f"message of {size} bytes exceeds {max_bytes}")
    try:
        msg = json.loads(text)
    except RecursionError:
        raise error("not JSON: nested too deeply") from None
    except ValueError as e:  # bad JSON, bad UTF-8, an integer of more than 4300 digits
        raise error(f"not JSON: {e}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise error("a message is a JSON object with a string 'type'")
    return msg


def jsonable(value: Any) -> Any:
    """The one finite-number helper: ``value`` with numpy scalars and arrays as Python ones,
    messages as dicts and non-finite floats as None (a lone float too: ``jsonable(nan)`` is
    None). For what is not encoded by ``dumps`` (a FastAPI response, ``json.dumps``)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, msgspec.Struct):
        return jsonable(msgspec.to_builtins(value))
    if hasattr(value, "tolist"):  # numpy array or scalar
        return jsonable(value.tolist())
    return value


# -- the schema: one class per message ---------------------------------------------------------
#
# Every text message of the link is one of the msgspec structs below, tagged by its ``type``
# (``tag_field``): ``dumps(Strike(...))`` is the message's JSON, ``decode_engine`` and
# ``decode_command`` parse and validate one. ``docs/protocol.md`` says why msgspec.

MAX_FORCE_N = 500.0
BellNumber = Annotated[int, msgspec.Meta(ge=1, le=128)]
ForceN = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_FORCE_N)]
MidiByte = Annotated[int, msgspec.Meta(ge=0, le=127)]
Seq = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]


class Message(msgspec.Struct, tag_field="type", kw_only=True):
    """A JSON message of either protocol; its ``type`` is its class's tag. It reads like the
    dict it is on the wire too (``msg["bell"]``, ``msg.get("t")``, ``dict(msg)``), for code
    that handles messages of any kind (relays, recorders, tests)."""

    @property
    def type(self) -> str:
        return self.__struct_config__.tag  # type: ignore[return-value]

    def keys(self) -> list[str]:
        return [
            "type",
            *(k for k in self.__struct_fields__ if getattr(self, k) is not msgspec.UNSET),
        ]

    def __getitem__(self, key: str) -> Any:
        if key == "type":
            return self.type
        if key not in self.__struct_fields__ or getattr(self, key) is msgspec.UNSET:
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        try:
            return self[key]
        except KeyError:
            return default

    def __contains__(self, key: object) -> bool:
        return key == "type" or (
            isinstance(key, str)
            and key in self.__struct_fields__
            and getattr(self, key) is not msgspec.UNSET
        )

    def items(self) -> list[tuple[str, Any]]:
        return [(k, self[k]) for k in self.keys()]


# engine → server


class Hello(Message, tag="hello", kw_only=True):
    """First message of every connection. ``sched``: the loop's scheduler (``"fifo"``,
    ``"other"``), or None while the loop has not started (its ``health`` says it from then)."""

    version: int
    token: str
    engine: str
    profile: str
    bells: list[int]
    tick_s: float | None = None
    dt_s: float | None = None
    sched: str | None = None


class Strike(Message, tag="strike", kw_only=True):
    """A strike, sent the tick the clapper meets the bell; numbered ``seq`` from 1 per engine
    run. ``t``: engine time of the impact (s). ``contact_s`` and ``resting`` are None at the
    impact: its ``StrikeEnd`` follows with them (within the profile's ``resting_after_s``, 20
    ms). A whole strike (in process, recorded, replayed) carries them."""

    seq: Annotated[int, msgspec.Meta(ge=1)]
    bell: int
    t: float
    velocity_m_s: float
    still_moving: bool
    contact_s: float | None = None
    resting: bool | None = None

    @property
    def whole(self) -> bool:
        """Its contact is known: no ``StrikeEnd`` is to come."""
        return self.contact_s is not None


class StrikeEnd(Message, tag="strike_end", kw_only=True):
    """The end of strike ``seq`` of ``bell``: the clapper left the bell after ``contact_s``, or
    stayed on it (``resting``: it damps the sound from then). ``t``: engine time of the end
    (the impact's ``t`` + ``contact_s``). Always after its strike, on the same link."""

    seq: Annotated[int, msgspec.Meta(ge=1)]
    bell: int
    t: float
    contact_s: float
    resting: bool


class Health(Message, tag="health", kw_only=True):
    """Every 0.5 s: the loop's statistics (``loop``: ``ticks``, ``missed_ticks``,
    ``lateness_us``, ``step_us``, ``sched``, ``recent``), counters and the device's health."""

    t: float
    loop: dict[str, Any]
    strikes: int
    errors: int
    overflows: int
    device: dict[str, Any] | None = None
    # added by a server sharing its rooms through Redis (``docs/scaling.md``): this process's
    # link to it, ``connected``, ``since`` (wall-clock time of the latest change), ``lost_count``
    redis: dict[str, Any] | msgspec.UnsetType = msgspec.UNSET


class Fault(Message, tag="fault", kw_only=True):
    """A device fault raised or cleared (with ``device``), or the loop's own overrun
    (``raised: ["TIMER"]`` with ``missed_ticks``, no ``device``)."""

    t: float
    raised: list[str]
    cleared: list[str]
    device: dict[str, Any] | None | msgspec.UnsetType = msgspec.UNSET
    missed_ticks: int | msgspec.UnsetType = msgspec.UNSET


class CueEvent(Message, tag="cue", kw_only=True):
    """A cue's haptic tick starts at engine time ``t``."""

    t: float


class Pong(Message, tag="pong", kw_only=True):
    """Answers ``Ping``: its ``id`` echoed, the engine's time ``t``."""

    id: int | None
    t: float


class ProfileApplied(Message, tag="profile_applied", kw_only=True):
    """A ``Profile`` command took effect."""

    t: float
    profile: str


class Error(Message, tag="error", kw_only=True):
    """Something refused: an engine's refused command (``command``: its type, nothing
    changed), an engine's unreadable message, the server's refused hello."""

    message: str
    command: str | None | msgspec.UnsetType = msgspec.UNSET


# server → engine


class Welcome(Message, tag="welcome", kw_only=True):
    """Answers ``Hello``: the first strike number the server does not hold whole (the engine
    resends from there, each strike and, once known, its end)."""

    resend_from: Annotated[int, msgspec.Meta(ge=1)]


class Ack(Message, tag="ack", kw_only=True):
    """Strikes up to ``seq`` are held by the server, each whole (its ``StrikeEnd`` too)."""

    seq: Seq


class ForceCommand(Message, tag="force", kw_only=True):
    """Press (ramp to ``force_n`` in 5 ms and keep it), hold, release (ramp to zero) or drag
    (follow ``force_n`` at once) a baton. ``force_n`` is required to press and drag."""

    bell: BellNumber
    action: Literal["press", "hold", "release", "drag"]
    force_n: ForceN | None = None

    def __post_init__(self) -> None:
        if self.action in ("press", "drag"):
            if self.force_n is None:
                raise ValueError(f"'force_n' is required to {self.action}")
        else:
            self.force_n = 0.0


class StrokeCommand(Message, tag="stroke", kw_only=True):
    """A half-sine press of ``peak_n`` lasting ``press_s``, ended by the strike."""

    bell: BellNumber
    peak_n: ForceN
    press_s: Annotated[float, msgspec.Meta(ge=0.01, le=2.0)]


class NoteCommand(Message, tag="note", kw_only=True):
    """A clavier key by its written MIDI number; velocity 0 is a note-off."""

    key: MidiByte
    velocity: MidiByte


class CueCommand(Message, tag="cue", kw_only=True):
    """A 30 ms haptic nudge of every device baton: once (``tick``), on every beat at ``bpm``
    (``metronome``), or ``stop`` the metronome."""

    kind: Literal["tick", "metronome", "stop"]
    bpm: Annotated[float, msgspec.Meta(ge=20.0, le=300.0)] = 120.0
    bell: BellNumber | None = None


class Profile(Message, tag="profile", kw_only=True):
    """A whole profile document (``profiles/schema.json``) to apply without a restart."""

    profile: dict[str, Any]


class Ping(Message, tag="ping", kw_only=True):
    """Clock sync: the engine answers ``Pong`` with its time."""

    id: int


# performances: a piece played into the model on engine time (issue 16)

MAX_PERFORMANCE_STROKES = 4000  # one ``perform`` command, well within MAX_TEXT_BYTES
MAX_PERFORMANCE_S = 1800.0  # half an hour


class PerformStroke(msgspec.Struct, array_like=True, frozen=True):
    """One stroke of a performance, on the wire as ``[t, bell, peak_n, press_s]`` (4,000 of
    them fit one message): at ``t`` s from the performance's start, bell ``bell`` gets a
    half-sine press of ``peak_n`` (N) lasting ``press_s`` (s)."""

    t: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_PERFORMANCE_S)]
    bell: BellNumber
    peak_n: ForceN
    press_s: Annotated[float, msgspec.Meta(ge=0.01, le=2.0)]


class PerformCommand(Message, tag="perform", kw_only=True):
    """Play ``strokes`` (in time order) through the model, from ``lead_s`` after the engine
    takes the command; the engine answers ``PerformanceEvent`` (``playing``, with its start),
    or ``Error`` (``command: "perform"``) if a performance plays already or a bell is not its."""

    id: Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
    strokes: Annotated[
        list[PerformStroke], msgspec.Meta(min_length=1, max_length=MAX_PERFORMANCE_STROKES)
    ]
    lead_s: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 0.2


class StopPerformance(Message, tag="stop_performance", kw_only=True):
    """Stop the performance now (``id``: that one only, if given): every stroke under way ends,
    every following hand lifts, every held force is released."""

    id: str | None = None


class PerformanceEvent(Message, tag="performance", kw_only=True):
    """A performance started (``playing``: ``start_s`` the engine time of its t = 0), ended
    after its last stroke (``finished``) or was stopped (``stopped``); ``t`` the engine time of
    the event, ``strokes`` its strokes, ``played`` those started so far."""

    id: str
    state: Literal["playing", "finished", "stopped"]
    t: float
    start_s: float
    strokes: int
    played: int


FORCE_ACTIONS = ("press", "hold", "release", "drag")
CUE_KINDS = ("tick", "metronome", "stop")

EngineMessage = (
    Hello
    | Strike
    | StrikeEnd
    | Health
    | Fault
    | CueEvent
    | Pong
    | ProfileApplied
    | Error
    | PerformanceEvent
)
Command = (
    Welcome
    | Ack
    | ForceCommand
    | StrokeCommand
    | NoteCommand
    | CueCommand
    | Profile
    | Ping
    | Error
    | PerformCommand
    | StopPerformance
)
ENGINE_MESSAGES: tuple[type[Message], ...] = (
    Hello,
    Strike,
    StrikeEnd,
    Health,
    Fault,
    CueEvent,
    Pong,
    ProfileApplied,
    Error,
    PerformanceEvent,
)
COMMANDS: tuple[type[Message], ...] = (
    Welcome,
    Ack,
    ForceCommand,
    StrokeCommand,
    NoteCommand,
    CueCommand,
    Profile,
    Ping,
    Error,
    PerformCommand,
    StopPerformance,
)
_engine_decoder = msgspec.json.Decoder(EngineMessage)
_command_decoder = msgspec.json.Decoder(Command)


def _invalid(
    text: str | bytes | dict[str, Any], e: Exception, expected: tuple[type[Message], ...]
) -> LinkError:
    """``e`` as a ``LinkError`` that starts with the message's type (or names the type as
    unknown)."""
    kind = text.get("type") if isinstance(text, dict) else None
    if kind is None:
        with contextlib.suppress(Exception):
            kind = msgspec.json.decode(text, type=_Typed).type  # type: ignore[arg-type]
    if not isinstance(kind, str):
        return LinkError(str(e))
    if str(e).endswith("at `$.type`"):
        names = dict.fromkeys(c.__struct_config__.tag for c in expected)
        return LinkError(
            f"unknown message type {kind[:40]!r} (expected one of {', '.join(map(str, names))})"
        )
    return LinkError(f"{kind}: {e}")


class _Typed(msgspec.Struct):
    type: str


def _check_size(text: str | bytes) -> None:
    size = (
        len(text)
        if isinstance(text, bytes) or text.isascii()
        else len(text.encode("utf-8", "surrogatepass"))
    )
    if size > MAX_TEXT_BYTES:
        raise LinkError(f"message of {size} bytes exceeds {MAX_TEXT_BYTES}")


def decode_engine(text: str | bytes) -> EngineMessage:
    """One engine → server text message, typed and validated; ``LinkError`` naming what is
    wrong otherwise."""
    _check_size(text)
    try:
        return _engine_decoder.decode(text)
    except (msgspec.DecodeError, msgspec.ValidationError) as e:
        raise _invalid(text, e, ENGINE_MESSAGES) from None


def decode_command(text: str | bytes | dict[str, Any] | Message) -> Command:
    """One server → engine message (text, or a dict or message handed over in process),
    typed and validated; ``LinkError`` naming what is wrong otherwise, e.g. ``force: Expected
    `float` <= 500.0 - at `$.force_n```."""
    if isinstance(text, COMMANDS):
        return text  # type: ignore[return-value]
    try:
        if isinstance(text, Message):  # another struct of that type: checked as its dict
            text = msgspec.to_builtins(text)
        if isinstance(text, dict):
            return cast(Command, msgspec.convert(text, Command))
        _check_size(text)
        return _command_decoder.decode(text)
    except (msgspec.DecodeError, msgspec.ValidationError) as e:
        raise _invalid(text, e, COMMANDS) from None  # type: ignore[arg-type]


def parse_hello(text: str | bytes) -> Hello:
    """An engine's hello, validated (not its token: the server checks that)."""
    try:
        msg = decode_engine(text)
    except LinkError as e:
        raise LinkError(f"hello: {e}") from None
    if not isinstance(msg, Hello):
        raise LinkError(f"expected 'hello' first, got '{msg.type}'")
    if msg.version != LINK_VERSION:
        raise LinkError(f"hello: link version {msg.version}, this server speaks {LINK_VERSION}")
    return msg
