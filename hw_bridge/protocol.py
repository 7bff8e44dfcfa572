"""The wire protocol between the host and an actuator controller, sans I/O.

Bytes in, messages out: no sockets, no threads, no clocks. ``encode(msg)`` gives one complete
frame; ``Decoder.feed(data)`` takes any chunk of a byte stream (or one UDP datagram) and returns
the messages completed by it. ``docs/hardware.md`` is the same contract for firmware authors.

Exceptions::

    encode()                ValueError   a field has no wire form: an index outside 0..255, more
                                         than MAX_BATONS batons, a name over 255 bytes, a NaN
                            TypeError    not a message
    cobs_decode()           ValueError   not a COBS encoding
    Decoder.feed()          nothing: bad bytes are counted in ``Decoder.stats`` and skipped
    SequenceTracker         nothing

None of ``hw_bridge.errors`` is raised here; those belong to the channels and the safety layer.

Framing: a frame is ``COBS(payload) + b"\\x00"``, in a serial byte stream or one per datagram.
COBS (Consistent Overhead Byte Stuffing) removes every 0x00 from the payload, so 0x00 marks a
frame's end and nothing else: a receiver that joins mid-stream, or meets garbage, loses at most
the frame it is in and is in step again at the next 0x00. The cost is bounded: one byte per 254
payload bytes, plus one (no escape sequences that could double a frame).

Payload, all little-endian; ``crc16`` is CRC-16/CCITT-FALSE over every byte before it::

    offset  size  field
    0       1     version   PROTOCOL_VERSION
    1       1     type      MessageType
    2       2     seq       u16, the sender's sequence number, +1 per frame, wrapping
    4       4     time_us   u32, the sender's clock in microseconds, wrapping
    8       n     body      by type, below
    8+n     2     crc16     u16

    type                 body (per baton: ``count`` times)
    0x01 HELLO           watchdog_ms u16
    0x02 COMMAND         count u8 | index u8, flags u8 (bit 0 enable), position_um i32,
                                    velocity_um_s i32
    0x03 LIMITS          count u8 | index u8, max_force_mN u32, max_velocity_um_s u32,
                                    min_position_um i32, max_position_um i32
    0x81 CAPABILITIES    n_batons u8, max_force_mN u32, max_velocity_um_s u32, travel_um u32,
                         name_len u8, name (utf-8, name_len bytes)
    0x82 STATE           echo_seq u16, count u8 | index u8, force_mN i32, position_um i32,
                                    velocity_um_s i32, status u8, faults u8

The messages are in SI (m, m/s, N); the wire is in µm, µm/s and mN, rounded to the nearest
integer (ties to even). A value outside its integer's range is clamped to the range on encode
(so a wild command saturates instead of wrapping to the opposite sign); ``seq`` and ``time_us``
wrap (they are counters); ``status`` and ``faults`` keep their low 8 bits. The ``version`` of
``Hello`` and ``Capabilities`` is the header byte; every other message sends PROTOCOL_VERSION.
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum

from .messages import (
    MAX_BATONS,
    PROTOCOL_VERSION,
    BatonCommand,
    BatonLimits,
    BatonState,
    Capabilities,
    Command,
    Fault,
    Hello,
    Limits,
    Message,
    State,
    Status,
)

__all__ = [
    "MAX_FRAME",
    "Decoder",
    "DecoderStats",
    "MessageType",
    "SequenceTracker",
    "cobs_decode",
    "cobs_encode",
    "crc16",
    "encode",
]

MAX_FRAME = 2048
"""Longest encoded frame (without its 0x00) the decoder buffers; longer ones are dropped.
The longest real frame, a ``State`` of MAX_BATONS batons, is under 1000 bytes."""


class MessageType(IntEnum):
    """The ``type`` byte: host → device below 0x80, device → host from 0x80."""

    HELLO = 0x01
    COMMAND = 0x02
    LIMITS = 0x03
    CAPABILITIES = 0x81
    STATE = 0x82


_HEADER = struct.Struct("<BBHI")
_CRC = struct.Struct("<H")
_HELLO = struct.Struct("<H")
_COMMAND = struct.Struct("<BBii")
_LIMITS = struct.Struct("<BIIii")
_CAPS = struct.Struct("<BIIIB")
_STATE_HEAD = struct.Struct("<HB")
_STATE = struct.Struct("<BiiiBB")
_MIN_PAYLOAD = _HEADER.size + _CRC.size

_I32 = (-(2**31), 2**31 - 1)
_U32 = (0, 2**32 - 1)
_MICRO = 1_000_000  # m → µm, m/s → µm/s
_MILLI = 1_000  # N → mN

_CODES: dict[type, MessageType] = {
    Hello: MessageType.HELLO,
    Command: MessageType.COMMAND,
    Limits: MessageType.LIMITS,
    Capabilities: MessageType.CAPABILITIES,
    State: MessageType.STATE,
}


# --- checksums and byte stuffing -----------------------------------------------------------


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor).
    Check value: ``crc16(b"123456789") == 0x29B1``."""
    return binascii.crc_hqx(data, 0xFFFF)


_CODE = [bytes((n + 1,)) for n in range(254)]


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` with every 0x00 removed.

    Each run of up to 254 non-zero bytes is preceded by a code byte, its length + 1; a code
    below 0xFF also stands for the 0x00 that followed the run (except at the very end). The
    result is 1 byte longer than ``data`` per 254 bytes, plus one, and contains no 0x00.
    """
    parts = bytes(data).split(b"\x00")
    if all(len(p) < 254 for p in parts):  # every short frame: one code byte per zero
        return b"".join([_CODE[len(p)] + p for p in parts])
    out = bytearray()
    last = len(parts) - 1
    for i, part in enumerate(parts):
        pos = 0
        while len(part) - pos >= 254:
            out.append(0xFF)
            out += part[pos : pos + 254]
            pos += 254
        rest = len(part) - pos
        # A final run that ended exactly on a 0xFF block needs no empty block after it.
        if rest or pos == 0 or i < last:
            out.append(rest + 1)
            out += part[pos:]
    return bytes(out)


def _cobs_decode(frame: bytes) -> bytes | None:
    """The inverse of ``cobs_encode``, or None if ``frame`` is not a COBS encoding."""
    n = len(frame)
    if n == 0 or 0 in frame:  # (no byte of an encoding is zero, its code bytes neither)
        return None
    runs = []  # the zero-free runs, each followed by a zero but the last
    run = b""
    i = 0
    while i < n:
        code = frame[i]
        end = i + code
        if end > n:
            return None
        block = frame[i + 1 : end]
        if code == 0xFF:  # a full block: the run goes on into the next one
            run += block
        else:
            runs.append(run + block if run else block)
            run = b""
        i = end
    if run:  # (ended on a full block: no zero after it)
        runs.append(run)
    return b"\x00".join(runs)


def cobs_decode(frame: bytes) -> bytes:
    """The inverse of ``cobs_encode`` (``frame`` without its 0x00 delimiter).
    Raises ``ValueError`` if ``frame`` is not a COBS encoding."""
    data = _cobs_decode(frame)
    if data is None:
        raise ValueError("not a COBS encoding: a zero byte, or a code byte past the end")
    return data


# --- encoding --------------------------------------------------------------------------------


def _field(name: str, i: int) -> str:
    return name if i < 0 else f"batons[{i}].{name}"


def _fixed(value: float, scale: int, bounds: tuple[int, int], name: str, i: int = -1) -> int:
    """``value * scale`` rounded, clamped to ``bounds``."""
    lo, hi = bounds
    x = value * scale
    if x != x:
        raise ValueError(f"{_field(name, i)} is NaN")
    if x <= lo:
        return lo
    if x >= hi:
        return hi
    return round(x)


def _u8(value: int, name: str, top: int = 255, i: int = -1) -> int:
    if not 0 <= value <= top:
        raise ValueError(f"{_field(name, i)} = {value!r} is outside 0..{top}")
    return value


def _count(batons: tuple[object, ...]) -> bytes:
    return bytes((_u8(len(batons), "len(batons)", MAX_BATONS),))


def _body(msg: Message) -> bytes:
    if isinstance(msg, Command):
        return _count(msg.batons) + b"".join(
            _COMMAND.pack(
                _u8(b.index, "index", i=i),
                1 if b.enable else 0,
                _fixed(b.position_m, _MICRO, _I32, "position_m", i),
                _fixed(b.velocity_m_s, _MICRO, _I32, "velocity_m_s", i),
            )
            for i, b in enumerate(msg.batons)
        )
    if isinstance(msg, State):
        count = _u8(len(msg.batons), "len(batons)", MAX_BATONS)
        return _STATE_HEAD.pack(msg.echo_seq & 0xFFFF, count) + b"".join(
            _STATE.pack(
                _u8(b.index, "index", i=i),
                _fixed(b.force_n, _MILLI, _I32, "force_n", i),
                _fixed(b.position_m, _MICRO, _I32, "position_m", i),
                _fixed(b.velocity_m_s, _MICRO, _I32, "velocity_m_s", i),
                int(b.status) & 0xFF,
                int(b.faults) & 0xFF,
            )
            for i, b in enumerate(msg.batons)
        )
    if isinstance(msg, Hello):
        return _HELLO.pack(min(max(msg.watchdog_ms, 0), 0xFFFF))
    if isinstance(msg, Limits):
        return _count(msg.batons) + b"".join(
            _LIMITS.pack(
                _u8(b.index, "index", i=i),
                _fixed(b.max_force_n, _MILLI, _U32, "max_force_n", i),
                _fixed(b.max_velocity_m_s, _MICRO, _U32, "max_velocity_m_s", i),
                _fixed(b.min_position_m, _MICRO, _I32, "min_position_m", i),
                _fixed(b.max_position_m, _MICRO, _I32, "max_position_m", i),
            )
            for i, b in enumerate(msg.batons)
        )
    if isinstance(msg, Capabilities):
        name = msg.name.encode("utf-8")
        if len(name) > 255:
            raise ValueError(f"name is {len(name)} bytes of UTF-8, more than 255")
        return (
            _CAPS.pack(
                _u8(msg.n_batons, "n_batons"),
                _fixed(msg.max_force_n, _MILLI, _U32, "max_force_n"),
                _fixed(msg.max_velocity_m_s, _MICRO, _U32, "max_velocity_m_s"),
                _fixed(msg.travel_m, _MICRO, _U32, "travel_m"),
                len(name),
            )
            + name
        )
    raise TypeError(f"not a hw_bridge message: {type(msg).__name__}")


def encode(msg: Message) -> bytes:
    """One complete frame for ``msg``: ``COBS(header + body + crc16) + b"\\x00"``.

    Raises ``ValueError`` naming the field when it has no wire form (see the module
    docstring); out-of-range physical values are clamped, not refused.
    """
    body = _body(msg)  # first: raises TypeError for a non-message
    version = msg.version if isinstance(msg, Hello | Capabilities) else PROTOCOL_VERSION
    head = _HEADER.pack(
        _u8(version, "version"), _CODES[type(msg)], msg.seq & 0xFFFF, msg.time_us & 0xFFFFFFFF
    )
    payload = head + body
    return cobs_encode(payload + _CRC.pack(crc16(payload))) + b"\x00"


# --- decoding --------------------------------------------------------------------------------


def _parse_hello(seq: int, time_us: int, body: bytes) -> Message | None:
    if len(body) != _HELLO.size:
        return None
    return Hello(seq, time_us, _HELLO.unpack(body)[0], PROTOCOL_VERSION)


def _batons(body: bytes, offset: int, item: struct.Struct) -> Iterable[tuple[int, ...]] | None:
    """The per-baton records after the count byte at ``offset``, or None if the length or the
    count is wrong."""
    if len(body) <= offset:
        return None
    count = body[offset]
    start = offset + 1
    if count > MAX_BATONS or len(body) != start + count * item.size:
        return None
    return item.iter_unpack(body[start:])


def _parse_command(seq: int, time_us: int, body: bytes) -> Message | None:
    rows = _batons(body, 0, _COMMAND)
    if rows is None:
        return None
    return Command(
        seq,
        time_us,
        tuple(BatonCommand(i, bool(f & 1), p / _MICRO, v / _MICRO) for i, f, p, v in rows),
    )


def _parse_limits(seq: int, time_us: int, body: bytes) -> Message | None:
    rows = _batons(body, 0, _LIMITS)
    if rows is None:
        return None
    return Limits(
        seq,
        time_us,
        tuple(
            BatonLimits(i, f / _MILLI, v / _MICRO, lo / _MICRO, hi / _MICRO)
            for i, f, v, lo, hi in rows
        ),
    )


def _parse_capabilities(seq: int, time_us: int, body: bytes) -> Message | None:
    if len(body) < _CAPS.size:
        return None
    n, force, velocity, travel, name_len = _CAPS.unpack_from(body)
    if len(body) != _CAPS.size + name_len:
        return None
    name = body[_CAPS.size :].decode("utf-8", errors="replace")
    return Capabilities(
        seq,
        time_us,
        n,
        force / _MILLI,
        velocity / _MICRO,
        travel / _MICRO,
        name,
        PROTOCOL_VERSION,
    )


# every byte's flags, made once: a state carries two per baton, a thousand times a second
_STATUS_OF = tuple(Status(k) for k in range(256))
_FAULT_OF = tuple(Fault(k) for k in range(256))


def _parse_state(seq: int, time_us: int, body: bytes) -> Message | None:
    rows = _batons(body, 2, _STATE)
    if rows is None:
        return None
    return State(
        seq,
        time_us,
        _HELLO.unpack_from(body)[0],
        tuple(
            BatonState(i, f / _MILLI, p / _MICRO, v / _MICRO, _STATUS_OF[s], _FAULT_OF[fl])
            for i, f, p, v, s, fl in rows
        ),
    )


_PARSERS: dict[int, Callable[[int, int, bytes], Message | None]] = {
    MessageType.HELLO: _parse_hello,
    MessageType.COMMAND: _parse_command,
    MessageType.LIMITS: _parse_limits,
    MessageType.CAPABILITIES: _parse_capabilities,
    MessageType.STATE: _parse_state,
}


@dataclass(frozen=True)
class DecoderStats:
    """What a ``Decoder`` has seen. Every frame (a non-empty run of bytes ended by 0x00) is
    counted once: in ``frames`` if it gave a message, else in exactly one other counter."""

    frames: int = 0  # decoded into a message
    bad_cobs: int = 0  # not a COBS encoding
    bad_crc: int = 0  # the checksum does not match
    bad_length: int = 0  # payload shorter than a header, or body not the size its type says
    bad_version: int = 0  # header version is not PROTOCOL_VERSION
    unknown_type: int = 0  # no such type byte
    unexpected: int = 0  # a real type, but not one this decoder accepts (wrong direction)
    oversize: int = 0  # longer than MAX_FRAME: dropped unbuffered
    garbage_bytes: int = 0  # bytes of dropped frames, their 0x00 included

    @property
    def dropped(self) -> int:
        """Frames that gave no message."""
        return (
            self.bad_cobs
            + self.bad_crc
            + self.bad_length
            + self.bad_version
            + self.unknown_type
            + self.unexpected
            + self.oversize
        )


class Decoder:
    """Frames out of a byte stream, in any chunking; never raises for bad bytes.

    ``accept``: the message classes to return (``DEVICE_MESSAGES`` on the host); others are
    counted as ``unexpected`` and skipped. ``None`` accepts every type. A lone 0x00 (an empty
    frame) is idle filler, ignored and not counted. For datagrams, ``feed(b"\\x00" + datagram)``
    keeps a damaged datagram's tail from spoiling the next one.
    """

    def __init__(self, accept: Iterable[type[Message]] | None = None) -> None:
        if accept is None:
            self._accept = frozenset(_CODES.values())
        else:
            self._accept = frozenset(_CODES[cls] for cls in accept)
        self._buffer = bytearray()
        self._overflow = False  # discarding an oversize frame until its 0x00
        self._counts = dict.fromkeys(
            (
                "frames",
                "bad_cobs",
                "bad_crc",
                "bad_length",
                "bad_version",
                "unknown_type",
                "unexpected",
                "oversize",
                "garbage_bytes",
            ),
            0,
        )

    @property
    def stats(self) -> DecoderStats:
        return DecoderStats(**self._counts)

    @property
    def pending(self) -> int:
        """Bytes held of an unfinished frame."""
        return len(self._buffer)

    def feed(self, data: bytes) -> list[Message]:
        """Take the next bytes of the stream; return the messages whose frames they complete."""
        if not isinstance(data, bytes | bytearray):
            data = bytes(data)
        out: list[Message] = []
        start, n = 0, len(data)
        while start < n:
            end = data.find(0, start)
            if end < 0:
                self._take(data[start:])
                break
            self._take(data[start:end])
            self._finish(out)
            start = end + 1
        return out

    def _take(self, chunk: bytes) -> None:
        if self._overflow:
            self._counts["garbage_bytes"] += len(chunk)
        elif len(self._buffer) + len(chunk) > MAX_FRAME:
            self._counts["garbage_bytes"] += len(self._buffer) + len(chunk)
            self._buffer.clear()
            self._overflow = True
        else:
            self._buffer += chunk

    def _finish(self, out: list[Message]) -> None:
        counts = self._counts
        if self._overflow:
            self._overflow = False
            counts["oversize"] += 1
            counts["garbage_bytes"] += 1
            return
        if not self._buffer:
            return
        frame = bytes(self._buffer)
        self._buffer.clear()
        result = self._decode(frame)
        if isinstance(result, str):
            counts[result] += 1
            counts["garbage_bytes"] += len(frame) + 1
        else:
            counts["frames"] += 1
            out.append(result)

    def _decode(self, frame: bytes) -> Message | str:
        """The message in ``frame``, or the name of the counter that rejects it."""
        payload = _cobs_decode(frame)
        if payload is None:
            return "bad_cobs"
        n = len(payload)
        if n < _MIN_PAYLOAD:
            return "bad_length"
        if crc16(payload[:-2]) != _CRC.unpack_from(payload, n - 2)[0]:
            return "bad_crc"
        version, code, seq, time_us = _HEADER.unpack_from(payload)
        if version != PROTOCOL_VERSION:
            return "bad_version"
        parse = _PARSERS.get(code)
        if parse is None:
            return "unknown_type"
        if code not in self._accept:
            return "unexpected"
        msg = parse(seq, time_us, payload[_HEADER.size : -2])
        return "bad_length" if msg is None else msg


# --- sequence numbers -------------------------------------------------------------------------


class SequenceTracker:
    """Counts the sequence numbers skipped by a peer's frames (16 bits, wrapping).

    A step forward of ``d`` (less than half the range) skips ``d - 1``; a repeat, or a step back
    of at most ``RESTART_BACKWARDS``, is a late or duplicate frame (counted in ``late``, and
    ``last`` stays); a longer step back means the peer restarted its count.
    """

    RESTART_BACKWARDS = 1000

    def __init__(self) -> None:
        self.last: int | None = None
        self.lost = 0
        self.restarts = 0
        self.late = 0

    def reset(self) -> None:
        """Forget ``last`` (a new session: the next number is taken as it comes)."""
        self.last = None

    def observe(self, seq: int) -> int:
        """Take the next received ``seq``; return how many numbers were skipped before it."""
        seq &= 0xFFFF
        last = self.last
        if last is None:
            self.last = seq
            return 0
        step = (seq - last) & 0xFFFF
        if 0 < step < 0x8000:
            self.last = seq
            self.lost += step - 1
            return step - 1
        if (-step) & 0xFFFF > self.RESTART_BACKWARDS:
            self.last = seq
            self.restarts += 1
        else:
            self.late += 1
        return 0
