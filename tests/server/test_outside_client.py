"""What a client written only from docs/protocol.md and docs/api.md found (issue 12), each
against the whole app served in this process on a real loopback socket: a paged resync charged
to its sender, invites bound to the room instance, revocation that stays in its room, an open
connection ended when its token expires, one rule for every kind of flood, invite answers kept
from caches, one refusal shape. The three security probes also run with the room's real engine
child in ``test_outside_client_live.py``."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from server.app import messages as M

from .inprocess import Site, engine_strike, serve
from .wsclient import Peer

STRIKES = 3000


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    # outboxes large enough that a reading client is never cut off for the pages in flight
    with serve(tmp_path_factory.mktemp("outside"), outbox_bytes=64 << 20) as s:
        room = s.room()

        def fill() -> None:
            for i in range(STRIKES):
                room.publish_strike(engine_strike(1 + i % 55, 0.01 * i, i + 1), "engine")

        s.call(fill)
        yield s


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def pages(p: Peer, from_seq: int) -> list[dict[str, Any]]:
    """Resync from ``from_seq``, following ``next_seq`` page by page, as a client does."""
    got: list[dict[str, Any]] = []
    start = len(p.of("strikes"))
    while True:
        p.send({"type": "resync", "from_seq": from_seq})
        page = _nth_strikes(p, start + len(got))
        assert page["from_seq"] == from_seq
        got.append(page)
        if page["next_seq"] is None:
            return got
        from_seq = page["next_seq"]


def _nth_strikes(p: Peer, n: int) -> dict[str, Any]:
    assert p.wait(lambda: len(p.of("strikes")) > n or p.closed.is_set(), 30.0)
    found = p.of("strikes")
    assert len(found) > n, (p.close_code, p.close_reason)
    return found[n]


# -- 1. resync -------------------------------------------------------------------------------


def test_resync_answers_in_pages_continued_by_seq(site: Site) -> None:
    listener = site.peer("listener")
    try:
        welcome = listener.wait_for("welcome")
        assert welcome["limits"]["resync_page"] == M.RESYNC_PAGE
        got = pages(listener, 1)
        assert len(got) == -(-STRIKES // M.RESYNC_PAGE)
        assert all(len(p["strikes"]) <= M.RESYNC_PAGE for p in got)
        seqs = [s["seq"] for p in got for s in p["strikes"]]
        assert seqs == list(range(1, STRIKES + 1))
        assert all(p["last_seq"] == STRIKES and p["first_held"] == 1 for p in got)
        # each strike exactly as the fan-out sent it live
        live = json.loads(site.call(lambda: site.room().recent[41]))
        assert got[0]["strikes"][41] == live and live["type"] == "strike"
        # from the middle, and from past the end
        mid = pages(listener, 2900)
        assert [s["seq"] for p in mid for s in p["strikes"]] == list(range(2900, STRIKES + 1))
        end = pages(listener, STRIKES + 5)
        assert end[-1]["strikes"] == [] and end[-1]["next_seq"] is None
    finally:
        listener.close()


def test_a_resync_costs_its_sender_by_the_strikes_it_returns(site: Site) -> None:
    """100 full pages cost 1 + 256/64 = 5 tokens each: past the burst of 400, so the sender is
    throttled (a resync costing one token, as before, would not be)."""
    greedy, other = site.peer("listener"), site.peer("listener")
    try:
        greedy.wait_for("welcome")
        other.wait_for("welcome")
        for _ in range(100):
            greedy.send({"type": "resync", "from_seq": 1})
        greedy.wait_for("error", lambda m: "rate limit" in m["message"], 30.0)
        answered = len(greedy.of("strikes"))  # before the first refusal (answers are in order)
        cost = 1 + M.RESYNC_PAGE / M.RESYNC_STRIKES_PER_TOKEN
        assert answered <= site.settings.rate_burst / cost + 20  # the burst, and what refilled
        other.round_trip()
        assert not other.closed.is_set()
    finally:
        greedy.close()
        other.close()


# -- 2, 3. invites are bound to the room instance; revocation stays in its room ------------------


def test_a_recreated_room_refuses_the_old_invites(site: Site) -> None:
    with httpx.Client(base_url=site.base_url, timeout=30.0) as http:
        editor = bearer(site.token("editor"))
        made = http.post(
            "/api/rooms", json={"id": "lesson-2", "profile": "canberra"}, headers=editor
        )
        assert made.status_code == 201, made.text
        old = {role: link.split("token=")[1] for role, link in made.json()["invites"].items()}
        assert http.delete("/api/rooms/lesson-2", headers=bearer(old["editor"])).status_code == 204
        again = http.post(
            "/api/rooms", json={"id": "lesson-2", "profile": "canberra"}, headers=editor
        )
        assert again.status_code == 201, again.text
        new = {role: link.split("token=")[1] for role, link in again.json()["invites"].items()}
        for verb in ("get", "delete"):
            r = http.request(verb, "/api/rooms/lesson-2", headers=bearer(old["editor"]))
            assert r.status_code == 401 and "earlier room 'lesson-2'" in r.json()["detail"], r.text
        old_listener = site.peer("listener", "lesson-2", old["listener"])
        assert old_listener.closed.wait(10.0)
        assert old_listener.close_code == 4401 and "earlier room" in str(old_listener.close_reason)
        assert http.get("/api/rooms/lesson-2", headers=bearer(new["listener"])).status_code == 200
        assert http.delete("/api/rooms/lesson-2", headers=bearer(new["editor"])).status_code == 204


def test_a_rooms_route_revokes_only_that_rooms_invites(site: Site) -> None:
    with httpx.Client(base_url=site.base_url, timeout=30.0) as http:
        made = http.post(
            "/api/rooms",
            json={"id": "lesson-3", "profile": "canberra"},
            headers=bearer(site.token("editor")),
        )
        assert made.status_code == 201, made.text
        lesson_editor = made.json()["invites"]["editor"].split("token=")[1]
        victim = site.token("listener")  # of room main
        victim_id = site.authority.claims(victim).token_id  # readable by anyone holding it
        r = http.post(
            "/api/rooms/lesson-3/invites/revoke",
            json={"id": victim_id},
            headers=bearer(lesson_editor),
        )
        assert r.status_code == 200 and r.json()["room"] == "lesson-3", r.text
        assert http.get("/api/rooms/main", headers=bearer(victim)).status_code == 200
        still = site.peer("listener", token=victim)
        try:
            still.round_trip()
        finally:
            still.close()
        # main's own route does revoke it
        r = http.post(
            "/api/rooms/main/invites/revoke",
            json={"id": victim_id},
            headers=bearer(site.token("editor")),
        )
        assert r.status_code == 200, r.text
        assert http.get("/api/rooms/main", headers=bearer(victim)).status_code == 401
        assert http.delete("/api/rooms/lesson-3", headers=bearer(lesson_editor)).status_code == 204


# -- 4. an open connection ends with its token ---------------------------------------------------


def test_an_open_connection_is_closed_when_its_token_expires(site: Site) -> None:
    short = site.token("performer", ttl_s=2.0)
    performer = site.peer("performer", token=short)
    try:
        performer.wait_for("welcome")
        performer.round_trip()  # open and answering before expiry
        assert performer.closed.wait(60.0), "the connection outlived its token"
        assert (performer.close_code, performer.close_reason) == (4401, "the token has expired")
    finally:
        performer.close()


# -- 5. one rule for every flood -----------------------------------------------------------------

FLOODS: dict[str, str | bytes] = {
    "pings": json.dumps({"type": "ping", "id": 1, "client_t": 0.0}),
    "forbidden": json.dumps({"type": "force", "bell": 1, "action": "press", "force_n": 5.0}),
    "binary": b"\x00" * 16,
}


@pytest.mark.parametrize("kind", sorted(FLOODS))
def test_a_sustained_flood_of_any_kind_is_closed(site: Site, kind: str) -> None:
    flood, other = site.peer("listener"), site.peer("listener")
    try:
        flood.wait_for("welcome")
        other.wait_for("welcome")
        # paced as the outside client's were (about 1,000 a second): the bucket refills
        # between messages, so some are accepted all along and none is refused "in a row"
        for _ in range(5000):
            if flood.closed.is_set():
                break
            try:
                flood.ws.send(FLOODS[kind])
            except Exception:  # closed under us
                break
            time.sleep(0.001)  # the load's pace, not a wait for anything
        assert flood.closed.wait(30.0), f"a flood of {kind} was never closed"
        assert flood.close_code == M.CLOSE_CODES["flooding"], (flood.close_code, flood.close_reason)
        # at most one rate-limit error a second came back, not one per message
        assert len([m for m in flood.of("error") if "rate limit" in m["message"]]) <= 30
        other.round_trip()
    finally:
        flood.close()
        other.close()


def test_a_burst_within_the_limit_is_answered_whole(site: Site) -> None:
    p = site.peer("listener")
    try:
        p.wait_for("welcome")
        burst = site.settings.rate_burst - 10
        for i in range(burst):
            p.send({"type": "ping", "id": i, "client_t": 0.0})
        p.round_trip()
        assert len(p.of("pong")) == burst + 1 and not p.of("error") and not p.closed.is_set()
    finally:
        p.close()


# -- 7, the documents: no caching of invites, one refusal shape ----------------------------------


def test_answers_carrying_invites_are_not_cached(site: Site) -> None:
    with httpx.Client(base_url=site.base_url, timeout=30.0) as http:
        editor = bearer(site.token("editor"))
        r = http.get("/api/rooms/main/invites/listener", headers=editor)
        assert r.status_code == 200 and r.headers["cache-control"] == "no-store"
        r = http.post("/api/rooms", json={"id": "lesson-4", "profile": "canberra"}, headers=editor)
        assert r.status_code == 201 and r.headers["cache-control"] == "no-store"
        own = bearer(r.json()["invites"]["editor"].split("token=")[1])
        assert http.delete("/api/rooms/lesson-4", headers=own).status_code == 204


@pytest.mark.parametrize(
    "method,path,body",
    [
        ("GET", "/api/recordings/abc", None),  # a path parameter
        ("POST", "/api/rooms", b'{"id": "Not A Room", "profile": "canberra"}'),  # a body field
        ("POST", "/api/rooms", b'{"id": "ok"}'),  # a missing body field
        ("POST", "/api/rooms", b'{"id": '),  # not JSON
    ],
)
def test_every_refusal_is_one_shape(site: Site, method: str, path: str, body: bytes | None) -> None:
    with httpx.Client(base_url=site.base_url, timeout=30.0) as http:
        r = http.request(
            method,
            path,
            content=body,
            headers={**bearer(site.token("editor")), "Content-Type": "application/json"},
        )
    assert r.status_code == 422, r.text
    doc = r.json()
    assert isinstance(doc["detail"], str) and doc["detail"], doc
    assert all(isinstance(e["msg"], str) and isinstance(e["loc"], list) for e in doc["errors"])
