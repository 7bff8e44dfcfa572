"""``carillon serve`` as a real process, where only a process shows it: its invite links then
``ready`` on stdout (the pages and the API they open), the options of its server (no
per-message compression), SIGTERM and SIGINT flushing the recording and stopping engine and
server with status 0, and SIGKILL leaving no engine behind. The rooms themselves (roles,
refusals, fuzzed input, flooding, cues, a second room, a haptic device) are tested against the
app in process in ``test_rooms_inprocess.py``."""

from __future__ import annotations

import os
import select
import signal
import sqlite3
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from server.tools.serve_process import ServeProcess

from .serving import SECRET, play
from .wsclient import Peer


def test_invites_then_ready(served: ServeProcess) -> None:
    assert served.lines[-5:-1] == [
        f"{r}: {served.invites[r]}" for r in ("performer", "teacher", "listener", "editor")
    ]
    assert served.lines[-1] == "ready"
    for role, page in (
        ("performer", "play"),
        ("teacher", "teach"),
        ("listener", "listen"),
        ("editor", "edit"),
    ):
        assert served.invites[role].startswith("http://127.0.0.1:")
        assert f"/{page}/main?token=" in served.invites[role]
        r = httpx.get(served.invites[role])
        assert r.status_code == 200 and "Haptic Carillon" in r.text
        assert httpx.get(served.invites[role].split("?")[0]).status_code == 401
    other = served.invites["listener"].replace("/listen/", "/play/")
    assert httpx.get(other).status_code == 403  # a listener's token opens no player's page
    paths = httpx.get(f"{served.base_url}/api/openapi.json").json()["paths"]
    assert {"/api/rooms", "/api/profiles", "/api/recordings"} <= set(paths)
    assert httpx.get(f"{served.base_url}/docs").status_code == 404


def test_no_per_message_compression(served: ServeProcess) -> None:
    ws = connect(
        served.ws_url("teacher"),
        origin=served.origin,  # type: ignore[arg-type]
        compression="deflate",
    )
    try:
        assert ws.protocol.extensions == []  # offered, and declined by the server
    finally:
        ws.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_flushes_the_recording_and_stops_engine_and_server(
    tmp_path: Path, sig: int
) -> None:
    s = ServeProcess(tmp_path, "--no-realtime", "--no-viser", secret=SECRET)
    p = Peer(s.ws_url("performer"), s.origin)
    pid = p.wait_for("welcome")["engine"]["pid"]
    p.send({"type": "recording", "action": "start"})
    play(p, 8)
    struck = p.wait_for("strike")
    assert pid and _alive(pid)
    assert s.stop(sig=sig) == 0
    p.wait_closed()
    p.close()
    assert _gone(pid, 5.0)
    db = sqlite3.connect(tmp_path / "recordings.sqlite3")
    ((status,),) = db.execute("SELECT status FROM recordings").fetchall()
    seqs = [seq for (seq,) in db.execute("SELECT seq FROM strikes")]
    db.close()
    assert status == "stopped" and struck["seq"] in seqs


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is not alive
        return f.read().split(")")[-1].split()[0] != "Z"


def test_sigkill_leaves_no_engine_behind(tmp_path: Path) -> None:
    s = ServeProcess(tmp_path, "--no-realtime", "--no-viser", secret=SECRET)
    p = Peer(s.ws_url("performer"), s.origin)
    pid = p.wait_for("welcome")["engine"]["pid"]
    s.kill()
    p.wait_closed()
    p.close()
    assert _gone(pid, 10.0), "the engine outlived its killed server"


def _gone(pid: int, timeout_s: float) -> bool:
    """Wait for another process (not our child) to exit: a pidfd becomes readable then."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        return bool(poller.poll(timeout_s * 1000))
    finally:
        os.close(fd)
