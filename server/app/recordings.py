"""Durable recordings: every strike, the inputs and the baton trace, in SQLite as they happen.

The database is in WAL mode with ``synchronous=NORMAL``: a transaction is durable against a
crash of the process (SIGKILL included) once its commit returns, because the WAL is in the OS's
hands by then; only an OS crash or power loss can lose the last commits. One writer thread owns
the writing connection and is fed by a queue, so callers (on an asyncio loop) never wait for the
disk: ``add_*`` only enqueue. The writer commits at least every ``commit_interval_s`` while
anything is pending, so a killed process loses at most that interval plus one commit (about
0.2–0.3 s by default). Reads open their own connection and see what is committed.

``start`` returns the recording's id at once: ids come from a counter that the store, the only
writer of its file, initialises from the database (never reusing an id, deleted ones included);
the writer inserts the row with that id ahead of anything written for it.

A strike whose (seq, t, bell) is already stored in the recording (an engine resend) is ignored.
Strikes are kept in arrival order, which is seq order within one engine run (a restarted engine
numbers from 1 again, at new times).

The baton trace keeps, per kept state frame, the baton angles and the force at each tip. It is
decimated: a state frame is kept only if it comes at least 1/``trace_rate_hz`` (engine time)
after the last frame kept. Note that with 60 Hz frames and the default 50 Hz that keeps every
second frame (30 Hz); pass a rate at or above the frame rate to keep them all.

A database from schema version 1 (a trace without forces) opens as it is: the ``force`` column
is added, NULL for the frames stored before (read back as NaN, see ``trace_with_force``).

On opening, recordings left 'recording' (their process died) become 'interrupted', data kept.
Only one process may open a database file at a time.

Exceptions: ``KeyError`` for an unknown or no longer recording id (the message names it);
``RecordingError`` (from ``flush``/``close``/``add_*``) once the writer has failed on disk.
"""

from __future__ import annotations

import builtins
import json
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping
from concurrent.futures import Future
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from server.link.protocol import Message, StateFrame, Strike, dumps

SCHEMA_VERSION = 2  # 2: trace.force
STATUSES = ("recording", "stopped", "interrupted")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS recordings (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    room TEXT NOT NULL,
    profile_id TEXT NOT NULL,
    profile_json TEXT NOT NULL,
    title TEXT,
    started_at REAL NOT NULL,
    started_by TEXT NOT NULL,
    t0 REAL NOT NULL,
    stopped_at REAL,
    status TEXT NOT NULL CHECK (status IN ('recording', 'stopped', 'interrupted')),
    strikes INTEGER NOT NULL DEFAULT 0,
    end_t REAL
);
CREATE TABLE IF NOT EXISTS strikes (
    recording_id INTEGER NOT NULL REFERENCES recordings(id) ON DELETE CASCADE,
    n INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    bell INTEGER NOT NULL,
    t REAL NOT NULL,
    velocity_m_s REAL NOT NULL,
    contact_s REAL NOT NULL,
    still_moving INTEGER NOT NULL,
    resting INTEGER NOT NULL,
    PRIMARY KEY (recording_id, n),
    UNIQUE (recording_id, seq, t, bell)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS inputs (
    recording_id INTEGER NOT NULL REFERENCES recordings(id) ON DELETE CASCADE,
    t REAL NOT NULL,
    kind TEXT NOT NULL,
    json TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS inputs_by_recording ON inputs (recording_id, t);
CREATE TABLE IF NOT EXISTS trace (
    recording_id INTEGER NOT NULL REFERENCES recordings(id) ON DELETE CASCADE,
    t REAL NOT NULL,
    n INTEGER NOT NULL,
    baton BLOB NOT NULL,
    force BLOB
);
CREATE INDEX IF NOT EXISTS trace_by_recording ON trace (recording_id, t);
"""


# a recording's row as it begins (``start``), or as it is taken up again (``resume``: OR IGNORE)
# from its payload (room, profile_id, profile_json, title, started_at, started_by, t0), end_t = t0
_INSERT = (
    "INSERT {} INTO recordings (id, room, profile_id, profile_json, title, "
    "started_at, started_by, t0, status, end_t) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'recording', ?)"
)


class RecordingError(RuntimeError):
    """The writer thread failed to write (disk full, database locked, ...)."""


@dataclass
class _Live:
    """The writer's view of a recording being written."""

    strikes: int = 0
    n: int = 0
    end_t: float = -math.inf
    last_frame_t: float = -math.inf
    dirty: bool = False


_STOP = object()


def _connect(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(str(path), timeout=10.0, isolation_level=None, check_same_thread=False)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=NORMAL")
    con.execute("PRAGMA foreign_keys=ON")
    return con


def _unknown(rec_id: int) -> KeyError:
    return KeyError(f"no recording {rec_id}")


class RecordingStore:
    """Recordings in the SQLite file ``path`` (created if missing). ``trace_rate_hz``: the
    baton trace is kept at most this often (frames at least 1/rate apart, engine time)."""

    def __init__(
        self, path: Path | str, commit_interval_s: float = 0.2, trace_rate_hz: float = 50.0
    ) -> None:
        if commit_interval_s <= 0.0 or trace_rate_hz <= 0.0:
            raise ValueError("commit_interval_s and trace_rate_hz must be > 0")
        self.path = Path(path)
        self.commit_interval_s = commit_interval_s
        self.trace_spacing_s = 1.0 / trace_rate_hz
        con = _connect(self.path)
        con.executescript(_SCHEMA)
        if "force" not in {r[1] for r in con.execute("PRAGMA table_info(trace)")}:
            con.execute("ALTER TABLE trace ADD COLUMN force BLOB")  # a version 1 database
        con.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        con.execute("UPDATE recordings SET status='interrupted' WHERE status='recording'")
        row = con.execute(
            "SELECT max(coalesce((SELECT seq FROM sqlite_sequence "
            "WHERE name='recordings'), 0), coalesce(max(id), 0)) "
            "FROM recordings"
        ).fetchone()
        self._next_id = int(row[0]) + 1
        self._con = con
        self._lock = threading.Lock()
        self._recording: set[int] = set()
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
        self._thread.start()

    # ---- writing (any thread; never waits for the disk) ----

    def start(
        self,
        room: str,
        profile_id: str,
        profile_doc: Mapping[str, Any] | BaseModel,
        started_by: str,
        t0: float,
        title: str | None = None,
    ) -> int:
        """Begin a recording at engine time ``t0`` (s) of ``profile_doc`` (the profile document
        as used, or a pydantic model of it); returns its id at once."""
        raw = (
            profile_doc.model_dump(mode="json")
            if isinstance(profile_doc, BaseModel)
            else dict(profile_doc)
        )
        doc = json.dumps(raw, allow_nan=False, separators=(",", ":"))
        with self._lock:
            self._check()
            rec_id = self._next_id
            self._next_id += 1
            self._recording.add(rec_id)
            self._queue.put(
                (
                    "start",
                    rec_id,
                    (room, profile_id, doc, title, time.time(), started_by, float(t0)),
                )
            )
        return rec_id

    def resume(
        self,
        rec_id: int,
        room: str,
        profile_id: str,
        profile_doc: Mapping[str, Any],
        started_by: str,
        t0: float,
        started_at: float,
        title: str | None = None,
    ) -> None:
        """Record on into recording ``rec_id``, begun by another process of a cluster: its row
        is created if this store lacks it, or opened again if it has it (a recording this
        process had before it lost the room); strikes it has already are not added twice.
        ``ValueError`` if this store has another recording under that id."""
        doc = json.dumps(dict(profile_doc), allow_nan=False, separators=(",", ":"))
        with self._read() as con:
            row = con.execute(
                "SELECT room, started_at FROM recordings WHERE id=?", (rec_id,)
            ).fetchone()
        if row is not None and (row["room"] != room or abs(row["started_at"] - started_at) > 1.0):
            raise ValueError(f"recording {rec_id}: this store has another under that id")
        with self._lock:
            self._check()
            if rec_id in self._recording:
                raise ValueError(f"recording {rec_id} is recording already")
            self._next_id = max(self._next_id, rec_id + 1)
            self._recording.add(rec_id)
            self._queue.put(
                (
                    "resume",
                    rec_id,
                    (room, profile_id, doc, title, float(started_at), started_by, float(t0)),
                )
            )

    def add_strike(self, rec_id: int, msg: Strike | Mapping[str, Any]) -> None:
        """Record a strike message (seq, bell, t, velocity_m_s, contact_s, still_moving,
        resting)."""
        row = (
            int(msg["seq"]),
            int(msg["bell"]),
            float(msg["t"]),
            float(msg["velocity_m_s"]),
            float(msg.get("contact_s") or 0.0),
            int(bool(msg.get("still_moving", False))),
            int(bool(msg.get("resting", False))),
        )
        self._put("strike", rec_id, row)

    def end_strike(self, rec_id: int, seq: int, contact_s: float, resting: bool) -> None:
        """Complete strike ``seq`` (recorded at its impact) with its end: its contact and
        whether it rests. Taken even just after the recording stopped (an end comes within
        the profile's ``resting_after_s`` of its impact)."""
        self._check()
        self._queue.put(("strike_end", rec_id, (float(contact_s), int(bool(resting)), int(seq))))

    def add_input(self, rec_id: int, t: float, kind: str, msg: Message | Mapping[str, Any]) -> None:
        """Record an input (a force, stroke, note, cue ... message, or a ``beat``: the engine's
        ``cue`` event of a metronome beat or tick) at engine time ``t`` (s)."""
        self._put("input", rec_id, (float(t), str(kind), dumps(dict(msg))))

    def add_state(self, rec_id: int, frame: StateFrame) -> None:
        """Offer a state frame to the baton trace (kept if due, see ``trace_rate_hz``): its
        baton angles and tip forces."""
        self._put("state", rec_id, (float(frame.time_s), frame.baton_rad, frame.force_n))

    def stop(self, rec_id: int, t: float | None = None) -> None:
        """End a recording (at engine time ``t``, s, if given: it extends ``duration_s``)."""
        with self._lock:
            self._check()
            if rec_id not in self._recording:
                raise KeyError(f"recording {rec_id} is not recording")
            self._recording.discard(rec_id)
            self._queue.put(("stop", rec_id, (time.time(), t)))

    def flush(self, timeout_s: float = 30.0) -> None:
        """Block until everything queued so far is committed."""
        if self._closed:
            self._check()
            return
        done: Future[None] = Future()
        self._queue.put(("flush", 0, done))
        done.result(timeout_s)
        self._check()

    def close(self) -> None:
        """Stop every recording still open ('stopped'), commit everything, end the writer."""
        if self._closed:
            return
        self._closed = True
        with self._lock:
            self._recording.clear()
        self._queue.put(_STOP)
        self._thread.join()
        self._con.close()
        self._check()

    def recording_ids(self) -> list[int]:
        """Ids of the recordings now recording."""
        with self._lock:
            return sorted(self._recording)

    def _put(self, kind: str, rec_id: int, payload: Any) -> None:
        if rec_id not in self._recording:
            raise KeyError(f"recording {rec_id} is not recording")
        self._check()
        self._queue.put((kind, rec_id, payload))

    def _check(self) -> None:
        if self._error is not None:
            raise RecordingError(f"{self.path}: the writer failed: {self._error}") from None

    # ---- the writer thread ----

    def _run(self) -> None:
        live: dict[int, _Live] = {}
        pending_since: float | None = None  # monotonic time of the first uncommitted write
        while True:
            timeout = None
            if pending_since is not None:
                timeout = max(0.0, pending_since + self.commit_interval_s - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                self._commit(live)
                pending_since = None
                continue
            if item is _STOP:
                for rec_id in list(live):
                    self._write(live, "stop", rec_id, (time.time(), None))
                self._commit(live)
                return
            kind, rec_id, payload = item
            if kind == "flush":
                self._commit(live)
                pending_since = None
                payload.set_result(None)
                continue
            if pending_since is None:
                pending_since = time.monotonic()
            result = self._write(live, kind, rec_id, payload)
            if kind in ("start", "resume", "stop", "delete") or (
                time.monotonic() >= pending_since + self.commit_interval_s
            ):
                self._commit(live)
                pending_since = None
            if kind == "delete":
                payload.set_result(result and self._error is None)

    def _write(self, live: dict[int, _Live], kind: str, rec_id: int, payload: Any) -> bool:
        if self._error is not None:
            return False
        try:
            if not self._con.in_transaction:
                self._con.execute("BEGIN")
            return self._apply(live, kind, rec_id, payload)
        except Exception as e:  # the writer must outlive any one bad write
            self._fail(e)
            return False

    def _apply(self, live: dict[int, _Live], kind: str, rec_id: int, payload: Any) -> bool:
        con = self._con
        if kind == "start":
            t0 = payload[-1]
            con.execute(_INSERT.format(""), (rec_id, *payload, t0))
            live[rec_id] = _Live(end_t=t0)
            return True
        if kind == "resume":
            t0 = payload[-1]
            con.execute(_INSERT.format("OR IGNORE"), (rec_id, *payload, t0))
            con.execute(
                "UPDATE recordings SET status='recording', stopped_at=NULL WHERE id=?", (rec_id,)
            )
            count, top, end_t = con.execute(
                "SELECT r.strikes, (SELECT coalesce(max(n) + 1, 0) FROM strikes "
                "WHERE recording_id=r.id), coalesce(r.end_t, r.t0) FROM recordings r WHERE id=?",
                (rec_id,),
            ).fetchone()
            live[rec_id] = _Live(strikes=int(count), n=int(top), end_t=float(end_t))
            return True
        if kind == "delete":
            live.pop(rec_id, None)
            return self._con.execute("DELETE FROM recordings WHERE id=?", (rec_id,)).rowcount > 0
        if kind == "strike_end":
            return (
                con.execute(
                    "UPDATE strikes SET contact_s=?, resting=? WHERE recording_id=? AND seq=?",
                    (*payload[:2], rec_id, payload[2]),
                ).rowcount
                > 0
            )
        rec = live.get(rec_id)
        if rec is None:  # deleted meanwhile
            return False
        if kind == "strike":
            cur = con.execute(
                "INSERT OR IGNORE INTO strikes VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (rec_id, rec.n, *payload),
            )
            if cur.rowcount:
                rec.n += 1
                rec.strikes += 1
            rec.end_t = max(rec.end_t, payload[2])
        elif kind == "input":
            con.execute("INSERT INTO inputs VALUES (?, ?, ?, ?)", (rec_id, *payload))
            rec.end_t = max(rec.end_t, payload[0])
        elif kind == "state":
            t, baton, force = payload
            if 0.0 <= t - rec.last_frame_t < self.trace_spacing_s * (1.0 - 1e-9):
                return False  # (an earlier time is a restarted engine: kept)
            rec.last_frame_t = t
            blob = np.asarray(baton, dtype="<f4").tobytes()
            force_blob = np.asarray(force, dtype="<f4").tobytes()
            con.execute(
                "INSERT INTO trace (recording_id, t, n, baton, force) VALUES (?, ?, ?, ?, ?)",
                (rec_id, t, baton.size, blob, force_blob),
            )
            rec.end_t = max(rec.end_t, t)
        elif kind == "stop":
            stopped_at, t = payload
            if t is not None:
                rec.end_t = max(rec.end_t, float(t))
            self._update(rec_id, rec)
            con.execute(
                "UPDATE recordings SET status='stopped', stopped_at=? WHERE id=?",
                (stopped_at, rec_id),
            )
            del live[rec_id]
            return True
        rec.dirty = True
        return True

    def _update(self, rec_id: int, rec: _Live) -> None:
        self._con.execute(
            "UPDATE recordings SET strikes=?, end_t=? WHERE id=?", (rec.strikes, rec.end_t, rec_id)
        )
        rec.dirty = False

    def _commit(self, live: dict[int, _Live]) -> None:
        if not self._con.in_transaction:
            return
        try:
            for rec_id, rec in live.items():
                if rec.dirty:
                    self._update(rec_id, rec)
            self._con.execute("COMMIT")
        except sqlite3.Error as e:
            self._fail(e)

    def _fail(self, e: BaseException) -> None:
        if self._error is None:
            self._error = e
        if self._con.in_transaction:
            with suppress(sqlite3.Error):
                self._con.execute("ROLLBACK")

    # ---- reading (any thread; each call has its own connection) ----

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        con = sqlite3.connect(str(self.path), timeout=10.0)
        con.row_factory = sqlite3.Row
        try:
            yield con
        finally:
            con.close()

    def _exists(self, con: sqlite3.Connection, rec_id: int) -> None:
        if con.execute("SELECT 1 FROM recordings WHERE id=?", (rec_id,)).fetchone() is None:
            if rec_id in self._recording:  # started, not yet committed: wait for it
                self.flush()
                if con.execute("SELECT 1 FROM recordings WHERE id=?", (rec_id,)).fetchone():
                    return
            raise _unknown(rec_id)

    @staticmethod
    def _summary(row: sqlite3.Row) -> dict[str, Any]:
        end_t = row["end_t"] if row["end_t"] is not None else row["t0"]
        return {
            "id": row["id"],
            "room": row["room"],
            "profile_id": row["profile_id"],
            "title": row["title"],
            "started_at": row["started_at"],
            "started_by": row["started_by"],
            "t0": row["t0"],
            "stopped_at": row["stopped_at"],
            "status": row["status"],
            "strikes": row["strikes"],
            "duration_s": max(0.0, end_t - row["t0"]),
        }

    def list(self, room: str | None = None) -> list[dict[str, Any]]:
        """Summaries of the recordings (of ``room`` if given), oldest first. ``duration_s`` is
        the engine-time span from the start to the last data (or the stop time given)."""
        cols = (
            "id, room, profile_id, title, started_at, started_by, t0, stopped_at, status, "
            "strikes, end_t"
        )
        with self._read() as con:
            if room is None:
                rows = con.execute(f"SELECT {cols} FROM recordings ORDER BY id").fetchall()
            else:
                rows = con.execute(
                    f"SELECT {cols} FROM recordings WHERE room=? ORDER BY id", (room,)
                ).fetchall()
        return [self._summary(r) for r in rows]

    def get(self, rec_id: int) -> dict[str, Any]:
        """A recording's summary plus ``profile``, the profile document it was recorded with."""
        with self._read() as con:
            self._exists(con, rec_id)
            row = con.execute("SELECT * FROM recordings WHERE id=?", (rec_id,)).fetchone()
        if row is None:
            raise _unknown(rec_id)
        out = self._summary(row)
        out["profile"] = json.loads(row["profile_json"])
        return out

    def strikes(self, rec_id: int) -> builtins.list[Strike]:
        """The strike messages of a recording, in the order they came (as the engine sent
        them: ``link.Strike``)."""
        with self._read() as con:
            self._exists(con, rec_id)
            rows = con.execute(
                "SELECT seq, bell, t, velocity_m_s, contact_s, still_moving, "
                "resting FROM strikes WHERE recording_id=? ORDER BY n",
                (rec_id,),
            ).fetchall()
        return [
            Strike(
                seq=r["seq"],
                bell=r["bell"],
                t=r["t"],
                velocity_m_s=r["velocity_m_s"],
                contact_s=r["contact_s"],
                still_moving=bool(r["still_moving"]),
                resting=bool(r["resting"]),
            )
            for r in rows
        ]

    def inputs(self, rec_id: int) -> builtins.list[dict[str, Any]]:
        """The inputs of a recording in the order they came: ``{t, kind, msg}``."""
        with self._read() as con:
            self._exists(con, rec_id)
            rows = con.execute(
                "SELECT t, kind, json FROM inputs WHERE recording_id=? ORDER BY rowid", (rec_id,)
            ).fetchall()
        return [{"t": r["t"], "kind": r["kind"], "msg": json.loads(r["json"])} for r in rows]

    def trace(self, rec_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The baton trace: engine times (s, ``(frames,)``) and baton angles (rad,
        ``(frames, n bells)``; NaN-padded should the bell count change)."""
        times, angles, _ = self._trace(rec_id, with_force=False)
        return times, angles

    def trace_with_force(self, rec_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The baton trace with the tip forces: engine times (s, ``(frames,)``), baton angles
        (rad) and forces (N), both ``(frames, n bells)`` and NaN-padded should the bell count
        change; a frame stored without forces (by schema version 1) has NaN forces."""
        return self._trace(rec_id, with_force=True)

    def _trace(self, rec_id: int, with_force: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cols = "t, n, baton, force" if with_force else "t, n, baton"
        with self._read() as con:
            self._exists(con, rec_id)
            rows = con.execute(
                f"SELECT {cols} FROM trace WHERE recording_id=? ORDER BY rowid", (rec_id,)
            ).fetchall()
        times = np.array([r["t"] for r in rows], dtype=np.float64)
        width = max((r["n"] for r in rows), default=0)
        angles = np.full((len(rows), width), np.nan)
        forces = np.full((len(rows), width if with_force else 0), np.nan)
        for i, r in enumerate(rows):
            angles[i, : r["n"]] = np.frombuffer(r["baton"], dtype="<f4")
            if with_force and r["force"] is not None:
                f = np.frombuffer(r["force"], dtype="<f4")[:width]
                forces[i, : f.size] = f
        return times, angles, forces

    def delete(self, rec_id: int, timeout_s: float = 30.0) -> None:
        """Delete a recording and its data (stopping it if it is recording); waits for the
        writer. ``KeyError`` if there is no such recording."""
        done: Future[bool] = Future()
        with self._lock:
            self._check()
            self._recording.discard(rec_id)
            self._queue.put(("delete", rec_id, done))
        if not done.result(timeout_s):
            self._check()
            raise _unknown(rec_id)
