"""Faults against a real ``carillon serve`` (issue 6): the engine process killed, a listener
that stops reading, the disk full while saving a profile, the device link cut and bad device
frames. The server killed mid-recording is ``test_serve_recording.py``; the device faults
through the engine alone are ``test_device_faults.py``."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import signal
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from server.tools.serve_process import ServeProcess

from .serving import SECRET, peer, play
from .wsclient import Peer

ENGINE_RESTART_S = 60.0  # a restarted engine warms up (Numba cache) before it dials again


def room_state(s: ServeProcess) -> dict[str, Any]:
    r = httpx.get(
        f"{s.base_url}/api/rooms/main",
        headers={"Authorization": f"Bearer {s.token('listener')}"},
        timeout=10,
    )
    assert r.status_code == 200, r.text
    state: dict[str, Any] = r.json()
    return state


def kill_engine(s: ServeProcess, watcher: Peer) -> tuple[int, float]:
    """SIGKILL the main room's engine; (its pid, how long until ``watcher`` was told)."""
    engine = room_state(s)["engine"]
    assert engine["connected"], engine
    pid = int(engine["pid"])
    seen = len(watcher.of("engine"))
    killed_at = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    assert watcher.wait(lambda: any(not m["connected"] for m in watcher.of("engine")[seen:]), 5.0)
    return pid, time.monotonic() - killed_at


def wait_engine_back(p: Peer, timeout_s: float = ENGINE_RESTART_S) -> None:
    p.wait_for("engine", lambda m: bool(m["connected"]), timeout_s)


def _note_errors(p: Peer) -> list[dict[str, Any]]:
    return [m for m in p.of("error") if m.get("in_reply_to") == "note"]


# -- the engine killed ----------------------------------------------------------------------------


def test_a_killed_engine_is_noticed_reported_restarted_and_the_room_plays_on(
    served: ServeProcess,
) -> None:
    performer, listener, teacher = (peer(served, r) for r in ("performer", "listener", "teacher"))
    try:
        for p in (performer, listener, teacher):
            p.wait_for("welcome")
        play(performer, 4)
        before = listener.wait_for("strike", lambda m: m["bell"] == 4)
        starts = room_state(served)["engine"]["starts"]
        killed_at = time.monotonic()
        pid, noticed_s = kill_engine(served, listener)
        # within a second of the kill every client is told the instrument is offline
        assert noticed_s < 1.0, f"the engine's death was reported after {noticed_s:.3f} s"
        for p in (performer, teacher):
            p.wait_for("engine", lambda m: not m["connected"], 2.0)
        # what a performer plays meanwhile is refused with a reason, not silently lost (unless
        # the engine is back already: a restart takes a second or more, so it never is here)
        play(performer, 8)
        assert performer.wait(
            lambda: (
                bool(_note_errors(performer)) or any(m["connected"] for m in performer.of("engine"))
            ),
            5.0,
        )
        assert any(
            "the engine is not connected" in e["message"] for e in _note_errors(performer)
        ), performer.messages[-5:]
        # restarted by the server, with back-off, as a new process
        for p in (performer, listener, teacher):
            wait_engine_back(p)
        back_s = time.monotonic() - killed_at
        engine = room_state(served)["engine"]
        assert engine["connected"] and engine["pid"] != pid and engine["starts"] == starts + 1
        # the room plays again: the same connections, the numbering running on, nothing twice
        play(performer, 12)
        after = listener.wait_for(
            "strike", lambda m: m["bell"] == 12 and m["seq"] > before["seq"], 10.0
        )
        assert teacher.wait_for("strike", lambda m: m["seq"] == after["seq"]) == after
        seqs = [m["seq"] for m in listener.of("strike")]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), seqs
        assert not any(p.closed.is_set() for p in (performer, listener, teacher))
        print(
            f"engine killed: told after {noticed_s * 1000:.0f} ms, playing again after "
            f"{back_s:.1f} s"
        )
    finally:
        for p in (performer, listener, teacher):
            p.close()


# -- a listener that stops reading ----------------------------------------------------------------

SLOW_OUTBOX = 256  # events; the default (4096) takes minutes of playing to fill


def raw_listener(s: ServeProcess, rcvbuf: int = 4096) -> socket.socket:
    """A WebSocket opened by hand on a socket with a small receive buffer, which the test can
    leave unread (a client library would read on a thread)."""
    host, port = s.base_url.split("//")[1].split(":")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.settimeout(10.0)
    sock.connect((host, int(port)))
    path = s.ws_url("listener").split(f"{host}:{port}", 1)[1]
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\nOrigin: {s.origin}\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def send_masked(sock: socket.socket, msg: dict[str, Any]) -> None:
    payload = json.dumps(msg).encode()
    assert len(payload) < 126
    mask = os.urandom(4)
    sock.sendall(
        bytes([0x81, 0x80 | len(payload)])
        + mask
        + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    )


def drain(sock: socket.socket) -> tuple[list[dict[str, Any]], int, int | None]:
    """Read until the server's close frame (answered, as a client does) or the connection's
    end: (text messages, bytes read, close code or None). Waiting for the end alone would wait
    out the server's closing handshake, ten seconds, for the answer it never got."""
    data = bytearray()
    messages: list[dict[str, Any]] = []
    close, i = None, 0
    with contextlib.suppress(OSError):
        while close is None and (chunk := sock.recv(1 << 16)):
            data += chunk
            while i + 2 <= len(data):
                op, n, at = data[i] & 0x0F, data[i + 1] & 0x7F, i + 2
                extended = {126: 2, 127: 8}.get(n, 0)
                if at + extended > len(data):
                    break  # the rest of the header is still to come
                if extended:
                    n = int.from_bytes(data[at : at + extended], "big")
                    at += extended
                if at + n > len(data):
                    break  # the rest of the frame is still to come
                body, i = bytes(data[at : at + n]), at + n
                if op == 1:
                    messages.append(json.loads(body))
                elif op == 8:
                    close = struct.unpack("!H", body[:2])[0] if n >= 2 else 1005
                    mask = os.urandom(4)
                    sock.sendall(
                        bytes([0x88, 0x80 | n])
                        + mask
                        + bytes(b ^ mask[k % 4] for k, b in enumerate(body))
                    )
    return messages, len(data), close


def test_a_listener_that_stops_reading_is_cut_off_and_the_others_play_on(tmp_path: Path) -> None:
    with ServeProcess(
        tmp_path, "--no-realtime", "--no-viser", "--outbox-events", str(SLOW_OUTBOX), secret=SECRET
    ) as s:
        performers = [peer(s, "performer") for _ in range(3)]
        fast = peer(s, "listener")
        slow = raw_listener(s)
        try:
            welcome = performers[0].wait_for("welcome")
            keys = [b["key_midi"] for b in welcome["instrument"]["bells"]]
            fast.wait_for("welcome")
            # then the performers play on until the server has cut the slow one off
            arrivals: dict[int, float] = {}
            stop = threading.Event()

            def perform(p: Peer, k: int) -> None:
                # each performer its own third of the clavier, 40 keys a second: every key is
                # played again only after its stroke (0.2 s, to the strike) has ended
                mine = keys[k::3]
                while not stop.is_set():
                    started = time.monotonic()
                    for _ in range(10):
                        p.send({"type": "note", "key": mine[k % len(mine)], "velocity": 100})
                        k += 1
                    p.round_trip()
                    stop.wait(max(0.0, 0.25 - (time.monotonic() - started)))

            def watch() -> None:
                seen = 0
                while not stop.is_set() or seen < len(fast.messages):

                    def more(n: int = seen) -> bool:
                        return len(fast.messages) > n

                    with fast.changed:
                        fast.changed.wait_for(more, 0.5)
                        now = time.monotonic()
                        for m in fast.messages[seen:]:
                            if m["type"] == "strike":
                                arrivals[m["seq"]] = now - m["server_t"]
                        seen = len(fast.messages)
                    if stop.is_set() and seen >= len(fast.messages):
                        return

            threads = [
                threading.Thread(target=perform, args=(p, i), daemon=True)
                for i, p in enumerate(performers)
            ] + [threading.Thread(target=watch, daemon=True)]
            for t in threads:
                t.start()
            started = time.monotonic()
            cut_at_seq = None
            try:
                # once the room holds some strikes, the stalled client asks for all of them
                # again and again without reading: the kernel's buffers fill (MBs on loopback)
                assert fast.wait(lambda: len(fast.of("strike")) >= 60, 30.0), [
                    p.messages[-3:] for p in performers
                ]
                for _ in range(200):  # within the burst; each reply ~20 kB
                    send_masked(slow, {"type": "resync", "from_seq": 1})
                started = time.monotonic()
                while time.monotonic() - started < 30.0:  # a bounded wait on the room's state
                    state = room_state(s)
                    if state["roles"].get("listener", 0) < 2:
                        cut_at_seq = state["strikes"]
                        break
                    fast.wait(lambda: False, 0.2)
            finally:
                stop.set()
                for t in threads:
                    t.join(15.0)
            cut_after_s = time.monotonic() - started
            assert cut_at_seq is not None, "the stalled listener was never cut off"
            # the stalled one: what it had been sent when it was cut off, then the end
            got, nbytes, close = drain(slow)
            strikes = [m["seq"] for m in got if m["type"] == "strike"]
            held = max(strikes, default=0)
            behind = cut_at_seq - held
            assert close in (None, 4408), close  # 4408 if the close frame got through
            # its outbox (resync replies and strikes) overflowed: it was cut, not waited for
            assert behind > 0, (behind, cut_at_seq, held)
            # the others were not held up: every strike, in order, at a normal latency
            fast.round_trip()
            seqs = [m["seq"] for m in fast.of("strike")]
            assert seqs == list(range(1, len(seqs) + 1))
            assert len(seqs) >= cut_at_seq
            lat = sorted(arrivals[q] for q in seqs if q in arrivals)
            p50, p99 = lat[len(lat) // 2], lat[int(len(lat) * 0.99)]
            assert p99 < 0.25, (p50, p99)
            print(
                f"stalled listener: cut after {cut_after_s:.1f} s at seq {cut_at_seq}, "
                f"{behind} strikes behind, {nbytes} bytes read after (close {close}); "
                f"others: {len(seqs)} strikes, latency p50 {p50 * 1000:.1f} ms "
                f"p99 {p99 * 1000:.1f} ms"
            )
        finally:
            slow.close()
            fast.close()
            for p in performers:
                p.close()
