"""FaultyChannel: seeded drop and corruption rates, the delay queue, a cut cable."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import Any

import pytest

from hw_bridge.channel import Channel, open_channel, open_channels
from hw_bridge.errors import ChannelClosed
from hw_bridge.faults import FaultyChannel
from hw_bridge.messages import DEVICE_MESSAGES, HOST_MESSAGES, BatonState, Hello, State
from hw_bridge.protocol import Decoder, encode

_names = itertools.count()
N_FRAMES = 2000


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def ends() -> Iterator[tuple[Channel, Channel]]:
    name = f"sim://faults-test-{next(_names)}"
    device, host = open_channel(name, role="device"), open_channel(name, role="host")
    yield device, host
    host.close()
    device.close()


def frame(seq: int) -> bytes:
    return encode(State(seq, seq * 1000, 0, (BatonState(0, 1.5, 0.01, 0.0),)))


def received_seqs(host: Channel) -> list[int]:
    decoder = Decoder(accept=DEVICE_MESSAGES)
    return [m.seq for m in decoder.feed(host.recv(0.0))]


def test_drop_rate_is_roughly_as_set(ends: tuple[Channel, Channel]) -> None:
    device, host = ends
    faulty = FaultyChannel(device, drop=0.2, seed=1)
    for seq in range(N_FRAMES):
        faulty.send(frame(seq))
    seqs = received_seqs(host)
    counters = faulty.counters
    assert counters.frames == N_FRAMES
    assert counters.dropped + counters.sent == N_FRAMES
    assert len(seqs) == counters.sent
    assert 0.16 * N_FRAMES < counters.dropped < 0.24 * N_FRAMES  # ±5 σ
    assert seqs == sorted(seqs)
    faulty.close()
    assert device.closed  # closing the wrapper closes what it wraps


def test_corrupt_rate_is_roughly_as_set_and_the_crc_catches_it(
    ends: tuple[Channel, Channel],
) -> None:
    device, host = ends
    faulty = FaultyChannel(device, corrupt=0.1, seed=2)
    for seq in range(N_FRAMES):
        faulty.send(frame(seq))
    decoder = Decoder(accept=DEVICE_MESSAGES)
    messages = decoder.feed(host.recv(0.0))
    counters = faulty.counters
    assert 0.07 * N_FRAMES < counters.corrupted < 0.13 * N_FRAMES
    # a damaged frame is lost, and may take its neighbour with it (a lost or a new 0x00)
    lost = N_FRAMES - len(messages)
    assert counters.corrupted <= lost <= 2 * counters.corrupted
    assert decoder.stats.dropped >= counters.corrupted // 2
    assert all(
        m == State(m.seq, m.seq * 1000, 0, (BatonState(0, 1.5, 0.01, 0.0),)) for m in messages
    )  # nothing damaged got through
    faulty.close()


def test_the_same_seed_repeats_the_same_faults() -> None:
    runs = []
    for _ in range(2):
        name = f"sim://faults-test-{next(_names)}"
        with open_channel(name, role="host") as host:
            faulty = FaultyChannel(open_channel(name, role="device"), drop=0.3, corrupt=0.1, seed=7)
            with faulty:
                for seq in range(200):
                    faulty.send(frame(seq))
                runs.append(host.recv(0.0))
    assert runs[0] == runs[1] and runs[0]


def test_latency_holds_frames_until_due_in_order(ends: tuple[Channel, Channel]) -> None:
    device, host = ends
    clock = Clock()
    faulty = FaultyChannel(device, latency_s=0.005, jitter_s=0.002, seed=3, clock=clock)
    for seq in range(20):
        faulty.send(frame(seq))
        clock.t += 0.0001
    assert received_seqs(host) == []
    assert faulty.counters.queued == 20
    clock.t += 0.0009  # 2.9 ms after the first send: none due (the least delay is 3 ms)
    assert faulty.recv(0.0) == b""
    assert received_seqs(host) == []
    clock.t += 0.0100  # all are due
    faulty.recv(0.0)
    assert received_seqs(host) == list(range(20))
    assert faulty.counters.queued == 0 and faulty.counters.sent == 20
    faulty.close()


def test_recv_waits_only_until_the_next_frame_is_due(ends: tuple[Channel, Channel]) -> None:
    device, host = ends
    faulty = FaultyChannel(device, latency_s=0.002)
    faulty.send(frame(1))
    assert faulty.recv(0.05) == b""  # the frame went out while it waited
    assert received_seqs(host) == [1]
    faulty.close()


def test_a_cut_cable_passes_nothing_either_way(ends: tuple[Channel, Channel]) -> None:
    device, host = ends
    clock = Clock()
    faulty = FaultyChannel(device, latency_s=0.001, clock=clock)
    faulty.send(frame(1))  # queued when the cable is cut: lost
    faulty.cut()
    assert faulty.is_cut
    faulty.send(frame(2))
    host.send(encode(Hello(1, 0, 5)))
    clock.t += 0.01
    assert faulty.recv(0.0) == b""
    assert received_seqs(host) == []
    faulty.restore()
    faulty.send(frame(3))
    host.send(encode(Hello(2, 0, 5)))
    clock.t += 0.01
    got = faulty.recv(0.0)
    assert [m.seq for m in Decoder(accept=HOST_MESSAGES).feed(got)] == [2]
    assert received_seqs(host) == [3]
    counters = faulty.counters
    assert (counters.cut_sends, counters.cut_receives, counters.sent) == (2, 1, 1)
    faulty.close()


def test_it_is_a_channel_and_closes_like_one(ends: tuple[Channel, Channel]) -> None:
    device, _ = ends
    faulty = FaultyChannel(device)
    assert isinstance(faulty, Channel)
    assert faulty in open_channels()
    assert faulty.datagram is False
    faulty.close()
    faulty.close()
    assert faulty not in open_channels()
    with pytest.raises(ChannelClosed):
        faulty.send(b"x\x00")


def test_a_udp_inner_channel_is_a_datagram_channel() -> None:
    with open_channel("udp://127.0.0.1:0", role="device") as udp, FaultyChannel(udp) as faulty:
        assert faulty.datagram is True


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"drop": 1.5}, "drop"),
        ({"corrupt": -0.1}, "corrupt"),
        ({"latency_s": -1.0}, "latency"),
        ({"jitter_s": float("nan")}, "jitter"),
    ],
)
def test_bad_settings_are_refused(
    ends: tuple[Channel, Channel], kwargs: dict[str, Any], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        FaultyChannel(ends[0], **kwargs)
