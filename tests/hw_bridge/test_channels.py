"""Channels: one back-to-back class, rerun for every backend; then each backend's own ways,
and the URL errors."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from hw_bridge.channel import (
    Channel,
    PtyMasterChannel,
    Role,
    UdpChannel,
    make_pty,
    open_channel,
    open_channels,
)
from hw_bridge.errors import ChannelClosed, ChannelError
from hw_bridge.messages import BatonCommand, BatonState, Command, State
from hw_bridge.protocol import Decoder, encode

Ends = tuple[Channel, Channel]  # (host, device)
WAIT_S = 2.0  # the longest any test waits for bytes that should come


def command(seq: int, n_batons: int = 5) -> bytes:
    """A host frame: 63 bytes with 5 batons."""
    batons = tuple(BatonCommand(i, True, 1e-3 * i, -0.01 * i) for i in range(n_batons))
    return encode(Command(seq=seq, time_us=1000 * seq, batons=batons))


def state(seq: int) -> bytes:
    """A device frame."""
    batons = tuple(BatonState(i, 2.5 * i, 1e-3 * i, 0.0) for i in range(4))
    return encode(State(seq=seq, time_us=1000 * seq, echo_seq=seq, batons=batons))


def receive(channel: Channel, n_frames: int) -> list[bytes]:
    """The frames reassembled from ``channel`` until ``n_frames`` came or ``WAIT_S`` passed,
    each re-encoded (so they compare with the frames sent)."""
    decoder = Decoder()
    frames: list[bytes] = []
    deadline = time.monotonic() + WAIT_S
    while len(frames) < n_frames and (remaining := deadline - time.monotonic()) > 0.0:
        frames += map(encode, decoder.feed(channel.recv(remaining)))
    assert decoder.stats.dropped == 0, decoder.stats
    return frames


@contextmanager
def sending(channel: Channel, frames: list[bytes]) -> Iterator[None]:
    """Send ``frames`` from another thread while the body receives (a pty or socket buffer
    holds only so much, and a blocked writer would wait for a reader that never comes)."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            for frame in frames:
                channel.send(frame)
        except BaseException as exc:  # handed to the test below
            errors.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    yield
    thread.join(WAIT_S)
    assert not thread.is_alive(), "the sender is stuck"
    if errors:
        raise errors[0]


class BackToBack:
    """Written once; each subclass gives the ``ends`` fixture for its backend."""

    @pytest.fixture
    def ends(self) -> Iterator[Ends]:
        raise NotImplementedError  # pragma: no cover

    def test_host_to_device(self, ends: Ends) -> None:
        host, device = ends
        host.send(command(1))
        assert receive(device, 1) == [command(1)]

    def test_device_to_host(self, ends: Ends) -> None:
        host, device = ends
        device.send(state(1))
        assert receive(host, 1) == [state(1)]

    def test_a_burst_arrives_complete_and_in_order_both_ways(self, ends: Ends) -> None:
        host, device = ends
        commands = [command(seq) for seq in range(100)]
        states = [state(seq) for seq in range(100)]
        for frame in commands:
            host.send(frame)
        for frame in states:
            device.send(frame)
        assert receive(device, 100) == commands
        assert receive(host, 100) == states

    def test_frames_split_and_joined_across_sends_are_reassembled(self, ends: Ends) -> None:
        host, device = ends
        frames = [command(seq, n_batons=seq) for seq in range(10)]
        stream = b"".join(frames)
        for start in range(0, len(stream), 17):
            host.send(stream[start : start + 17])
        assert receive(device, 10) == frames

    def test_recv_times_out_with_nothing(self, ends: Ends) -> None:
        for channel in ends:
            assert channel.recv(0.0) == b""
            start = time.monotonic()
            assert channel.recv(0.05) == b""
            assert time.monotonic() - start < WAIT_S

    def test_a_closed_end_refuses_send_and_recv(self, ends: Ends) -> None:
        for channel in ends:
            channel.close()
            channel.close()  # harmless
            assert channel.closed
            assert channel not in open_channels()
            with pytest.raises(ChannelClosed, match="closed"):
                channel.send(command(1))
            with pytest.raises(ChannelClosed, match="closed"):
                channel.recv(0.01)

    def test_a_large_burst_is_all_received(self, ends: Ends) -> None:
        host, device = ends
        frames = [command(seq % 65536) for seq in range(1000)]
        # UDP has no flow control: where the kernel grants a small receive buffer
        # (net.core.rmem_max), send the burst in bursts that the buffer can hold
        buffer = getattr(device, "receive_buffer_bytes", None)
        batch = len(frames) if buffer is None else max(1, min(len(frames), buffer // 1024))
        got = []
        for start in range(0, len(frames), batch):
            chunk = frames[start : start + batch]
            with sending(host, chunk):
                got += receive(device, len(chunk))
        assert len(got) == len(frames)
        assert got == frames

    def test_the_host_sees_the_device_close(self, ends: Ends) -> None:
        host, device = ends
        device.close()
        with pytest.raises(ChannelClosed, match=host.url):  # either call may be the one to see it
            for _ in range(10):
                host.send(command(1))
                host.recv(0.1)
        assert not host.closed  # its own end is still open


class TestSim(BackToBack):
    @pytest.fixture
    def ends(self) -> Iterator[Ends]:
        with open_channel("sim://b2b", "device") as device, open_channel("sim://b2b") as host:
            yield host, device


class TestPtySerial(BackToBack):
    @pytest.fixture
    def ends(self) -> Iterator[Ends]:
        master, path = make_pty()
        with PtyMasterChannel(master, path) as device, open_channel("serial://" + path) as host:
            yield host, device


class TestUdp(BackToBack):
    @pytest.fixture
    def ends(self) -> Iterator[Ends]:
        with open_channel("udp://127.0.0.1:0", "device") as device:
            assert isinstance(device, UdpChannel)
            with open_channel(f"udp://127.0.0.1:{device.local_address[1]}") as host:
                host.send(b"\x00")  # idle filler: tells the device where to reply
                assert device.recv(WAIT_S) == b"\x00"
                yield host, device


# --- sim:// ------------------------------------------------------------------------------------


def test_sim_ends_open_in_either_order_and_the_device_comes_back() -> None:
    with open_channel("sim://bench") as host:
        with pytest.raises(ChannelClosed, match="device end is not open"):
            host.send(command(1))
        with open_channel("sim://bench", "device") as device:
            device.send(state(1))
        assert receive(host, 1) == [state(1)]  # sent before the device closed: still there
        assert host.recv(0.05) == b""
        with pytest.raises(ChannelClosed, match="device end is not open"):
            host.send(command(2))
        with open_channel("sim://bench", "device") as device:
            host.send(command(3))
            assert receive(device, 1) == [command(3)]


def test_sim_allows_one_end_of_each_role() -> None:
    with open_channel("sim://one", "device"), pytest.raises(ChannelError, match="already open"):
        open_channel("sim://one", "device")


def test_sim_links_are_separate_by_name() -> None:
    with (
        open_channel("sim://a") as host_a,
        open_channel("sim://a", "device") as device_a,
        open_channel("sim://b", "device") as device_b,
    ):
        host_a.send(command(1))
        assert device_b.recv(0.05) == b""
        assert receive(device_a, 1) == [command(1)]


def test_closing_from_another_thread_ends_a_blocked_sim_recv() -> None:
    with open_channel("sim://cut") as host:
        closer = threading.Timer(0.05, host.close)
        closer.start()
        start = time.monotonic()
        with pytest.raises(ChannelClosed):
            host.recv(10.0)
        assert time.monotonic() - start < WAIT_S
        closer.join(WAIT_S)  # close() returns once the recv has let go


# --- pseudo-terminals --------------------------------------------------------------------------


def test_pty_master_without_a_host_waits_and_refuses_sends() -> None:
    master, path = make_pty()
    with PtyMasterChannel(master, path) as device:
        start = time.monotonic()
        assert device.recv(0.05) == b""  # no host yet: waits out the timeout, does not spin
        assert 0.04 < time.monotonic() - start < WAIT_S
        with pytest.raises(ChannelClosed, match="slave"):
            device.send(state(1))
        with open_channel("serial://" + path) as host:
            host.send(command(1))
            device.send(state(1))
            assert receive(device, 1) == [command(1)]
            assert receive(host, 1) == [state(1)]
        with pytest.raises(ChannelClosed, match="slave"):
            device.send(state(2))
        with open_channel("serial://" + path) as host:  # the host comes back
            device.send(state(3))
            assert receive(host, 1) == [state(3)]


def test_a_serial_port_opens_exclusively() -> None:
    master, path = make_pty()
    with (
        PtyMasterChannel(master, path),
        open_channel("serial://" + path + "?baud=9600"),
        pytest.raises(ChannelError, match="cannot open"),
    ):
        open_channel("serial://" + path)


# --- udp:// ------------------------------------------------------------------------------------


def test_a_udp_device_drops_and_counts_sends_until_a_host_speaks() -> None:
    with open_channel("udp://127.0.0.1:0", "device") as device:
        assert isinstance(device, UdpChannel)
        assert device.local_address[1] != 0
        device.send(state(1))
        device.send(state(2))
        assert device.dropped_sends == 2
        with open_channel(f"udp://127.0.0.1:{device.local_address[1]}") as host:
            host.send(command(1))
            assert device.recv(WAIT_S) == command(1)  # one datagram, one recv
            device.send(state(3))
            assert host.recv(WAIT_S) == state(3)
        assert device.dropped_sends == 2


# --- the registry and URLs ---------------------------------------------------------------------


def test_open_channels_lists_the_open_ones_oldest_first() -> None:
    assert open_channels() == []
    with open_channel("sim://list", "device") as device, open_channel("sim://list") as host:
        assert open_channels() == [device, host]
        device.close()
        assert open_channels() == [host]
    assert open_channels() == []


def test_recv_refuses_a_negative_timeout() -> None:
    with open_channel("sim://t") as host, pytest.raises(ValueError, match="timeout_s"):
        host.recv(-1.0)


@pytest.mark.parametrize(
    ("url", "role", "match"),
    [
        ("can://bus0", "host", "can://bus0: unknown scheme.*sim://, serial://, udp://"),
        ("serial:///dev/ttyACM0?baud=fast", "host", r"\?baud=fast: baud=fast is not"),
        ("serial:///dev/ttyACM0?speed=9600", "host", "unknown option 'speed'"),
        ("serial:///dev/ttyACM0?baud", "host", "malformed query"),
        ("serial://", "host", "no port path"),
        ("serial:///nonexistent/tty0", "device", "serial:///nonexistent/tty0: cannot open"),
        ("sim://", "host", "no link name"),
        ("sim://x?fault=1", "device", "unknown option 'fault'"),
        ("udp://127.0.0.1", "host", "expected udp://HOST:PORT"),
        ("udp://127.0.0.1:port", "host", "bad port"),
        ("udp://127.0.0.1:0", "host", "needs the device's port"),
    ],
)
def test_bad_urls_name_themselves(url: str, role: Role, match: str) -> None:
    with pytest.raises(ChannelError, match=match):
        open_channel(url, role)


def test_an_unknown_role_is_refused() -> None:
    with pytest.raises(ValueError, match="role"):
        open_channel("sim://x", "master")  # type: ignore[arg-type]
