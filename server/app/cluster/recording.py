"""A room's running recording, shared: a new owner records on into it under the same id.

The owner records into its own store (``RecordingStore``, in its own data directory: the
processes of a cluster share Redis, not necessarily a disk) and keeps in the hash
``carillon:room:{<id>}:recording`` what another process needs to go on with it: its id, who
started it, its title, its start (wall clock and engine time), the profile it is recorded with
and ``after``, the room's last strike number when it started. Set at the start, deleted at the
stop, its expiry renewed with the lease (a cluster all gone forgets it). A process that takes
the room over and finds it opens the recording in its own store under that id (the row created
if its store lacks it), copies into it the recording's strikes from the room's stream (those
numbered after ``after``, up to the takeover: the strikes of the engine, whole where their end
came), and records on from the strikes it numbers itself.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping
from typing import Any

import redis.asyncio as aioredis

from server.app.cluster import entries
from server.app.rooms import Room

log = logging.getLogger("carillon.cluster")


class SharedRecording:
    """``Recorder.shared`` of the room ``room``'s owner: the running recording, as Redis
    keeps it (``ops``: the writes still to send, in order, with the owner's next flush)."""

    def __init__(self, room: Room, key: str) -> None:
        self.room = room
        self.key = key
        self.ops: list[tuple[str, dict[str, str] | None]] = []

    # -- Recorder.shared --------------------------------------------------------------------------
    def started(self, current: Mapping[str, Any], profile_id: str, doc: Any, t0: float) -> None:
        self.ops.append(
            (
                "set",
                {
                    "id": str(current["id"]),
                    "by": str(current["by"]),
                    "title": json.dumps(current["title"]),
                    "started_at": repr(time.time()),
                    "t0": repr(float(t0)),
                    "profile_id": profile_id,
                    "profile": json.dumps(doc, separators=(",", ":")),
                    "after": str(self.room.fanout.numbered),
                },
            )
        )

    def stopped(self, rec_id: int) -> None:
        self.ops.append(("delete", None))

    # -- the owner's writes -----------------------------------------------------------------------
    def write(self, pipe: Any, ttl_ms: int) -> list[tuple[str, dict[str, str] | None]]:
        """The writes still to send, into the pipeline ``pipe``; returned (to put back if the
        pipeline fails)."""
        ops, self.ops = self.ops, []
        for op, fields in ops:
            if op == "set":
                assert fields is not None
                pipe.delete(self.key)
                pipe.hset(self.key, mapping=fields)
                pipe.pexpire(self.key, ttl_ms)
            else:
                pipe.delete(self.key)
        return ops

    # -- a takeover -------------------------------------------------------------------------------
    async def adopt(self, client: aioredis.Redis, stream: str, last: int) -> None:
        """The room's recording, if one runs, recorded on here: opened in this process's store
        under its id, with its strikes so far (the stream's, numbered up to ``last``)."""
        recorder = self.room.recorder
        raw: Any = await client.hgetall(self.key)
        if not raw or recorder.store is None or recorder.current is not None:
            return
        rec = {k.decode(): v.decode() for k, v in raw.items()}
        rec_id, after = int(rec["id"]), int(rec["after"])
        title = json.loads(rec["title"])
        found: Any = await client.xrange(stream)
        store = recorder.store
        try:
            store.resume(
                rec_id,
                self.room.id,
                rec["profile_id"],
                json.loads(rec["profile"]),
                rec["by"],
                float(rec["t0"]),
                float(rec["started_at"]),
                title,
            )
        except ValueError as e:
            log.error("room %s: the running recording cannot go on here: %s", self.room.id, e)
            return
        copied = 0
        first: int | None = None
        for _id, fields in found:
            entry = entries.Entry.read(fields)
            if not after < entry.seq <= last:
                continue
            if entry.kind == "strike":
                strike = json.loads(entry.text)
                if strike.get("source", "engine") == "engine":
                    store.add_strike(rec_id, strike)
                    first = entry.seq if first is None else first
                    copied += 1
            elif entry.kind == "end":
                whole = json.loads(entry.whole)
                if whole.get("contact_s") is not None:
                    store.end_strike(rec_id, entry.seq, whole["contact_s"], bool(whole["resting"]))
        recorder.resume({"id": rec_id, "by": rec["by"], "title": title})
        log.info(
            "room %s: recording %d goes on here (%d strikes so far copied from the stream%s)",
            self.room.id,
            rec_id,
            copied,
            "" if first is None or first == after + 1 else f", the first {first}",
        )
