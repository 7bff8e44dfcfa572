"""The recording store: round trips (the trace's forces and the engine's beats included), a
version 1 database, decimation, statuses, durability against SIGKILL, reads while writing."""

from __future__ import annotations

import asyncio
import math
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest

import profiles
from server.app.api_recordings import _forces
from server.app.recordings import RecordingError, RecordingStore
from server.app.rooms import Room
from server.link import protocol as link
from server.link.protocol import StateFrame, Strike

PROFILE = {"id": "canberra", "name": "test", "bells": [{"bell": 1, "note": "F#3"}]}


@pytest.fixture
def store(tmp_path: Path) -> Iterator[RecordingStore]:
    s = RecordingStore(tmp_path / "rec.db")
    yield s
    s.close()


def strike(seq: int, bell: int = 4, t: float | None = None) -> Strike:
    return Strike(
        seq=seq,
        bell=bell,
        t=10.0 + 0.1 * seq if t is None else t,
        velocity_m_s=0.1 * seq,
        contact_s=0.0009,
        still_moving=seq % 2 == 0,
        resting=seq % 3 == 0,
    )


def frame(seq: int, t: float, n: int = 5) -> StateFrame:
    baton = np.linspace(0.0, 0.2, n) + 0.001 * seq
    force = np.linspace(0.0, 40.0, n) + 0.25 * seq  # N; float32 exact
    z = np.zeros(n)
    return StateFrame(seq, t, baton, z, z, force, np.zeros(n, dtype=np.uint8))


def test_round_trip(store: RecordingStore) -> None:
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=10.0, title="Prelude")
    sent = [strike(k) for k in range(1, 21)]
    for s in sent:
        store.add_strike(rid, s)
    store.add_strike(rid, sent[4])  # an engine resend: kept once
    store.add_input(
        rid, 10.05, "force", {"type": "force", "bell": 4, "action": "press", "force_n": 3.5}
    )
    store.add_input(rid, 10.5, "cue", {"type": "cue", "kind": "tick"})
    for k in range(30):
        store.add_state(rid, frame(k, 10.0 + k / 10))
    store.stop(rid, t=13.5)
    store.flush()
    assert store.strikes(rid) == sent
    assert store.inputs(rid) == [
        {
            "t": 10.05,
            "kind": "force",
            "msg": {"type": "force", "bell": 4, "action": "press", "force_n": 3.5},
        },
        {"t": 10.5, "kind": "cue", "msg": {"type": "cue", "kind": "tick"}},
    ]
    times, angles = store.trace(rid)
    assert times.tolist() == [10.0 + k / 10 for k in range(30)]
    assert angles.shape == (30, 5)
    assert np.allclose(angles, [frame(k, 0).baton_rad for k in range(30)], atol=1e-7)
    times_f, angles_f, forces = store.trace_with_force(rid)
    assert times_f.tolist() == times.tolist()
    assert np.array_equal(angles_f, angles)
    assert np.array_equal(forces, [frame(k, 0).force_n for k in range(30)])
    rec = store.get(rid)
    assert rec["profile"] == PROFILE
    assert rec["status"] == "stopped" and rec["stopped_at"] >= rec["started_at"]
    assert rec["strikes"] == 20 and rec["title"] == "Prelude" and rec["started_by"] == "performer"
    assert rec["duration_s"] == pytest.approx(3.5)
    summary = {k: v for k, v in rec.items() if k != "profile"}
    assert store.list() == [summary] and store.list("hall") == [summary]
    assert store.list("elsewhere") == []


# the schema of version 1, before the trace kept forces
_SCHEMA_V1 = """
CREATE TABLE recordings (
    id INTEGER PRIMARY KEY AUTOINCREMENT, room TEXT NOT NULL, profile_id TEXT NOT NULL,
    profile_json TEXT NOT NULL, title TEXT, started_at REAL NOT NULL, started_by TEXT NOT NULL,
    t0 REAL NOT NULL, stopped_at REAL,
    status TEXT NOT NULL CHECK (status IN ('recording', 'stopped', 'interrupted')),
    strikes INTEGER NOT NULL DEFAULT 0, end_t REAL);
CREATE TABLE strikes (
    recording_id INTEGER NOT NULL REFERENCES recordings(id) ON DELETE CASCADE,
    n INTEGER NOT NULL, seq INTEGER NOT NULL, bell INTEGER NOT NULL, t REAL NOT NULL,
    velocity_m_s REAL NOT NULL, contact_s REAL NOT NULL, still_moving INTEGER NOT NULL,
    resting INTEGER NOT NULL, PRIMARY KEY (recording_id, n), UNIQUE (recording_id, seq, t, bell)
) WITHOUT ROWID;
CREATE TABLE inputs (
    recording_id INTEGER NOT NULL REFERENCES recordings(id) ON DELETE CASCADE,
    t REAL NOT NULL, kind TEXT NOT NULL, json TEXT NOT NULL);
CREATE INDEX inputs_by_recording ON inputs (recording_id, t);
CREATE TABLE trace (
    recording_id INTEGER NOT NULL REFERENCES recordings(id) ON DELETE CASCADE,
    t REAL NOT NULL, n INTEGER NOT NULL, baton BLOB NOT NULL);
CREATE INDEX trace_by_recording ON trace (recording_id, t);
PRAGMA user_version = 1;
"""


def test_a_version_1_database_opens_and_reads_with_no_forces(tmp_path: Path) -> None:
    path = tmp_path / "v1.db"
    old = [np.array([0.1, 0.2, 0.3]), np.array([0.15, 0.25, 0.35])]
    with sqlite3.connect(path) as con:
        con.executescript(_SCHEMA_V1)
        con.execute(
            "INSERT INTO recordings VALUES (3, 'hall', 'canberra', '{}', NULL, 1.0, "
            "'performer', 5.0, 2.0, 'stopped', 0, 5.1)"
        )
        con.executemany(
            "INSERT INTO trace VALUES (3, ?, 3, ?)",
            [(5.0 + 0.05 * k, a.astype("<f4").tobytes()) for k, a in enumerate(old)],
        )
    con.close()
    store = RecordingStore(path)
    try:
        times, angles = store.trace(3)
        assert times.tolist() == [5.0, 5.05]
        assert np.allclose(angles, old, atol=1e-7)
        times_f, angles_f, forces = store.trace_with_force(3)
        assert times_f.tolist() == [5.0, 5.05] and np.array_equal(angles_f, angles)
        assert forces.shape == (2, 3) and np.isnan(forces).all()
        assert _forces(forces) is None  # the endpoint's force_n: null
        # the same file records forces from now on, next to the old trace
        rid = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
        assert rid == 4
        store.add_state(rid, frame(1, 0.0, n=3))
        store.stop(rid)
        store.flush()
        _, _, forces = store.trace_with_force(rid)
        assert np.array_equal(forces, [frame(1, 0.0, n=3).force_n])
    finally:
        store.close()
    with sqlite3.connect(path) as con:
        assert con.execute("PRAGMA user_version").fetchone() == (2,)
        assert [r[1] for r in con.execute("PRAGMA table_info(trace)")] == [
            "recording_id",
            "t",
            "n",
            "baton",
            "force",
        ]
    con.close()
    again = RecordingStore(path)  # a second open finds the column there
    assert [r["id"] for r in again.list()] == [3, 4]
    again.close()


def test_forces_as_json() -> None:
    nan = math.nan
    assert _forces(np.array([[1.5, nan], [nan, nan]])) == [[1.5, None], [None, None]]
    assert _forces(np.full((2, 3), nan)) is None
    assert _forces(np.zeros((0, 0))) == []


def test_engine_beats_are_recorded_as_inputs(tmp_path: Path) -> None:
    store = RecordingStore(tmp_path / "b.db")
    room = Room("hall", profiles.load("canberra"), tmp_path, recordings=store, spawn_engine=False)
    try:
        room._on_message(link.CueEvent(t=1.0), 0.0)  # not recording: not kept
        assert room.start_recording("teacher") is None
        assert room.recording is not None
        rid = room.recording["id"]
        for t in (12.5, 13.0, 13.5):
            room._on_message(link.CueEvent(t=t), 0.0)
        room._on_message(link.Fault(t=13.6, raised=["TIMER"], cleared=[]), 0.0)
        assert room.stop_recording("teacher") is None
        room._on_message(link.CueEvent(t=14.0), 0.0)
        store.flush()
        assert store.inputs(rid) == [
            {"t": t, "kind": "beat", "msg": {"type": "cue", "t": t}} for t in (12.5, 13.0, 13.5)
        ]
        assert store.get(rid)["duration_s"] == pytest.approx(13.5)  # t0 0: no clock yet
    finally:
        store.close()


def test_a_recording_starts_at_the_latest_frame_not_ahead_of_it(tmp_path: Path) -> None:
    """The clock's estimate of the engine's present runs ahead of the frames by the link's lag:
    a recording started at it would begin after frames and strikes still arriving."""
    store = RecordingStore(tmp_path / "s.db")
    room = Room("hall", profiles.load("canberra"), tmp_path, recordings=store, spawn_engine=False)
    n = len(room.instrument.bells)

    def frame(t: float) -> StateFrame:
        z = np.zeros(n, dtype=np.float32)
        return StateFrame(0, t, z, z, z, z, np.zeros(n, dtype=np.uint8))

    try:
        room.clock.offset_s = 50.0 - time.monotonic()  # engine "now" ≈ 50 s ...
        assert room.recording_start_t() == pytest.approx(50.0, abs=1.0)  # no frame yet
        room._on_state(frame(49.5), 0.0)  # ... the latest frame 0.5 s behind it
        assert room.start_recording("teacher") is None
        rid = room.recording["id"]  # type: ignore[index]
        room._on_strike(
            link.Strike(
                bell=3,
                t=49.6,
                velocity_m_s=0.5,
                seq=1,
                contact_s=0.001,
                still_moving=False,
                resting=False,
            ),
            0.0,
        )
        room._on_state(frame(49.7), 0.0)
        assert room.stop_recording("teacher") is None
        store.flush()
        rec = store.get(rid)
        assert rec["t0"] == 49.5
        t, _ = store.trace(rid)
        assert [s["t"] for s in store.strikes(rid)] == [49.6]
        assert t.min() >= rec["t0"] and rec["duration_s"] == pytest.approx(0.2)

        async def a_new_engine() -> None:  # its own time base
            room._on_connected(
                link.Hello(
                    version=1, token="t", engine="another run", profile="canberra", bells=[1]
                )
            )

        asyncio.run(a_new_engine())
        assert room.latest_frame_t is None
    finally:
        store.close()


def test_restarted_engine_numbers_from_one_again(store: RecordingStore) -> None:
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    first = [strike(k, t=float(k)) for k in (1, 2, 3)]
    again = [strike(k, t=0.5 + k) for k in (1, 2)]  # same seqs, new times: new strikes
    for s in first + again:
        store.add_strike(rid, s)
    store.stop(rid)
    store.flush()
    assert store.strikes(rid) == first + again
    assert store.get(rid)["duration_s"] == pytest.approx(3.0)


@pytest.mark.parametrize(("rate", "kept"), [(50.0, 30), (30.0, 30), (60.0, 60), (10.0, 10)])
def test_trace_decimation(tmp_path: Path, rate: float, kept: int) -> None:
    store = RecordingStore(tmp_path / "d.db", trace_rate_hz=rate)
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    for k in range(60):  # one second at 60 Hz
        store.add_state(rid, frame(k, k / 60))
    store.flush()
    times, _ = store.trace(rid)
    store.close()
    assert times.size == kept
    assert np.diff(times).min() >= 1.0 / rate - 1e-9


def test_trace_decimation_with_jitter(store: RecordingStore) -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.03, 400))
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    for k, tk in enumerate(t):
        store.add_state(rid, frame(k, float(tk)))
    store.flush()
    times, _ = store.trace(rid)
    assert np.diff(times).min() >= 0.02 - 1e-9
    # no frame was dropped that was due: each gap of kept frames spans at most one extra frame
    gaps = np.diff(times)
    assert gaps.max() <= 0.02 + 0.03 + 1e-9
    assert set(times) <= set(t)


def test_statuses_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    store = RecordingStore(path)
    a = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    b = store.start("hall", "canberra", PROFILE, "teacher", t0=1.0)
    assert b == a + 1 and store.recording_ids() == [a, b]
    store.flush()
    assert [r["status"] for r in store.list()] == ["recording", "recording"]
    store.stop(a)
    with pytest.raises(KeyError, match=f"recording {a} is not recording"):
        store.add_strike(a, strike(1))
    with pytest.raises(KeyError, match=f"recording {a} is not recording"):
        store.stop(a)
    store.flush()
    with pytest.raises(KeyError, match="no recording 999"):
        store.get(999)
    for read in (store.strikes, store.inputs, store.trace, store.delete):
        with pytest.raises(KeyError, match="no recording 999"):
            read(999)
    store.close()  # a clean close stops what is open
    again = RecordingStore(path)
    assert [r["status"] for r in again.list()] == ["stopped", "stopped"]
    again.close()


def test_left_recording_becomes_interrupted_and_ids_are_not_reused(tmp_path: Path) -> None:
    path = tmp_path / "i.db"
    store = RecordingStore(path)
    a = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    store.add_strike(a, strike(1))
    store.flush()
    store.delete(a)
    b = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    store.add_strike(b, strike(1))
    store.flush()
    # a crash: the writer never closes; a raw connection shows the row still 'recording'
    with sqlite3.connect(path) as con:
        assert con.execute("SELECT status FROM recordings").fetchall() == [("recording",)]
    again = RecordingStore(path)
    assert [(r["id"], r["status"], r["strikes"]) for r in again.list()] == [(b, "interrupted", 1)]
    assert again.strikes(b) == [strike(1)]
    c = again.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    assert c > b > a
    again.delete(c)
    with pytest.raises(KeyError):
        again.get(c)
    again.close()
    store.close()


_CHILD = r"""
import sys, time
from server.app.recordings import RecordingError, RecordingStore
store = RecordingStore(sys.argv[1], commit_interval_s=0.2)
rid = store.start("hall", "canberra", {"id": "canberra"}, "performer", t0=0.0)
print("id", rid, flush=True)
seq = 0
while True:
    seq += 1
    store.add_strike(rid, {"seq": seq, "bell": 1 + seq % 50, "t": seq * 0.004,
                           "velocity_m_s": 0.5, "contact_s": 0.001, "still_moving": False,
                           "resting": False})
    store.add_input(rid, seq * 0.004, "stroke", {"type": "stroke", "bell": 3})
    print(seq, time.monotonic(), flush=True)
    time.sleep(0.004)  # the pace of a busy performer, not synchronisation
"""


def test_sigkill_loses_at_most_half_a_second(tmp_path: Path) -> None:
    path = tmp_path / "k.db"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True
    )
    assert child.stdout is not None
    handed: dict[int, float] = {}
    try:
        head = child.stdout.readline().split()
        assert head[0] == "id"
        rid = int(head[1])
        while len(handed) < 300:  # about 1.3 s of strikes
            seq, when = child.stdout.readline().split()
            handed[int(seq)] = float(when)
        os.kill(child.pid, signal.SIGKILL)
        killed = time.monotonic()
        for line in child.stdout:  # whatever it printed before it died
            seq, when = line.split()
            handed[int(seq)] = float(when)
    finally:
        child.kill()
        child.wait(10)
        child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    store = RecordingStore(path)
    rec = store.get(rid)
    stored = [s["seq"] for s in store.strikes(rid)]
    store.close()
    assert rec["status"] == "interrupted"
    assert stored == list(range(1, len(stored) + 1))  # a prefix: nothing in between lost
    assert rec["strikes"] == len(stored)
    due = [seq for seq, when in handed.items() if when < killed - 0.5]
    assert due and max(due) <= len(stored)


def test_reads_while_writing(store: RecordingStore) -> None:
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    total = 3000
    done, looked = threading.Event(), threading.Event()

    def engine() -> None:
        for k in range(1, total + 1):
            store.add_strike(rid, strike(k, t=k * 0.001))
            if k % 10 == 0:
                store.add_state(rid, frame(k, k * 0.001))
            if k % 500 == 0:
                store.flush()
            if k % 100 == 0:  # let a read come in between batches, as the loop would
                looked.wait(5.0)
                looked.clear()
        done.set()

    writer = threading.Thread(target=engine)
    writer.start()
    seen = [0]
    deadline = time.monotonic() + 20.0
    while not (done.is_set() and seen[-1] == total) and time.monotonic() < deadline:
        seqs = [x["seq"] for x in store.strikes(rid)]
        n = len(seqs)
        assert seqs == list(range(1, n + 1))  # a consistent prefix
        assert store.list()[0]["strikes"] <= total
        store.trace(rid)
        assert n >= seen[-1]  # committed data only grows
        seen.append(n)
        looked.set()
        if done.is_set() and n < total:
            store.flush()
    writer.join()
    assert seen[-1] == total
    assert any(0 < n < total for n in seen), "no read landed while writing"
    assert [s["seq"] for s in store.strikes(rid)] == list(range(1, total + 1))


def test_commits_without_flush(store: RecordingStore) -> None:
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    store.add_strike(rid, strike(1))
    handed = time.monotonic()
    while not store.strikes(rid):
        assert time.monotonic() - handed < 2.0, "a pending strike was not committed"
        threading.Event().wait(0.01)
    assert time.monotonic() - handed < 1.0


def test_a_failed_write_is_reported(store: RecordingStore) -> None:
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=0.0)
    bad = np.array(["not an angle"])
    store.add_state(rid, StateFrame(1, 0.0, bad, bad, bad, bad, np.zeros(1, dtype=np.uint8)))
    with pytest.raises(RecordingError, match="writer failed"):
        store.flush()
    with pytest.raises(RecordingError):
        store.add_strike(rid, strike(1))
    with pytest.raises(RecordingError):
        store.close()


def test_a_bell_a_frame_lacks_is_null_not_a_failure() -> None:
    from server.app.api_recordings import _nulls

    nan = float("nan")
    assert _nulls(np.array([[0.1, nan]], dtype=np.float32)) == [[pytest.approx(0.1), None]]


def test_a_strike_recorded_at_its_impact_is_completed_by_its_end(store: RecordingStore) -> None:
    """Live strikes come at their impact, their contact to come: recorded then (in the order
    of the impacts), each completed by its end, an end that comes just after the stop too."""
    rid = store.start("hall", "canberra", PROFILE, "performer", t0=10.0)
    impacts = [msgspec.structs.replace(strike(k), contact_s=None, resting=None) for k in (1, 2, 3)]
    for s in impacts:
        store.add_strike(rid, s)
    store.end_strike(rid, 2, 0.0012, False)  # the second left the bell first
    store.end_strike(rid, 1, 0.02, True)  # the first rests on it
    store.stop(rid, t=11.0)
    store.end_strike(rid, 3, 0.0009, False)  # its end after the stop
    store.flush()
    got = store.strikes(rid)
    assert [s.seq for s in got] == [1, 2, 3]
    assert [(s.contact_s, s.resting) for s in got] == [
        (0.02, True),
        (0.0012, False),
        (0.0009, False),
    ]
    store.end_strike(rid, 9, 0.001, False)  # of no strike recorded: nothing changes
    store.flush()
    assert store.strikes(rid) == got


def test_resume_records_on_under_the_id_given(store: RecordingStore) -> None:
    """A recording another process began (``resume``): its row created under its id, the
    store's own next id after it; one this store had before, opened again, its strikes kept
    and none added twice; another under that id refused."""
    store.resume(7, "hall", "canberra", PROFILE, "performer", 10.0, 1000.0, "Handed over")
    for s in (1, 2):
        store.add_strike(7, strike(s, t=10.0 + s))
    store.stop(7)
    assert store.start("hall", "canberra", PROFILE, "performer", t0=0.0) == 8
    store.resume(7, "hall", "canberra", PROFILE, "performer", 10.0, 1000.2, "Handed over")
    for s in (1, 2, 3):
        store.add_strike(7, strike(s, t=10.0 + s))
    store.stop(7)
    store.flush()
    got = store.get(7)
    assert (got["status"], got["title"], got["strikes"], got["started_at"]) == (
        "stopped",
        "Handed over",
        3,
        1000.0,
    )
    assert [s.seq for s in store.strikes(7)] == [1, 2, 3]
    with pytest.raises(ValueError, match="another under that id"):
        store.resume(8, "hall", "canberra", PROFILE, "performer", 0.0, 5000.0)
