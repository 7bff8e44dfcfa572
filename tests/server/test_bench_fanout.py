"""``carillon bench fanout``: its JSON shape and its bookkeeping (a short run: nothing lost,
nothing twice; no timing asserts), the load generator's frame reader, and the outbox's fast
path that the bench motivated (an event sent at once inside ``Outbox.event``)."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest
from websockets.frames import OP_PING, Frame
from websockets.server import ServerProtocol

from server.app import messages as M
from server.app.fanout import Outbox, TooSlow
from server.bench.children import performance
from server.bench.fanout import _Client, _LightClient
from server.cli import main

SHAPE = {
    "listeners",
    "viewers",
    "seconds",
    "strikes",
    "delivered",
    "lost",
    "duplicated",
    "latency_ms",
    "viewer_latency_ms",
    "viewer_frames_hz",
    "server_cpu_pct",
    "engine_cpu_pct",
    "clients_cpu_pct",
    "connect_s",
    "machine",
}


def test_workers_sharing_the_room_through_redis_and_their_peer(
    capsys: pytest.CaptureFixture[str], redis_url: str
) -> None:
    """``--redis URL --workers 2``: the same load on one process first (the peer), then on two
    workers; both deliver every strike to every client once."""
    argv = ["bench", "fanout", "--listeners", "20", "--viewers", "2", "--seconds", "3"]
    argv += ["--no-viser", "--redis", redis_url, "--workers", "2", "--json"]
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) >= SHAPE | {"workers", "single_process", "p99_ratio"}
    assert doc["workers"] == 2 and len(doc["server_cpu_pct_each"]) == 2
    assert doc["server_cpu_pct"] == pytest.approx(sum(doc["server_cpu_pct_each"]))
    for run in (doc, doc["single_process"]):
        assert run["strikes"] >= 20 and (run["lost"], run["duplicated"]) == (0, 0)
        assert run["delivered"] == 20 * run["strikes"]
    assert (doc["viewer_lost"], doc["viewer_duplicated"]) == (0, 0)
    assert doc["viewer_delivered"] == 2 * doc["strikes"]
    single = doc["single_process"]["latency_ms"]["p99"]
    assert doc["p99_ratio"] == pytest.approx(doc["latency_ms"]["p99"] / single)


@pytest.mark.parametrize(
    "extra", [(), ("--client", "asyncio", "--no-viser")], ids=["light-viser", "asyncio-no-viser"]
)
def test_a_short_run_loses_nothing(
    capsys: pytest.CaptureFixture[str], extra: tuple[str, ...]
) -> None:
    assert (
        main(
            [
                "bench",
                "fanout",
                "--listeners",
                "20",
                "--viewers",
                "2",
                "--seconds",
                "3",
                "--json",
                *extra,
            ]
        )
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) >= SHAPE
    assert (doc["listeners"], doc["viewers"], doc["seconds"]) == (20, 2, 3.0)
    assert doc["notes"] == 24 and doc["strikes"] >= 20  # every note sounds (a rebound may add)
    assert (doc["lost"], doc["duplicated"], doc["closed_early"]) == (0, 0, 0)
    assert doc["delivered"] == 20 * doc["strikes"]
    assert (doc["viewer_lost"], doc["viewer_duplicated"]) == (0, 0)
    assert doc["viewer_delivered"] == 2 * doc["strikes"]
    for key in ("latency_ms", "viewer_latency_ms"):
        assert set(doc[key]) == {"p50", "p99", "max"}
        assert 0 < doc[key]["p50"] <= doc[key]["p99"] <= doc[key]["max"]
    assert doc["viewer_frames_hz"] > 10  # the state stream flowed (about 60 Hz)
    assert doc["server_cpu_pct"] > 0 and doc["engine_cpu_pct"] > 0
    assert doc["clients_cpu_pct"] >= 0 and doc["connect_s"] > 0
    assert doc["viser"] is (extra == ())
    assert doc["machine"].startswith(f"{doc['machine'].split()[0]} cpu")


def test_bad_arguments_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "fanout", "--listeners", "2001"]) == 2
    assert "--listeners must be within 1..2000" in capsys.readouterr().err


def test_the_performance_is_deterministic_and_walks_the_clavier() -> None:
    keys = list(range(36, 91))  # 55 keys
    notes = performance(keys, 10.0, 8.0)
    assert notes == performance(keys, 10.0, 8.0) and len(notes) == 80
    assert [t for t, _, _ in notes] == [k / 8.0 for k in range(80)]
    played = [key for _, key, _ in notes]
    assert set(played) <= set(keys) and len(set(played[:55])) == 55
    assert all(a != b for a, b in zip(played, played[1:], strict=False))
    assert all(40 <= v <= 119 for _, _, v in notes)


# --- the load generator's frame reader ---------------------------------------------------------
class _Transport:
    def __init__(self) -> None:
        self.written: list[bytes] = []
        self.closed = False

    def write(self, data: bytes) -> None:
        self.written.append(data)

    def close(self) -> None:
        self.closed = True


@pytest.mark.parametrize("chunk", [1, 7, 100, 1 << 20])
def test_the_light_client_reads_frames_split_anywhere(chunk: int) -> None:
    async def run() -> tuple[_Client, _Transport, ServerProtocol]:
        tally = _Client()
        client = _LightClient(
            "ws://127.0.0.1:9/ws/main?token=t", "http://127.0.0.1:9", tally, asyncio.Event()
        )
        transport = _Transport()
        client.connection_made(transport)  # type: ignore[arg-type]
        server = ServerProtocol()
        server.receive_data(b"".join(transport.written))
        (request,) = server.events_received()
        assert request.headers["Origin"] == "http://127.0.0.1:9"  # type: ignore[union-attr]
        server.send_response(server.accept(request))  # type: ignore[arg-type]
        welcome = {"type": "welcome", "last_seq": 6, "instrument": {"pad": "x" * 70_000}}
        server.send_text(json.dumps(welcome).encode())  # a 64-bit length
        for seq in (7, 8):
            server.send_text(
                M.dumps(
                    M.strike(
                        "main",
                        seq,
                        {
                            "bell": 4,
                            "t": 1.0,
                            "velocity_m_s": 1.0,
                            "contact_s": 0.001,
                            "still_moving": False,
                            "resting": False,
                        },
                        0.5,
                    )
                ).encode()
            )
        server.send_binary(b"CS" + bytes(200))  # a 16-bit length
        server.send_frame(Frame(OP_PING, b"hi"))
        stream = b"".join(server.data_to_send())
        transport.written.clear()
        for i in range(0, len(stream), chunk):
            client.data_received(stream[i : i + chunk])
        return tally, transport, server

    tally, transport, server = asyncio.run(run())
    assert tally.baseline == 6 and tally.welcomed.is_set()
    assert tally.seqs == [7, 8] and len(tally.latency_ms) == 2
    assert len(tally.frames) == 1 and not transport.closed
    server.receive_data(b"".join(transport.written))  # the client answered the ping
    (pong,) = server.events_received()
    assert isinstance(pong, Frame) and pong.data == b"hi"
    assert tally.report(final=8, t0=0.0, t1=1e12)[:3] == (2, 0, 0)
    tally.seqs.append(8)
    assert tally.report(final=9, t0=0.0, t1=1e12)[:3] == (2, 1, 1)  # 9 missing, 8 twice


# --- the outbox's fast path ------------------------------------------------------------------
class _Socket:
    """A client socket that can stall, as uvicorn's send waits on its ``writable`` event."""

    def __init__(self) -> None:
        self.texts: list[str] = []
        self.writable = asyncio.Event()
        self.writable.set()
        self.finished_sends = 0
        self.closed_sends = 0
        self.fail: Exception | None = None

    async def send_text(self, text: str) -> None:
        try:
            await self.writable.wait()
            if self.fail is not None:
                raise self.fail
            self.texts.append(text)
            self.finished_sends += 1
        except GeneratorExit:
            self.closed_sends += 1
            raise

    async def send_bytes(self, data: bytes) -> None:
        await self.writable.wait()


async def _parked(box: Outbox) -> asyncio.Task[None]:
    """The outbox's sender, started and parked (waiting for work)."""
    runner = asyncio.create_task(box.run())
    await asyncio.wait_for(_until(lambda: box._idle), 2.0)
    return runner


def test_an_event_to_an_idle_client_is_sent_at_once() -> None:
    async def main_() -> None:
        sock = _Socket()
        box = Outbox(sock.send_text, sock.send_bytes, max_events=10, state=False)
        runner = await _parked(box)
        box.event("strike 1")
        assert sock.texts == ["strike 1"] and box.sent_events == 1  # no turn of the loop
        box.close()
        await runner

    asyncio.run(main_())


def test_a_send_that_must_wait_is_taken_over_in_order() -> None:
    async def main_() -> None:
        sock = _Socket()
        box = Outbox(sock.send_text, sock.send_bytes, max_events=10, state=False)
        runner = await _parked(box)
        sock.writable.clear()  # the socket's buffer is full
        for i in range(5):
            box.event(f"strike {i}")
        assert sock.texts == [] and box.backlog == 4  # the first is stuck, the rest queue
        await asyncio.sleep(0)
        sock.writable.set()
        await asyncio.wait_for(_until(lambda: len(sock.texts) == 5), 2.0)
        assert sock.texts == [f"strike {i}" for i in range(5)] and box.sent_events == 5
        box.event("strike 5")  # idle again: at once
        assert sock.texts[-1] == "strike 5"
        box.close()
        await runner

    asyncio.run(main_())


def test_a_stuck_client_is_cut_off_and_its_send_closed() -> None:
    async def main_() -> None:
        sock, other = _Socket(), _Socket()
        boxes = [
            Outbox(s.send_text, s.send_bytes, max_events=3, state=False) for s in (sock, other)
        ]
        runners = [await _parked(b) for b in boxes]
        sock.writable.clear()
        for i in range(10):
            for b in boxes:
                b.event(f"strike {i}")
        assert other.texts == [f"strike {i}" for i in range(10)]  # nobody waits for sock
        with pytest.raises(TooSlow):
            await asyncio.wait_for(runners[0], 2.0)
        assert sock.closed_sends == 1 and sock.finished_sends == 0
        boxes[1].close()
        await runners[1]

    asyncio.run(main_())


def test_a_send_that_fails_at_once_ends_the_sender() -> None:
    async def main_() -> None:
        sock = _Socket()
        box = Outbox(sock.send_text, sock.send_bytes, max_events=10, state=False)
        runner = await _parked(box)
        sock.fail = ConnectionResetError("gone")
        box.event("strike 1")
        box.event("strike 2")  # queued behind the failure, never sent
        with pytest.raises(ConnectionResetError):
            await asyncio.wait_for(runner, 2.0)
        assert sock.texts == []

    asyncio.run(main_())


async def _until(predicate: Any) -> None:
    while not predicate():
        await asyncio.sleep(0)
