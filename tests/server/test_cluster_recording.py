"""A recording in progress continues on the new owner under the same id (``server.app.cluster
.recording``): two apps in this process sharing a real ``redis-server``, each with its own data
directory (its own recordings database). The owner A starts a recording and strikes 1..5; A
stops cleanly (its lease released) or its lease is taken; B takes the room, finds the
recording running, strikes 6..8; the recording stopped on B has, on B, strikes 1..8 in order
and once, under the id A gave it."""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import httpx
import pytest
import redis

from server.app.cluster.keys import RoomKeys

from .inprocess import Site, serve
from .test_cluster import eventually, heard, publish, shared, strike_seqs


@pytest.mark.parametrize("handover", ["clean stop", "lease taken"])
def test_a_recording_goes_on_under_the_same_id_on_the_new_owner(
    tmp_path: Path, redis_url: str, handover: str
) -> None:
    client = redis.Redis.from_url(redis_url)
    keys = RoomKeys("main")
    with ExitStack() as stack:
        first = ExitStack()
        stack.callback(first.close)
        a = first.enter_context(serve(tmp_path / "a", **shared(redis_url)))
        b = stack.enter_context(serve(tmp_path / "b", **shared(redis_url)))
        assert a.call(lambda: a.room().owner) is not None
        performer_a = a.peer("performer")
        first.callback(performer_a.close)
        listener = b.peer("listener")
        stack.callback(listener.close)
        listener.wait_for("welcome")
        performer_a.wait_for("welcome")
        performer_a.send({"type": "recording", "action": "start", "title": "handed over"})
        rec = performer_a.wait_for("recording", lambda m: m["state"] == "recording")
        assert listener.wait_for("recording")["id"] == rec["id"]  # told on B too
        eventually(lambda: client.hget(keys.recording, "id") == str(rec["id"]).encode())
        publish(a, 1, 5)
        assert listener.wait(heard(listener, 5)) and strike_seqs(listener) == [1, 2, 3, 4, 5]

        if handover == "clean stop":
            first.close()  # the lease released, A's clients gone
        else:  # another process holds the lease (B, as if A's had run out): A steps down
            me_b = b.app.state.cluster.shares["main"].me
            client.set(keys.owner, me_b, px=60_000)
            eventually(lambda: a.call(lambda: a.room().owner) is None)
            assert a.call(lambda: a.room().recording) is None  # A records no more
        eventually(lambda: b.call(lambda: b.room().fanout.relay) is not None)
        assert b.call(lambda: b.room().recording) == {**recording_of(rec), "state": "recording"}
        publish(b, 100, 3)  # numbered by B: 6, 7, 8
        assert listener.wait(heard(listener, 8)) and strike_seqs(listener) == list(range(1, 9))

        performer_b = b.peer("performer")
        stack.callback(performer_b.close)
        assert performer_b.wait_for("welcome")["recording"]["id"] == rec["id"]
        performer_b.send({"type": "recording", "action": "stop"})
        stopped = performer_b.wait_for("recording", lambda m: m["state"] == "stopped")
        assert stopped["id"] == rec["id"] and stopped["stopped_by"] == "performer"
        eventually(lambda: not client.exists(keys.recording))
        b.app.state.recordings.flush()
        got, strikes = fetched(b, rec["id"])
        assert (got["id"], got["status"], got["title"], got["started_by"]) == (
            rec["id"],
            "stopped",
            "handed over",
            "performer",
        )
        assert [s["seq"] for s in strikes] == list(range(1, 9))  # every strike, once, in order
        assert [s["bell"] for s in strikes] == [1 + i % 55 for i in [1, 2, 3, 4, 5, 100, 101, 102]]
        assert got["strikes"] == 8
        # a recording B starts next has an id of its own
        performer_b.send({"type": "recording", "action": "start", "title": "next"})
        again = performer_b.wait_for("recording", lambda m: m["title"] == "next")
        assert again["id"] > rec["id"]
        if handover == "lease taken":  # A's own copy ended when it lost the room, strikes 1..5
            a.app.state.recordings.flush()
            assert [s.seq for s in a.app.state.recordings.strikes(rec["id"])] == [1, 2, 3, 4, 5]
        assert not b.complaints(), b.complaints()


def recording_of(msg: dict[str, object]) -> dict[str, object]:
    return {"id": msg["id"], "by": msg["by"], "title": msg["title"]}


def fetched(site: Site, rec_id: int) -> tuple[dict[str, object], list[dict[str, object]]]:
    """``GET /api/recordings/{id}`` and its strikes, on ``site``."""
    auth = {"Authorization": f"Bearer {site.token('performer')}"}
    got = httpx.get(f"{site.base_url}/api/recordings/{rec_id}", headers=auth)
    strikes = httpx.get(f"{site.base_url}/api/recordings/{rec_id}/strikes", headers=auth)
    assert got.status_code == strikes.status_code == 200, (got.text, strikes.text)
    return got.json(), strikes.json()
