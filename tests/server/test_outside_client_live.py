"""Issue 12's three security probes against a real ``carillon serve`` process, as the outside
client ran them: a listener's resync flood on a room of more than 3,000 real strikes (a teacher's
ping round trip stays within 100 ms, the audience loses nothing), a re-created room refusing the
old invites, and no revocation across rooms."""

from __future__ import annotations

import functools
import time

import httpx

from server.app.auth import Authority
from server.tools.serve_process import ServeProcess

from .serving import SECRET
from .wsclient import Peer

ROOM_STRIKES = 3000
RESYNCS = 20
PING_LIMIT_S = 0.100  # on a quiet machine; a busy one's own round trips, ×3, if longer


def round_trips(p: Peer, n: int) -> list[float]:
    trips = []
    for _ in range(n):
        sent = time.monotonic()
        p.round_trip()
        trips.append(time.monotonic() - sent)
    return trips


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def token_of(link: str) -> str:
    return link.split("token=")[1]


def heard_at_least(audience: Peer, n: int) -> bool:
    return len(audience.of("strike")) >= n


def chords(performers: list[Peer], audience: Peer, until: int) -> None:
    """Every key of the clavier at once, chord after chord, each waited for and sent by the
    performers in turn (each connection keeps within its rate), until the room holds ``until``
    strikes."""
    keys = [b["key_midi"] for b in performers[0].wait_for("welcome")["instrument"]["bells"]]
    for i in range(4 * until // len(keys)):  # a bound: a chord sounds most of its bells
        heard = len(audience.of("strike"))
        if heard >= until:
            return
        for k in keys:
            performers[i % len(performers)].send({"type": "note", "key": k, "velocity": 127})
        audience.wait(functools.partial(heard_at_least, audience, heard + len(keys) - 5), 10.0)
    raise AssertionError(f"the room reached only {len(audience.of('strike'))} strikes")


def test_a_resync_flood_costs_the_room_nothing(served: ServeProcess) -> None:
    performers = [Peer(served.ws_url("performer"), served.origin) for _ in range(2)]
    teacher = Peer(served.ws_url("teacher"), served.origin)
    audience = Peer(served.ws_url("listener"), served.origin)
    flood = Peer(served.ws_url("listener"), served.origin)
    everyone = [*performers, teacher, audience, flood]
    try:
        for p in everyone:
            p.wait_for("welcome")
        teacher.send({"type": "subscribe", "state": False})
        chords(performers, audience, ROOM_STRIKES)
        quiet = round_trips(teacher, 20)  # the machine's own, before the flood
        limit = max(PING_LIMIT_S, 3 * max(quiet))
        for _ in range(RESYNCS):  # back to back, each for the whole history
            flood.send({"type": "resync", "from_seq": 1})
        trips: list[float] = []
        while len(flood.of("strikes")) < RESYNCS and len(trips) < 2000:
            trips += round_trips(teacher, 1)
        assert len(flood.of("strikes")) == RESYNCS, flood.of("error")[-3:]
        trips += round_trips(teacher, 3)  # and a few after, as the last pages go out
        assert max(trips) <= limit, (max(trips), len(trips), max(quiet))
        # the performer plays on: a chord during the flood's aftermath reaches everyone
        before = len(audience.of("strike"))
        chords(performers, audience, before + 40)
        performers[0].round_trip()
        seqs = [m["seq"] for m in audience.of("strike")]
        first = seqs[0]
        assert seqs == list(range(first, first + len(seqs))), "the audience lost strikes"
        room = httpx.get(
            f"{served.base_url}/api/rooms/main", headers=bearer(served.token("listener"))
        ).json()
        assert audience.wait(lambda: audience.of("strike")[-1]["seq"] == room["strikes"], 10.0)
        print(
            f"resync flood on {room['strikes']} strikes: teacher ping max "
            f"{max(trips) * 1e3:.1f} ms over {len(trips)} round trips (before the flood: "
            f"{max(quiet) * 1e3:.1f} ms)"
        )
    finally:
        for p in everyone:
            p.close()


def test_a_recreated_room_refuses_the_old_invites(served: ServeProcess) -> None:
    editor = bearer(served.token("editor"))
    with httpx.Client(base_url=served.base_url, timeout=60.0) as http:
        made = http.post(
            "/api/rooms", json={"id": "lesson-2", "profile": "canberra"}, headers=editor
        )
        assert made.status_code == 201, made.text
        old = {r: token_of(link) for r, link in made.json()["invites"].items()}
        assert http.delete("/api/rooms/lesson-2", headers=bearer(old["editor"])).status_code == 204
        again = http.post(
            "/api/rooms", json={"id": "lesson-2", "profile": "canberra"}, headers=editor
        )
        assert again.status_code == 201, again.text
        new = {r: token_of(link) for r, link in again.json()["invites"].items()}
        assert http.get("/api/rooms/lesson-2", headers=bearer(old["editor"])).status_code == 401
        assert http.delete("/api/rooms/lesson-2", headers=bearer(old["editor"])).status_code == 401
        host = served.base_url.removeprefix("http://")
        stale = Peer(f"ws://{host}/ws/lesson-2?token={old['listener']}", served.origin)
        assert stale.wait_closed(10.0) == 4401
        assert http.delete("/api/rooms/lesson-2", headers=bearer(new["editor"])).status_code == 204


def test_no_revocation_across_rooms(served: ServeProcess) -> None:
    with httpx.Client(base_url=served.base_url, timeout=60.0) as http:
        made = http.post(
            "/api/rooms",
            json={"id": "lesson-3", "profile": "canberra"},
            headers=bearer(served.token("editor")),
        )
        assert made.status_code == 201, made.text
        other_editor = bearer(token_of(made.json()["invites"]["editor"]))
        victim = served.token("listener")  # main's (its id is in its payload, unencrypted)
        victim_id = Authority(SECRET, 60).claims(victim).token_id
        r = http.post(
            "/api/rooms/lesson-3/invites/revoke", json={"id": victim_id}, headers=other_editor
        )
        assert r.status_code == 200, r.text
        assert http.get("/api/rooms/main", headers=bearer(victim)).status_code == 200
        listener = Peer(served.ws_url("listener"), served.origin)
        try:
            listener.round_trip()
        finally:
            listener.close()
        assert http.delete("/api/rooms/lesson-3", headers=other_editor).status_code == 204
