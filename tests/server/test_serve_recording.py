"""Recordings through a real server: a SIGKILL mid-performance loses at most the last half
second; after a restart the recording is marked interrupted, its trace shows the force of each
stroke, it exports to MIDI and WAV, replays into the room; profiles applied to the running room
over REST."""

from __future__ import annotations

import functools
import io
import sqlite3
import threading
import time
import wave
from collections.abc import Sized
from pathlib import Path

import httpx
import mido
import numpy as np

from server.tools.serve_process import ServeProcess

from .serving import SECRET, peer, play
from .wsclient import Peer


def grown(p: Peer, seen: int) -> bool:
    return len(p.messages) > seen or p.closed.is_set()


def longer(items: Sized, n: int) -> bool:
    return len(items) > n


def heard_more(p: Peer, n: int) -> bool:
    return len(p.of("strike")) > n


def _arrivals(p: Peer) -> dict[int, float]:
    """Strike seq → monotonic arrival, recorded by a thread as they come."""
    out: dict[int, float] = {}

    def watch() -> None:
        seen = 0
        while not p.closed.is_set():
            with p.changed:
                p.changed.wait_for(functools.partial(grown, p, seen), 1.0)
                now = time.monotonic()
                for m in p.messages[seen:]:
                    if m["type"] == "strike":
                        out[m["seq"]] = now
                seen = len(p.messages)

    threading.Thread(target=watch, daemon=True).start()
    return out


def test_a_killed_server_keeps_every_strike_older_than_half_a_second(tmp_path: Path) -> None:
    s = ServeProcess(tmp_path, "--no-realtime", "--no-viser", secret=SECRET)
    performer, listener = peer(s, "performer"), peer(s, "listener")
    try:
        listener.wait_for("welcome")
        arrived = _arrivals(listener)
        performer.send({"type": "recording", "action": "start", "title": "kill test"})
        rec = performer.wait_for("recording", lambda m: m["state"] == "recording")
        bells = [b["bell"] for b in performer.wait_for("welcome")["instrument"]["bells"]]
        k = 0
        while (heard := len(listener.of("strike"))) < 30:  # three bells at a time, to 30 heard
            for _ in range(3):  # no bell twice: 7 steps round the 55 bells
                play(performer, bells[(7 * k) % len(bells)], 90)
                k += 1
            performer.round_trip()
            listener.wait(functools.partial(heard_more, listener, heard + 2), timeout_s=2.0)
        killed_at = time.monotonic()
        s.kill()
    finally:
        performer.close()
        listener.close()
    db = sqlite3.connect(tmp_path / "recordings.sqlite3")
    kept = {
        seq for (seq,) in db.execute("SELECT seq FROM strikes WHERE recording_id = ?", (rec["id"],))
    }
    db.close()
    old = {seq for seq, t in arrived.items() if t < killed_at - 0.5}
    assert old, "nothing was heard more than half a second before the kill"
    assert old <= kept, f"lost: {sorted(old - kept)}"

    # the restarted server marks it interrupted and can export and replay it
    s2 = ServeProcess(tmp_path, "--no-realtime", "--no-viser", secret=SECRET)
    try:
        auth = {"Authorization": f"Bearer {s2.token('performer')}"}
        base = s2.base_url
        listing = httpx.get(f"{base}/api/recordings", headers=auth).json()
        mine = next(r for r in listing if r["id"] == rec["id"])
        assert mine["status"] == "interrupted" and mine["title"] == "kill test"
        strikes = httpx.get(f"{base}/api/recordings/{rec['id']}/strikes", headers=auth).json()
        assert {x["seq"] for x in strikes} == kept
        # the trace: per frame, the baton angles and the tip forces of every bell
        trace = httpx.get(f"{base}/api/recordings/{rec['id']}/trace", headers=auth).json()
        assert set(trace) == {"t", "baton_rad", "force_n"}
        t = np.array(trace["t"])
        force = np.array(trace["force_n"], dtype=float)
        assert force.shape == (t.size, len(bells)) == np.array(trace["baton_rad"]).shape
        # a bell struck with half a second of the trace either side: at rest until its key was
        # pressed (no bell is played twice), pressed (a clavier note is a 0.2 s press) up to
        # its strike, at rest again after
        hit = next(x for x in strikes if t[0] + 0.5 < x["t"] < t[-1] - 0.5)
        col = bells.index(hit["bell"])
        assert np.abs(force[t < hit["t"] - 0.4, col]).max() < 0.5
        assert force[(t > hit["t"] - 0.4) & (t <= hit["t"]), col].max() > 1.0
        assert np.abs(force[(t > hit["t"] + 0.25) & (t < hit["t"] + 0.5), col]).max() < 0.5
        midi = httpx.get(f"{base}/api/recordings/{rec['id']}/export.mid", headers=auth)
        assert midi.status_code == 200
        notes = [
            m
            for m in mido.MidiFile(file=io.BytesIO(midi.content))
            if m.type == "note_on" and m.velocity > 0
        ]
        assert len(notes) == len(strikes)
        wav = httpx.get(f"{base}/api/recordings/{rec['id']}/export.wav", headers=auth, timeout=60)
        assert wav.status_code == 200
        with wave.open(io.BytesIO(wav.content)) as w:
            assert w.getframerate() == 48000 and w.getnframes() > 48000
        other = httpx.get(
            f"{base}/api/recordings/{rec['id']}/export.wav",
            params={"profile": "loughborough"},
            headers=auth,
            timeout=60,
        )
        assert other.status_code == 200 and other.content != wav.content
        # replay into the room: a listener hears the recorded strikes, numbered on
        listener2 = peer(s2, "listener")
        try:
            listener2.wait_for("welcome")
            r = httpx.post(f"{base}/api/recordings/{rec['id']}/replay", headers=auth)
            assert r.json()["strikes"] == len(strikes)
            first = listener2.wait_for("strike")
            assert first["source"] == "replay" and first["bell"] == strikes[0]["bell"]
        finally:
            listener2.close()
        lis = {"Authorization": f"Bearer {s2.token('listener')}"}
        refused = httpx.post(f"{base}/api/recordings/{rec['id']}/replay", headers=lis)
        assert refused.status_code == 403
    finally:
        s2.stop()


def test_profile_forked_edited_and_applied_to_the_running_room(tmp_path: Path) -> None:
    s = ServeProcess(tmp_path, "--no-realtime", "--no-viser", secret=SECRET)
    performer = peer(s, "performer")
    try:
        performer.wait_for("welcome")
        ed = {"Authorization": f"Bearer {s.token('editor')}"}
        base = s.base_url
        r = httpx.post(
            f"{base}/api/profiles/canberra/fork", json={"as": "canberra-light"}, headers=ed
        )
        assert r.status_code == 201, r.text
        r = httpx.patch(
            f"{base}/api/profiles/canberra-light",
            json={"bells": {"4": {"spring": {"preload_n": 0.5}}}},
            headers=ed,
        )
        assert r.status_code == 200, r.text
        r = httpx.post(
            f"{base}/api/rooms/main/profile",
            json={"profile": "canberra-light"},
            headers=ed,
            timeout=30,
        )
        assert r.status_code == 200, r.text
        applied = performer.wait_for("profile_applied", lambda m: "how" in m)
        assert applied["profile"] == "canberra-light" and applied["how"] == "live"
        play(performer, 4)
        assert performer.wait_for("strike", lambda m: m["bell"] == 4)["velocity_m_s"] > 0
        # another instrument: the engine restarts on it and the room plays on
        r = httpx.post(
            f"{base}/api/rooms/main/profile",
            json={"profile": "loughborough"},
            headers=ed,
            timeout=30,
        )
        assert r.status_code == 200 and r.json()["applied"]["how"] == "restarted"
        performer.wait_for("engine", lambda m: m["connected"], timeout_s=60)
        room = httpx.get(f"{base}/api/rooms/main", headers=ed).json()
        assert room["profile"] == "loughborough" and len(room["instrument"]["bells"]) == 47
        # a performer may not apply profiles
        pf = {"Authorization": f"Bearer {s.token('performer')}"}
        r = httpx.post(f"{base}/api/rooms/main/profile", json={"profile": "canberra"}, headers=pf)
        assert r.status_code == 403
    finally:
        performer.close()
        s.stop()
