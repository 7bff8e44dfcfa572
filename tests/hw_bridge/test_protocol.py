"""The sans-I/O wire protocol: framing, fixed point, the decoder's counters, sequence numbers,
and the worked example in docs/hardware.md."""

from __future__ import annotations

import dataclasses
import re
import struct
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw_bridge import (
    DEVICE_MESSAGES,
    MAX_BATONS,
    PROTOCOL_VERSION,
    BatonCommand,
    BatonLimits,
    BatonState,
    Capabilities,
    Command,
    Decoder,
    Fault,
    Hello,
    Limits,
    Message,
    SequenceTracker,
    State,
    Status,
    encode,
)
from hw_bridge.protocol import MAX_FRAME, MessageType, cobs_decode, cobs_encode, crc16

ROOT = Path(__file__).resolve().parents[2]
HARDWARE_MD = ROOT / "docs" / "hardware.md"

# --- strategies: every field within its wire range ------------------------------------------

seqs = st.integers(0, 2**16 - 1)
times = st.integers(0, 2**32 - 1)
indices = st.integers(0, 255)
positions = st.floats(-2000.0, 2000.0)  # m; i32 µm reaches ±2147 m
velocities = st.floats(-2000.0, 2000.0)  # m/s
forces = st.floats(-2.0e6, 2.0e6)  # N; i32 mN reaches ±2.1 MN
max_forces = st.floats(0.0, 4.0e6)  # N; u32 mN
max_velocities = st.floats(0.0, 4000.0)  # m/s; u32 µm/s
statuses = st.integers(0, 15).map(Status)
faults = st.integers(0, 63).map(Fault)
names = st.text(max_size=60).filter(lambda s: len(s.encode("utf-8")) <= 255)


def baton_lists(item: st.SearchStrategy[object]) -> st.SearchStrategy[tuple[object, ...]]:
    return st.lists(item, max_size=6).map(tuple)


hellos = st.builds(Hello, seqs, times, st.integers(0, 2**16 - 1))
commands = st.builds(
    Command,
    seqs,
    times,
    baton_lists(st.builds(BatonCommand, indices, st.booleans(), positions, velocities)),
)
limits = st.builds(
    Limits,
    seqs,
    times,
    baton_lists(st.builds(BatonLimits, indices, max_forces, max_velocities, positions, positions)),
)
capabilities = st.builds(
    Capabilities,
    seqs,
    times,
    st.integers(0, 255),
    max_forces,
    max_velocities,
    max_velocities,
    names,
)
states = st.builds(
    State,
    seqs,
    times,
    seqs,
    baton_lists(st.builds(BatonState, indices, forces, positions, velocities, statuses, faults)),
)
messages = st.one_of(hellos, commands, limits, capabilities, states)


def _um(x: float) -> float:
    return round(x * 1_000_000) / 1_000_000


def _mn(x: float) -> float:
    return round(x * 1_000) / 1_000


def quantised(msg: Message) -> Message:
    """``msg`` as the wire carries it: positions and velocities to 1 µm(/s), forces to 1 mN."""
    r = dataclasses.replace
    if isinstance(msg, Command):
        return r(
            msg,
            batons=tuple(
                r(b, position_m=_um(b.position_m), velocity_m_s=_um(b.velocity_m_s))
                for b in msg.batons
            ),
        )
    if isinstance(msg, Limits):
        return r(
            msg,
            batons=tuple(
                r(
                    b,
                    max_force_n=_mn(b.max_force_n),
                    max_velocity_m_s=_um(b.max_velocity_m_s),
                    min_position_m=_um(b.min_position_m),
                    max_position_m=_um(b.max_position_m),
                )
                for b in msg.batons
            ),
        )
    if isinstance(msg, Capabilities):
        return r(
            msg,
            max_force_n=_mn(msg.max_force_n),
            max_velocity_m_s=_um(msg.max_velocity_m_s),
            travel_m=_um(msg.travel_m),
        )
    if isinstance(msg, State):
        return r(
            msg,
            batons=tuple(
                r(
                    b,
                    force_n=_mn(b.force_n),
                    position_m=_um(b.position_m),
                    velocity_m_s=_um(b.velocity_m_s),
                )
                for b in msg.batons
            ),
        )
    return msg


def decode_one(frame: bytes) -> Message:
    decoder = Decoder()
    out = decoder.feed(frame)
    assert len(out) == 1, decoder.stats
    return out[0]


def raw_frame(payload: bytes) -> bytes:
    """A frame for a hand-made payload (header + body), with a correct CRC."""
    return cobs_encode(payload + struct.pack("<H", crc16(payload))) + b"\x00"


def header(type_code: int, version: int = PROTOCOL_VERSION, seq: int = 1, t: int = 2) -> bytes:
    return struct.pack("<BBHI", version, type_code, seq, t)


def sample_state(n: int = 2) -> State:
    return State(
        seq=40000,
        time_us=123456789,
        echo_seq=39999,
        batons=tuple(
            BatonState(i, 1.5 + i, 0.0125 * i, -0.2, Status.ENABLED | Status.HAND, Fault(0))
            for i in range(n)
        ),
    )


# --- round trips -----------------------------------------------------------------------------


@settings(max_examples=300)
@given(messages)
def test_every_message_round_trips_after_quantisation(msg: Message) -> None:
    frame = encode(msg)
    assert frame.endswith(b"\x00") and frame.count(0) == 1
    decoded = decode_one(frame)
    assert decoded == quantised(msg)
    assert encode(decoded) == frame  # quantisation is idempotent


@given(st.builds(BatonCommand, indices, st.booleans(), positions, velocities))
def test_quantisation_is_to_the_nearest_micrometre(baton: BatonCommand) -> None:
    decoded = decode_one(encode(Command(0, 0, (baton,))))
    assert isinstance(decoded, Command)
    (back,) = decoded.batons
    assert abs(back.position_m - baton.position_m) <= 0.5e-6 * (1 + 1e-9)
    assert abs(back.velocity_m_s - baton.velocity_m_s) <= 0.5e-6 * (1 + 1e-9)


def test_a_full_state_of_max_batons_fits_in_a_frame() -> None:
    state = sample_state(MAX_BATONS)
    frame = encode(state)
    assert len(frame) < MAX_FRAME
    assert decode_one(frame) == quantised(state)


def test_seq_and_time_wrap_flags_keep_eight_bits_and_values_clamp() -> None:
    msg = decode_one(encode(Command(2**16 + 5, 2**32 + 7, (BatonCommand(1, True, 1e9, -1e9),))))
    assert isinstance(msg, Command)
    assert (msg.seq, msg.time_us) == (5, 7)
    assert msg.batons[0].position_m == (2**31 - 1) / 1e6
    assert msg.batons[0].velocity_m_s == -(2**31) / 1e6
    lim = decode_one(encode(Limits(0, 0, (BatonLimits(0, -5.0, float("inf"), -1.0, 1.0),))))
    assert isinstance(lim, Limits)
    assert lim.batons[0].max_force_n == 0.0
    assert lim.batons[0].max_velocity_m_s == (2**32 - 1) / 1e6
    hello = decode_one(encode(Hello(0, 0, watchdog_ms=100_000)))
    assert isinstance(hello, Hello) and hello.watchdog_ms == 0xFFFF


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (Command(0, 0, (BatonCommand(256, True, 0.0),)), r"batons\[0\]\.index"),
        (Command(0, 0, (BatonCommand(-1, True, 0.0),)), r"batons\[0\]\.index"),
        (
            Limits(0, 0, tuple(BatonLimits(i, 1, 1, 0, 1) for i in range(MAX_BATONS + 1))),
            r"len\(batons\)",
        ),
        (
            State(0, 0, 0, tuple(BatonState(i, 0, 0, 0) for i in range(MAX_BATONS + 1))),
            r"len\(batons\)",
        ),
        (
            Command(0, 0, (BatonCommand(0, True, 0.0), BatonCommand(1, True, float("nan")))),
            r"batons\[1\]\.position_m",
        ),
        (Capabilities(0, 0, 1, 1.0, 1.0, 0.05, "é" * 128), "name"),
        (Capabilities(0, 0, 256, 1.0, 1.0, 0.05, "x"), "n_batons"),
        (Hello(0, 0, 50, version=256), "version"),
    ],
)
def test_encode_refuses_what_has_no_wire_form(msg: Message, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        encode(msg)


def test_encode_refuses_a_non_message() -> None:
    with pytest.raises(TypeError, match="BatonCommand"):
        encode(BatonCommand(0, True, 0.0))  # type: ignore[arg-type]


# --- streams: chunking, garbage, resynchronisation ---------------------------------------------


@settings(max_examples=100)
@given(st.lists(messages, max_size=12), st.data())
def test_any_chunking_gives_the_same_messages_in_order(
    msgs: list[Message], data: st.DataObject
) -> None:
    stream = b"".join(encode(m) for m in msgs)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=40)))
    decoder = Decoder()
    out: list[Message] = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        out += decoder.feed(stream[a:b])
    assert out == [quantised(m) for m in msgs]
    assert decoder.stats.frames == len(msgs) and decoder.stats.dropped == 0
    assert decoder.pending == 0


@settings(max_examples=200)
@given(st.lists(messages, min_size=1, max_size=6), st.data())
def test_garbage_around_frames_never_raises_and_is_counted_once(
    msgs: list[Message], data: st.DataObject
) -> None:
    frames = [encode(m) for m in msgs]
    junk = st.one_of(
        st.binary(max_size=40),
        st.lists(st.sampled_from([0, 0, 1, 2, 0xFF]), max_size=20).map(bytes),
    )
    garbage = data.draw(st.lists(junk, min_size=len(frames) + 1, max_size=len(frames) + 1))
    stream = garbage[0] + b"".join(f + g for f, g in zip(frames, garbage[1:], strict=True))
    # A frame is intact when the garbage just before it is empty or ends with a delimiter.
    intact = [i for i, g in enumerate(garbage[:-1]) if not g or g.endswith(b"\x00")]

    decoder = Decoder()
    chunk = data.draw(st.integers(1, 64))
    out: list[Message] = []
    for a in range(0, len(stream), chunk):
        out += decoder.feed(stream[a : a + chunk])

    assert out == [quantised(msgs[i]) for i in intact]
    stats = decoder.stats
    *complete, tail = stream.split(b"\x00")
    nonempty = [s for s in complete if s]
    assert stats.frames == len(intact)
    assert stats.frames + stats.dropped == len(nonempty)  # every frame counted exactly once
    assert stats.oversize == 0
    good_bytes = sum(len(frames[i]) for i in intact)
    assert stats.garbage_bytes == sum(len(s) + 1 for s in nonempty) - good_bytes
    assert decoder.pending == len(tail)


@settings(max_examples=200)
@given(st.binary(max_size=3000), st.integers(1, 500))
def test_random_bytes_never_raise(blob: bytes, chunk: int) -> None:
    decoder = Decoder(accept=DEVICE_MESSAGES)
    for a in range(0, len(blob), chunk):
        decoder.feed(blob[a : a + chunk])
    assert decoder.pending <= MAX_FRAME
    decoder.feed(encode(sample_state()))
    assert decoder.feed(encode(sample_state())) == [quantised(sample_state())]


def test_a_stream_joined_mid_frame_resynchronises_at_the_next_delimiter() -> None:
    frame = encode(sample_state())
    decoder = Decoder()
    assert decoder.feed(frame[5:] + frame + frame) == [quantised(sample_state())] * 2
    assert decoder.stats.dropped == 1


def test_lone_delimiters_are_idle_filler() -> None:
    decoder = Decoder()
    assert decoder.feed(b"\x00\x00" + encode(sample_state()) + b"\x00") == [
        quantised(sample_state())
    ]
    assert decoder.stats.dropped == 0 and decoder.stats.garbage_bytes == 0


def test_memoryview_is_accepted() -> None:
    assert Decoder().feed(memoryview(encode(sample_state()))) == [  # type: ignore[arg-type]
        quantised(sample_state())
    ]


# --- corruption ----------------------------------------------------------------------------


def test_every_single_bit_flip_in_a_frame_is_caught() -> None:
    good = encode(sample_state(3))
    for bit in range(len(good) * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        decoder = Decoder()
        assert decoder.feed(bytes(bad) + b"\x00") == [], bit
        assert decoder.stats.frames == 0 and decoder.stats.dropped >= 1, bit
        assert decoder.feed(good) == [quantised(sample_state(3))], bit  # back in step


def test_every_single_bit_flip_in_a_payload_is_a_bad_crc() -> None:
    payload = cobs_decode(encode(sample_state(3))[:-1])
    for bit in range(len(payload) * 8):
        bad = bytearray(payload)
        bad[bit // 8] ^= 1 << (bit % 8)
        decoder = Decoder()
        assert decoder.feed(cobs_encode(bytes(bad)) + b"\x00") == []
        assert decoder.stats.bad_crc == 1 == decoder.stats.dropped, bit


def test_truncated_frames_are_dropped_once_each() -> None:
    good = encode(sample_state(2))
    for cut in range(1, len(good) - 1):
        decoder = Decoder()
        assert decoder.feed(good[:cut] + b"\x00") == []
        s = decoder.stats
        assert s.dropped == 1 == s.bad_cobs + s.bad_crc + s.bad_length, cut
        assert s.garbage_bytes == cut + 1


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        header(MessageType.HELLO)[:5],  # shorter than a header
        header(MessageType.HELLO),  # no body
        header(MessageType.HELLO) + b"\x32\x00\x00",  # one byte too many
        header(MessageType.COMMAND),  # no count
        header(MessageType.COMMAND) + b"\x01" + bytes(9),  # one baton, a byte short
        header(MessageType.COMMAND) + b"\x00\x00",  # count 0 and a stray byte
        header(MessageType.COMMAND) + bytes([MAX_BATONS + 1]) + bytes(10 * (MAX_BATONS + 1)),
        header(MessageType.LIMITS) + b"\x01" + bytes(18),
        header(MessageType.CAPABILITIES) + bytes(13),
        header(MessageType.CAPABILITIES) + bytes(13) + b"\x05abcd",  # name_len 5, 4 bytes
        header(MessageType.STATE) + b"\x00\x00",  # echo_seq, no count
        header(MessageType.STATE) + b"\x00\x00\x02" + bytes(15),  # two batons, one sent
    ],
)
def test_bodies_of_the_wrong_length_are_bad_length(payload: bytes) -> None:
    frame = (cobs_encode(payload) + b"\x00") if len(payload) < 8 else raw_frame(payload)
    decoder = Decoder()
    assert decoder.feed(frame) == []
    assert decoder.stats.bad_length == 1 == decoder.stats.dropped


def test_hand_made_frames_decode_like_encoded_ones() -> None:
    # The layout, stated independently of the encoder.
    body = struct.pack("<HB", 9, 1) + struct.pack("<BiiiBB", 4, -1500, 2500, -3, 5, 8)
    msg = decode_one(raw_frame(header(MessageType.STATE, seq=3, t=4) + body))
    assert msg == State(3, 4, 9, (BatonState(4, -1.5, 0.0025, -3e-6, Status(5), Fault(8)),))
    name = b"Canberra baton 1"
    caps = struct.pack("<BIIIB", 55, 200_000, 2_000_000, 80_000, len(name)) + name
    msg = decode_one(raw_frame(header(MessageType.CAPABILITIES) + caps))
    assert msg == Capabilities(1, 2, 55, 200.0, 2.0, 0.08, "Canberra baton 1")


def test_a_bad_utf8_name_is_replaced_not_raised() -> None:
    caps = struct.pack("<BIIIB", 1, 0, 0, 0, 2) + b"\xff\xfe"
    msg = decode_one(raw_frame(header(MessageType.CAPABILITIES) + caps))
    assert isinstance(msg, Capabilities) and msg.name == "\ufffd\ufffd"


def test_oversize_frames_are_dropped_without_buffering() -> None:
    decoder = Decoder()
    for _ in range(50):
        assert decoder.feed(b"\x01" * 100) == []
        assert decoder.pending <= MAX_FRAME
    assert decoder.feed(b"\x00" + encode(sample_state())) == [quantised(sample_state())]
    s = decoder.stats
    assert (s.oversize, s.dropped, s.frames, s.garbage_bytes) == (1, 1, 1, 5001)


def test_a_frame_of_exactly_max_frame_bytes_is_not_oversize() -> None:
    decoder = Decoder()
    decoder.feed(b"\x01" * MAX_FRAME + b"\x00")
    assert decoder.stats.oversize == 0 and decoder.stats.dropped == 1
    decoder.feed(b"\x01" * (MAX_FRAME + 1) + b"\x00")
    assert decoder.stats.oversize == 1


def test_wrong_version_is_counted() -> None:
    decoder = Decoder()
    assert decoder.feed(encode(Hello(0, 0, 50, version=PROTOCOL_VERSION + 1))) == []
    assert decoder.feed(raw_frame(header(MessageType.STATE, version=0) + bytes(3))) == []
    assert decoder.stats.bad_version == 2 == decoder.stats.dropped


def test_unknown_type_is_counted() -> None:
    decoder = Decoder()
    assert decoder.feed(raw_frame(header(0x42) + b"\x00\x00")) == []
    assert decoder.feed(raw_frame(header(0x83))) == []
    assert decoder.stats.unknown_type == 2 == decoder.stats.dropped


def test_host_messages_from_the_device_are_unexpected() -> None:
    decoder = Decoder(accept=DEVICE_MESSAGES)
    stream = encode(Command(0, 0, (BatonCommand(0, True, 0.01),))) + encode(sample_state())
    stream += encode(Hello(1, 0, 50)) + encode(Limits(2, 0))
    assert decoder.feed(stream) == [quantised(sample_state())]
    assert decoder.stats.unexpected == 3 == decoder.stats.dropped
    caps = Capabilities(0, 0, 1, 10.0, 1.0, 0.05, "sim")
    assert Decoder(accept=(Hello,)).feed(encode(caps)) == []


# --- COBS and CRC ---------------------------------------------------------------------------

zero_heavy = st.lists(st.sampled_from([0, 0, 0, 1, 0xFF]) | st.integers(0, 255), max_size=1200).map(
    bytes
)


@settings(max_examples=300)
@given(st.binary(max_size=1200) | zero_heavy | st.integers(0, 800).map(bytes))
def test_cobs_round_trip(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert len(encoded) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(encoded) == data


@pytest.mark.parametrize(
    ("data", "encoded"),  # the examples of Cheshire and Baker's paper, as on Wikipedia
    [
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
        (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
        (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    ],
)
def test_cobs_known_vectors(data: bytes, encoded: bytes) -> None:
    assert cobs_encode(data) == encoded
    assert cobs_decode(encoded) == data


@pytest.mark.parametrize("bad", [b"", b"\x00", b"\x05\x01", b"\x02\x00", b"\x03\x11"])
def test_cobs_decode_refuses_non_encodings(bad: bytes) -> None:
    with pytest.raises(ValueError, match="COBS"):
        cobs_decode(bad)


def test_crc16_ccitt_false_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


# --- sequence numbers ------------------------------------------------------------------------


def test_sequence_tracker_counts_gaps_and_wraps() -> None:
    t = SequenceTracker()
    assert [t.observe(s) for s in (65533, 65534, 65535, 0, 1)] == [0, 0, 0, 0, 0]
    assert t.lost == 0
    assert t.observe(5) == 3  # 2, 3, 4 skipped
    assert t.observe(65536 + 9) == 3  # numbers are taken mod 2**16: 9
    assert (t.lost, t.restarts, t.last) == (6, 0, 9)


def test_sequence_tracker_gap_across_the_wrap() -> None:
    t = SequenceTracker()
    t.observe(65534)
    assert t.observe(2) == 3  # 65535, 0, 1
    assert (t.lost, t.last) == (3, 2)


def test_sequence_tracker_late_duplicate_and_restart() -> None:
    t = SequenceTracker()
    t.observe(5000)
    t.observe(5001)
    assert t.observe(5001) == 0 and t.observe(4990) == 0  # a duplicate and a late frame
    assert (t.late, t.restarts, t.last, t.lost) == (2, 0, 5001, 0)
    assert t.observe(0) == 0  # back by 5001: the peer restarted
    assert (t.restarts, t.last) == (1, 0)
    assert t.observe(1) == 0 and t.lost == 0
    t.reset()
    assert t.observe(30000) == 0 and t.lost == 0


# --- the worked example in docs/hardware.md --------------------------------------------------

EXAMPLE = Command(seq=7, time_us=1000, batons=(BatonCommand(0, True, 0.0125, -0.05),))
EXAMPLE_FIELDS: list[tuple[str, str, Callable[[int], str]]] = [  # field, format, how shown
    ("version", "B", str),
    ("type", "B", lambda v: f"0x{v:02x} COMMAND"),
    ("seq", "H", str),
    ("time_us", "I", lambda v: f"{v} µs"),
    ("count", "B", lambda v: f"{v} baton"),
    ("index", "B", lambda v: f"baton {v}"),
    ("flags", "B", lambda v: f"0x{v:02x}: bit 0 enable"),
    ("position_um", "i", lambda v: f"{v} µm = {v / 1000:g} mm, down from détente"),
    ("velocity_um_s", "i", lambda v: f"{v} µm/s = {v / 1e6:g} m/s, moving up"),
    ("crc16", "H", lambda v: f"0x{v:04X}, CRC-16/CCITT-FALSE of bytes 0-18"),
]


def _cobs_blocks(frame: bytes) -> str:
    """``frame`` (without its 0x00) with each COBS code byte in brackets."""
    parts, i = [], 0
    while i < len(frame):
        code = frame[i]
        parts.append(" ".join([f"[{code:02x}]", *(f"{b:02x}" for b in frame[i + 1 : i + code])]))
        i += code
    return "  ".join(parts)


def command_example() -> str:
    """The block between ``<!-- example:command -->`` and ``<!-- /example -->``."""
    frame = encode(EXAMPLE)
    payload = cobs_decode(frame[:-1])
    rows, offset = [], 0
    for name, fmt, show in EXAMPLE_FIELDS:
        size = struct.calcsize("<" + fmt)
        (value,) = struct.unpack_from("<" + fmt, payload, offset)
        raw = payload[offset : offset + size].hex(" ")
        rows.append(f"{offset:>6}  {raw:<12}  {name:<14} {show(value)}")
        offset += size
    assert offset == len(payload)
    return "\n".join(
        [
            "```text",
            "Command(seq=7, time_us=1000,",
            "        batons=(BatonCommand(index=0, enable=True, position_m=0.0125,",
            "                             velocity_m_s=-0.05),))",
            "",
            f"frame on the wire, {len(frame)} bytes (COBS, then the 0x00 delimiter):",
            frame.hex(" "),
            "",
            "the same, code bytes in [brackets]:",
            _cobs_blocks(frame[:-1]) + "  (00)",
            "",
            f"payload after COBS decoding, {len(payload)} bytes:",
            payload.hex(" "),
            "",
            "offset  bytes         field          value",
            *rows,
            "```",
        ]
    )


def test_docs_example_matches_the_encoder() -> None:
    text = HARDWARE_MD.read_text(encoding="utf-8")
    found = re.search(r"<!-- example:command -->\n(.*?)\n<!-- /example -->", text, re.S)
    assert found, "docs/hardware.md lost its <!-- example:command --> block"
    expected = command_example()
    assert found.group(1).strip() == expected, (
        "docs/hardware.md's worked example is stale; replace the block with:\n" + expected
    )


def test_docs_state_the_crc_check_value_and_type_codes() -> None:
    text = HARDWARE_MD.read_text(encoding="utf-8")
    assert "0x29B1" in text
    for code in MessageType:
        assert f"0x{code:02X}" in text, code.name
