"""The engine ↔ server link, version 1: the one source of truth for its messages.

A WebSocket that the engine opens to the server (``ws://HOST:PORT/engine``), so that an engine
beside the actuator can dial a server anywhere. Text messages are JSON objects with a ``type``;
state frames are binary (``encode_state``). ``docs/protocol.md`` documents every message; this
module validates them (``parse_*`` raise ``LinkError`` naming what is wrong) and builds them.

Engine → server: ``hello`` (first; carries the token), ``strike`` (at once, numbered from 1,
kept until acknowledged and resent after a reconnect: never dropped), binary ``state`` (about
60 Hz, newest wins), ``health`` (every 0.5 s), ``fault`` (as it happens), ``pong``, ``error``.
Server → engine: ``welcome`` (answers hello: where to resume strikes), ``ack``, ``force``,
``stroke``, ``profile``, ``cue``, ``ping``.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

LINK_VERSION = 1
MAX_TEXT_BYTES = 256 * 1024  # a profile document fits; anything larger is refused
STATE_MAGIC = b"CS"
STATE_KIND = 1
_STATE_HEADER = struct.Struct("<2sBBIdH")  # magic, version, kind, seq, engine time s, n bells
STATE_HEADER_BYTES = _STATE_HEADER.size
STATE_FLAG_RESTING = 1
STATE_FLAG_CONTACT = 2
FORCE_ACTIONS = ("press", "hold", "release", "drag")
CUE_KINDS = ("tick", "metronome", "stop")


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


def encode_state(seq: int, time_s: float, baton: np.ndarray, crank: np.ndarray,
                 clapper: np.ndarray, force: np.ndarray, flags: np.ndarray) -> bytes:
    """A binary state frame: header, then four float32 arrays and one uint8 array of n bells."""
    n = baton.size
    head = _STATE_HEADER.pack(STATE_MAGIC, LINK_VERSION, STATE_KIND, seq & 0xFFFFFFFF,
                              time_s, n)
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


def dumps(message: dict[str, Any]) -> str:
    """A JSON text message (no NaN: JSON has none)."""
    return json.dumps(message, allow_nan=False, separators=(",", ":"))


def loads(text: str | bytes, max_bytes: int = MAX_TEXT_BYTES,
          error: type[ValueError] = LinkError) -> dict[str, Any]:
    """Parse a text message into a dict with a string ``type``; ``error`` (``LinkError``)
    naming what is wrong otherwise. The browser protocol parses its messages with it too."""
    size = len(text) if isinstance(text, bytes) or text.isascii() else len(
        text.encode("utf-8", "surrogatepass"))  # the limit is in bytes, not characters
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


def _number(msg: dict[str, Any], key: str, lo: float, hi: float) -> float:
    v = msg.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise LinkError(f"{msg['type']}: '{key}' must be a finite number")
    if not lo <= v <= hi:
        raise LinkError(f"{msg['type']}: '{key}' = {v} is outside [{lo}, {hi}]")
    return float(v)


def _integer(msg: dict[str, Any], key: str, lo: int, hi: int) -> int:
    v = msg.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise LinkError(f"{msg['type']}: '{key}' must be an integer")
    if not lo <= v <= hi:
        raise LinkError(f"{msg['type']}: '{key}' = {v} is outside [{lo}, {hi}]")
    return v


@dataclass(frozen=True)
class ForceCommand:
    bell: int
    action: str
    force_n: float


@dataclass(frozen=True)
class StrokeCommand:
    bell: int
    peak_n: float
    press_s: float


@dataclass(frozen=True)
class NoteCommand:
    key: int
    velocity: int  # 0: note-off


@dataclass(frozen=True)
class CueCommand:
    kind: str
    bpm: float
    bell: int | None


MAX_FORCE_N = 500.0


def parse_command(msg: dict[str, Any]
                  ) -> ForceCommand | StrokeCommand | NoteCommand | CueCommand | int:
    """Validate a server → engine command (``force``, ``stroke``, ``note``, ``cue``, ``ack``);
    an ``ack`` gives its sequence number."""
    kind = msg["type"]
    if kind == "force":
        action = msg.get("action")
        if action not in FORCE_ACTIONS:
            raise LinkError(f"force: 'action' must be one of {', '.join(FORCE_ACTIONS)}")
        force = _number(msg, "force_n", 0.0, MAX_FORCE_N) if action in ("press", "drag") else 0.0
        return ForceCommand(_integer(msg, "bell", 1, 128), str(action), force)
    if kind == "stroke":
        return StrokeCommand(_integer(msg, "bell", 1, 128),
                             _number(msg, "peak_n", 0.0, MAX_FORCE_N),
                             _number(msg, "press_s", 0.01, 2.0))
    if kind == "note":
        return NoteCommand(_integer(msg, "key", 0, 127), _integer(msg, "velocity", 0, 127))
    if kind == "cue":
        cue = msg.get("kind")
        if cue not in CUE_KINDS:
            raise LinkError(f"cue: 'kind' must be one of {', '.join(CUE_KINDS)}")
        bpm = _number(msg, "bpm", 20.0, 300.0) if cue == "metronome" else 0.0
        bell = _integer(msg, "bell", 1, 128) if msg.get("bell") is not None else None
        return CueCommand(str(cue), bpm, bell)
    if kind == "ack":
        return _integer(msg, "seq", 0, 2**63)
    raise LinkError(f"unknown command type '{kind}' (expected force, stroke, note, cue, "
                    f"ack, profile, ping)")


def strike_message(seq: int, bell: int, time_s: float, velocity_m_s: float, contact_s: float,
                   still_moving: bool, resting: bool) -> dict[str, Any]:
    return {"type": "strike", "seq": seq, "bell": bell, "t": time_s,
            "velocity_m_s": velocity_m_s, "contact_s": contact_s,
            "still_moving": still_moving, "resting": resting}


def hello_message(token: str, engine_id: str, profile: str, bells: list[int], tick_s: float,
                  dt_s: float, sched: str | None) -> dict[str, Any]:
    """``sched``: the loop's scheduler (``"fifo"``, ``"other"``), or None while the loop has not
    started (its ``health`` messages say it from then on)."""
    return {"type": "hello", "version": LINK_VERSION, "token": token, "engine": engine_id,
            "profile": profile, "bells": bells, "tick_s": tick_s, "dt_s": dt_s,
            "sched": sched}


def parse_hello(msg: dict[str, Any]) -> dict[str, Any]:
    """Validate an engine's hello (not its token: the server checks that)."""
    if msg.get("type") != "hello":
        raise LinkError(f"expected 'hello' first, got '{msg.get('type')}'")
    if msg.get("version") != LINK_VERSION:
        raise LinkError(f"hello: link version {msg.get('version')}, this server speaks "
                        f"{LINK_VERSION}")
    for key, kind in (("token", str), ("engine", str), ("profile", str), ("bells", list)):
        if not isinstance(msg.get(key), kind):
            raise LinkError(f"hello: '{key}' must be a {kind.__name__}")
    return msg
