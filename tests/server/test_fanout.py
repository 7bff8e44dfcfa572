"""Outboxes: events in order and never dropped, state coalesced, a slow client cut off alone."""

from __future__ import annotations

import asyncio

import pytest

from server.app.fanout import Outbox, TooSlow


class Socket:
    """A client socket whose sends can be held back (a stalled network)."""

    def __init__(self) -> None:
        self.texts: list[str] = []
        self.frames: list[bytes] = []
        self.open = asyncio.Event()
        self.open.set()
        self.sent = asyncio.Event()

    async def send_text(self, text: str) -> None:
        await self.open.wait()
        self.texts.append(text)
        self.sent.set()

    async def send_bytes(self, data: bytes) -> None:
        await self.open.wait()
        self.frames.append(data)
        self.sent.set()


async def _until(predicate: object, timeout_s: float = 2.0) -> None:
    async def wait() -> None:
        while not predicate():  # type: ignore[operator]
            await asyncio.sleep(0)

    await asyncio.wait_for(wait(), timeout_s)


def test_events_in_order_and_state_coalesced() -> None:
    async def main() -> None:
        sock = Socket()
        box = Outbox(sock.send_text, sock.send_bytes, max_events=100, state=True)
        sock.open.clear()  # the network stalls
        runner = asyncio.create_task(box.run())
        for i in range(10):
            box.event(f"e{i}")
            box.state(bytes([i]))
        await asyncio.sleep(0)
        sock.open.set()
        await _until(lambda: len(sock.texts) == 10 and sock.frames)
        box.close()
        await runner
        assert sock.texts == [f"e{i}" for i in range(10)]
        # one in flight when the stall began, then only the newest
        assert sock.frames[-1] == bytes([9]) and len(sock.frames) <= 2
        assert box.skipped_states >= 8

    asyncio.run(main())


def test_a_slow_client_is_cut_off_and_others_are_not_held() -> None:
    async def main() -> None:
        slow, fast = Socket(), Socket()
        slow.open.clear()
        boxes = [Outbox(s.send_text, s.send_bytes, max_events=5, state=False) for s in (slow, fast)]
        runs = [asyncio.create_task(b.run()) for b in boxes]
        for i in range(20):
            for b in boxes:
                b.event(f"strike {i}")
            await asyncio.sleep(0)
        await _until(lambda: len(fast.texts) == 20)
        with pytest.raises(TooSlow):
            await asyncio.wait_for(runs[0], 2.0)
        assert fast.texts == [f"strike {i}" for i in range(20)]
        boxes[1].close()
        await runs[1]

    asyncio.run(main())


def test_a_client_behind_by_more_bytes_than_it_may_hold_is_cut_off() -> None:
    """Few events, but large ones (resync pages): the byte bound cuts the client off where the
    event count alone would not."""

    async def main() -> None:
        slow = Socket()
        slow.open.clear()
        box = Outbox(
            slow.send_text, slow.send_bytes, max_events=1000, state=False, max_bytes=10_000
        )
        run = asyncio.create_task(box.run())
        box.event("x" * 100)  # taken by a send that now waits on the stalled socket
        await asyncio.sleep(0)
        for _ in range(3):
            box.event("p" * 4000)  # 12,000 bytes queued behind it: over 10,000
        with pytest.raises(TooSlow, match="10000 bytes"):
            await asyncio.wait_for(run, 2.0)
        assert box.backlog == 2

    asyncio.run(main())


def test_state_only_when_wanted() -> None:
    async def main() -> None:
        sock = Socket()
        box = Outbox(sock.send_text, sock.send_bytes, max_events=10, state=False)
        runner = asyncio.create_task(box.run())
        box.state(b"x")
        box.event("e")
        await _until(lambda: sock.texts)
        box.close()
        await runner
        assert sock.frames == []

    asyncio.run(main())


def test_a_shared_frame_goes_raw_to_an_idle_client_else_the_normal_way() -> None:
    async def main() -> None:
        sock = Socket()
        written: list[bytes] = []
        allow = [True]

        def raw(frame: bytes) -> bool:
            if allow[0]:
                written.append(frame)
            return allow[0]

        box = Outbox(sock.send_text, sock.send_bytes, max_events=10, state=False, raw_write=raw)
        runner = asyncio.create_task(box.run())
        await _until(lambda: box._idle)  # the sender has parked with nothing to send
        box.event("one", b"frame one")
        allow[0] = False  # the connection is paused: the writer declines
        box.event("two", b"frame two")
        await _until(lambda: sock.texts == ["two"])
        box.close()
        await runner
        assert written == [b"frame one"] and box.sent_raw == 1 and box.sent_events == 2

    asyncio.run(main())


def test_a_shared_frame_is_what_websockets_would_send() -> None:
    from websockets.frames import Frame, Opcode
    from websockets.streams import StreamReader

    from server.app.wire import text_frame

    reader = StreamReader()
    reader.feed_data(text_frame('{"type":"strike","seq":7}'))
    reader.feed_eof()
    parser = Frame.parse(reader.read_exact, mask=False)
    try:
        next(parser)
    except StopIteration as done:
        frame = done.value
    assert frame.opcode is Opcode.TEXT and frame.fin
    assert frame.data == b'{"type":"strike","seq":7}'
