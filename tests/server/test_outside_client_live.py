"""Issue 12's three security probes as the outside client ran them, against the whole app served
in this process with its real engine child (``tests/server/inprocess.py``): a listener's resync
flood on a room of more than 3,000 strikes (a teacher's ping round trip stays within 100 ms, the
audience loses nothing, and the engine's strikes played after the flood reach it in order), a
re-created room refusing the old invites, and no revocation across rooms.

The room's history is handed over as the engine's link delivers strikes (``Room.publish_strike``,
numbered and fanned out by the room), not played: 3,000 strikes played through the engine take
~10 s of its real time (a chord of the whole clavier every ~180 ms), and it is the history's size,
not its origin, that a resync answers from. At the end the server has logged no error and no
traceback, and its engine never exited."""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator

import httpx
import pytest

from server.app.auth import Authority

from .inprocess import Site, engine_strike, serve_with_engine
from .serving import SECRET
from .wsclient import Peer

ROOM_STRIKES = 3000
RESYNCS = 20
PING_LIMIT_S = 0.100  # on a quiet machine; a busy one's own round trips, ×3, if longer


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    """The app as ``carillon serve --no-realtime --no-viser`` runs it: the default room's
    engine child (ready before the first test), this suite's secret."""
    with serve_with_engine(tmp_path_factory.mktemp("outside_live"), secret=SECRET) as s:
        yield s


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


def test_a_resync_flood_costs_the_room_nothing(site: Site) -> None:
    performers = [site.peer("performer") for _ in range(2)]
    teacher, audience, flood = site.peer("teacher"), site.peer("listener"), site.peer("listener")
    everyone = [*performers, teacher, audience, flood]
    try:
        for p in everyone:
            p.wait_for("welcome")
        teacher.send({"type": "subscribe", "state": False})
        room = site.room()

        def history() -> None:  # as the engine's link hands strikes to the room
            for i in range(ROOM_STRIKES):
                room.publish_strike(engine_strike(1 + i % 55, 0.01 * i, i + 1), "engine")

        site.call(history)
        assert audience.wait(lambda: len(audience.of("strike")) == ROOM_STRIKES, 30.0)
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
        said = httpx.get(
            f"{site.base_url}/api/rooms/main", headers=bearer(site.token("listener"))
        ).json()
        assert said["strikes"] >= ROOM_STRIKES + 40
        assert audience.wait(lambda: audience.of("strike")[-1]["seq"] == said["strikes"], 10.0)
        print(
            f"resync flood on {said['strikes']} strikes: teacher ping max "
            f"{max(trips) * 1e3:.1f} ms over {len(trips)} round trips (before the flood: "
            f"{max(quiet) * 1e3:.1f} ms)"
        )
    finally:
        for p in everyone:
            p.close()


def test_a_recreated_room_refuses_the_old_invites(site: Site) -> None:
    editor = bearer(site.token("editor"))
    with httpx.Client(base_url=site.base_url, timeout=60.0) as http:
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
        host = site.base_url.removeprefix("http://")
        stale = Peer(f"ws://{host}/ws/lesson-2?token={old['listener']}", site.origin)
        assert stale.wait_closed(10.0) == 4401
        assert http.delete("/api/rooms/lesson-2", headers=bearer(new["editor"])).status_code == 204


def test_no_revocation_across_rooms(site: Site) -> None:
    with httpx.Client(base_url=site.base_url, timeout=60.0) as http:
        made = http.post(
            "/api/rooms",
            json={"id": "lesson-3", "profile": "canberra"},
            headers=bearer(site.token("editor")),
        )
        assert made.status_code == 201, made.text
        other_editor = bearer(token_of(made.json()["invites"]["editor"]))
        victim = site.token("listener")  # main's (its id is in its payload, unencrypted)
        victim_id = Authority(SECRET, 60).claims(victim).token_id
        r = http.post(
            "/api/rooms/lesson-3/invites/revoke", json={"id": victim_id}, headers=other_editor
        )
        assert r.status_code == 200, r.text
        assert http.get("/api/rooms/main", headers=bearer(victim)).status_code == 200
        listener = site.peer("listener", token=victim)
        try:
            listener.round_trip()
        finally:
            listener.close()
        assert http.delete("/api/rooms/lesson-3", headers=other_editor).status_code == 204
