"""The rooms of ``carillon serve`` over real WebSockets, against the whole app served in this
process with the default room's real engine child (``tests/server/inprocess.py``): a performer
heard and seen, role refusals, the late joiner's welcome, clock sync and resync, refused
connections, bad and fuzzed messages, flooding, metronome cues, a second room with its own
engine, a simulated haptic device joining the engine. At the end the server has logged no
error and no traceback, and its engine never exited. What only a process shows (its invites
and ``ready``, its server's options, signals, SIGKILL) is in ``test_serve.py``."""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.app.auth import Authority

from .inprocess import Site, serve, serve_with_engine
from .serving import SECRET, play
from .wsclient import Peer


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    """The app as ``carillon serve --no-realtime --no-viser`` runs it: the default room's
    engine child (ready before the first test), this suite's secret."""
    with serve_with_engine(tmp_path_factory.mktemp("rooms"), secret=SECRET) as s:
        yield s


def names(needle: str, message: dict[str, Any]) -> bool:
    return needle in message["message"]


def test_performer_plays_listener_hears_teacher_sees(site: Site) -> None:
    listener, teacher, performer = (site.peer(r) for r in ("listener", "teacher", "performer"))
    try:
        for p in (listener, teacher, performer):
            assert p.wait_for("welcome")["role"] in ("listener", "teacher", "performer")
        play(performer, 4)
        heard = listener.wait_for("strike", lambda m: m["bell"] == 4)
        seen = teacher.wait_for("strike", lambda m: m["seq"] == heard["seq"])
        assert seen == heard and heard["velocity_m_s"] > 0.3 and heard["source"] == "engine"
        assert teacher.wait(lambda: len(teacher.frames) >= 3)
        assert performer.wait(lambda: len(performer.frames) >= 3)
        assert listener.frames == []  # listeners get strikes, not the state stream
        room = httpx.get(
            f"{site.base_url}/api/rooms/main",
            headers={"Authorization": f"Bearer {site.token('listener')}"},
        ).json()
        assert room["events_sent_shared"] >= 2  # the strike, framed once, to two idle clients
        # a cue from the teacher: the engine renders it and the performer is told
        teacher.send({"type": "cue", "kind": "tick"})
        rendered = performer.wait_for("cue", lambda m: not m.get("announce"))
        assert rendered["t"] > 0
        assert performer.wait_for("cue", lambda m: bool(m.get("announce")))["by"] == "teacher"
    finally:
        for p in (listener, teacher, performer):
            p.close()


def test_a_role_may_not_send_what_it_may_not(site: Site) -> None:
    listener, teacher = site.peer("listener"), site.peer("teacher")
    try:
        before = listener.wait_for("welcome")["last_seq"]
        listener.send({"type": "force", "bell": 4, "action": "press", "force_n": 200.0})
        err = listener.wait_for("error")
        assert "a listener may not send 'force'" in err["message"]
        assert err["in_reply_to"] == "force"
        teacher.send({"type": "stroke", "bell": 4, "peak_n": 45.0, "press_s": 0.1})
        assert "a teacher may not send 'stroke'" in teacher.wait_for("error")["message"]
        listener.round_trip()
        # nothing was played: a ping through the room shows the same strike count
        assert not listener.wait(lambda: bool(listener.of("strike")), timeout_s=1.0)
        r = httpx.get(
            f"{site.base_url}/api/rooms/main",
            headers={"Authorization": f"Bearer {site.token('listener')}"},
        )
        assert r.json()["strikes"] == before
    finally:
        listener.close()
        teacher.close()


def test_late_joiner_gets_welcome_then_the_state(site: Site) -> None:
    first = site.peer("teacher")
    try:
        assert first.wait(lambda: len(first.frames) >= 1)
        late = site.peer("editor")
        assert late.wait(lambda: bool(late.messages) and bool(late.frames))
        welcome = late.messages[0]
        assert welcome["type"] == "welcome"
        holds = {b["bell"]: b["hold_force_n"] for b in welcome["instrument"]["bells"]}
        # the force to hold each baton at full stroke: tens of N at the bass, a few at the top
        assert 40.0 < holds[1] < 150.0 and 0.5 < holds[55] < 5.0
        # the forward-sprung bells (1-27) all above the top; the spring-less 28-34 hold below
        # the return-sprung top bells, whose springs resist at full stroke (issue 14's laws)
        assert all(holds[b] > holds[55] for b in range(1, 28))
        late.close()
    finally:
        first.close()


def test_clock_sync_and_resync(site: Site) -> None:
    p = site.peer("performer")
    try:
        p.wait_for("welcome")
        a = p.round_trip()
        play(p, 10)
        struck = p.wait_for("strike", lambda m: m["bell"] == 10)
        b = p.round_trip()
        assert a["engine_t"] is not None and b["engine_t"] > a["engine_t"]
        assert b["server_t"] > a["server_t"]
        # the strike's engine time lies between the two pongs' engine times
        assert a["engine_t"] - 0.05 < struck["t"] < b["engine_t"] + 0.05
        # sent at its impact, the contact to come; its end follows, and a resync has it whole
        assert struck["contact_s"] is None and struck["resting"] is None
        end = p.wait_for("strike_end", lambda m: m["seq"] == struck["seq"])
        assert end["bell"] == 10 and end["engine_seq"] == struck["engine_seq"]
        assert 0.0 < end["contact_s"] <= 0.02 and end["t"] == struck["t"] + end["contact_s"]
        p.send({"type": "resync", "from_seq": struck["seq"]})
        again = p.wait_for("strikes")
        assert again["strikes"][0] == {
            **struck,
            "contact_s": end["contact_s"],
            "resting": end["resting"],
        }
    finally:
        p.close()


@pytest.mark.parametrize("case", ["none", "forged", "expired", "other_room", "origin", "no_room"])
def test_refused_connections(site: Site, case: str) -> None:
    auth = Authority(SECRET, 60)
    origin = site.origin
    listener = site.token("listener")
    url = site.ws_url(listener)
    base = url.split("?")[0]
    if case == "none":
        url, code = base, 4401
    elif case == "forged":
        forged = Authority("another-secret", 60).issue("listener", "main")
        url, code = f"{base}?token={forged}", 4401
    elif case == "expired":
        url, code = f"{base}?token={auth.issue('performer', 'main', ttl_s=-1)}", 4401
    elif case == "other_room":
        url, code = f"{base}?token={auth.issue('performer', 'elsewhere')}", 4403
    elif case == "origin":
        origin, code = "http://evil.example", 4403
    else:
        url = url.replace("/ws/main?", "/ws/nowhere?").replace(
            listener, auth.issue("listener", "nowhere")
        )
        code = 4404
    p = Peer(url, origin)
    assert p.wait_closed() == code
    assert p.close_reason
    assert p.messages == []


def test_bad_messages_get_errors_and_the_connection_lives(site: Site) -> None:
    p = site.peer("performer")
    try:
        p.wait_for("welcome")
        cases = {
            "{not json": "not JSON",
            json.dumps({"type": "ping", "id": 1, "client_t": 0, "pad": "x" * 70_000}): "exceeds",
            json.dumps(
                {"type": "force", "bell": 99, "action": "press", "force_n": 10}
            ): "there is no bell 99",
            json.dumps({"type": "note", "key": 1, "velocity": 64}): "not on the clavier",
            json.dumps({"type": "warp"}): "unknown message type",
        }
        for text, needle in cases.items():
            p.send(text)
            said = p.wait_for("error", functools.partial(names, needle))["message"]
            assert needle in said
        p.ws.send(b"\x00\x01")
        p.wait_for("error", lambda m: "binary" in m["message"])
        p.round_trip()
    finally:
        p.close()


def test_flooding_is_limited_then_cut_off_and_others_play_on(site: Site) -> None:
    flood, other = site.peer("listener"), site.peer("listener")
    try:
        flood.wait_for("welcome")
        other.wait_for("welcome")
        ping = json.dumps({"type": "ping", "id": 1, "client_t": 0.0})
        for _ in range(3000):
            if flood.closed.is_set():
                break
            try:
                flood.ws.send(ping)
            except Exception:
                break
        assert flood.wait_closed(20.0) == 4429
        assert any("rate limit" in m["message"] for m in flood.of("error"))
        other.round_trip()
    finally:
        flood.close()
        other.close()


messages = st.one_of(
    st.fixed_dictionaries(
        {
            "type": st.sampled_from(
                ["force", "stroke", "note", "cue", "ping", "resync", "subscribe", "recording", "??"]
            )
        },
        optional={
            "bell": st.integers(-5, 200),
            "action": st.text(max_size=8),
            "force_n": st.floats(allow_nan=False),
            "peak_n": st.floats(-10, 1e4, allow_nan=False),
            "press_s": st.floats(-1, 5, allow_nan=False),
            "key": st.integers(-1, 300),
            "velocity": st.integers(-1, 300),
            "kind": st.text(max_size=9),
            "id": st.integers(-1, 2**60),
            "client_t": st.floats(allow_nan=False, allow_infinity=False),
            "state": st.booleans(),
            "from_seq": st.integers(-3, 10**6),
        },
    ).map(json.dumps),
    st.text(max_size=200),
    st.binary(max_size=100),
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    role=st.sampled_from(["performer", "teacher", "listener", "editor"]),
    batch=st.lists(messages, min_size=1, max_size=12),
)
def test_fuzzed_input_never_breaks_the_server(
    site: Site, role: str, batch: list[str | bytes]
) -> None:
    p = site.peer(role)
    try:
        p.wait_for("welcome")
        for m in batch:
            p.ws.send(m)
        p.round_trip()  # still answering, in order
        assert not p.closed.is_set()
    finally:
        p.close()
    assert site.alive()


def test_metronome_cues_are_rendered_on_every_beat(site: Site) -> None:
    teacher, performer = site.peer("teacher"), site.peer("performer")
    try:
        performer.wait_for("welcome")
        teacher.send({"type": "cue", "kind": "metronome", "bpm": 240})
        assert performer.wait(
            lambda: len([m for m in performer.of("cue") if not m.get("announce")]) >= 4
        )
        teacher.send({"type": "cue", "kind": "stop"})
        teacher.round_trip()
        beats = [m["t"] for m in performer.of("cue") if not m.get("announce")][:4]
        gaps = [b - a for a, b in zip(beats, beats[1:], strict=False)]
        assert gaps == pytest.approx([0.25] * 3, abs=0.002)  # engine time: 60/240 s
    finally:
        teacher.close()
        performer.close()


def test_a_second_room_has_its_own_engine_and_clients(site: Site) -> None:
    auth = {"Authorization": f"Bearer {site.token('performer')}"}
    r = httpx.post(
        f"{site.base_url}/api/rooms",
        json={"id": "lesson", "profile": "loughborough"},
        headers=auth,
        timeout=60,
    )
    assert r.status_code == 201, r.text
    room = r.json()
    assert set(room["invites"]) == {"performer", "teacher", "listener"}  # no editor for them
    lesson_listener = Peer(
        room["invites"]["listener"]
        .replace("http://", "ws://")
        .replace("/listen/lesson?", "/ws/lesson?"),
        site.origin,
    )
    lesson_player = Peer(
        room["invites"]["performer"]
        .replace("http://", "ws://")
        .replace("/play/lesson?", "/ws/lesson?"),
        site.origin,
    )
    main_listener = site.peer("listener")
    try:
        welcome = lesson_player.wait_for("welcome")
        assert welcome["instrument"]["id"] == "loughborough"
        assert welcome["engine"]["pid"] != main_listener.wait_for("welcome")["engine"]["pid"]
        if not welcome["engine"]["connected"]:
            lesson_player.wait_for("engine", lambda m: m["connected"], timeout_s=60)
        play(lesson_player, 20)
        heard = lesson_listener.wait_for("strike")
        assert heard["room"] == "lesson" and heard["bell"] == 20
        main_listener.round_trip()
        assert all(m["room"] == "main" for m in main_listener.of("strike"))
        # a token of the lesson cannot reach main, nor main's the lesson
        other = site.peer("listener", "lesson", token=site.token("listener"))
        assert other.wait_closed() == 4403
        lesson_token = room["invites"]["performer"].split("token=")[1]
        r = httpx.delete(
            f"{site.base_url}/api/rooms/lesson",
            headers={"Authorization": f"Bearer {lesson_token}"},
        )
        assert r.status_code == 204
        assert lesson_player.wait_closed(20.0) is not None
        # the closed room's invites open nothing: not its stream, not the routes naming no room
        r = httpx.get(
            f"{site.base_url}/api/profiles", headers={"Authorization": f"Bearer {lesson_token}"}
        )
        assert r.status_code == 401 and "room 'lesson', which is closed" in r.json()["detail"]
        gone = Peer(
            room["invites"]["listener"]
            .replace("http://", "ws://")
            .replace("/listen/lesson?", "/ws/lesson?"),
            site.origin,
        )
        try:
            assert gone.wait_closed() is not None
        finally:
            gone.close()
    finally:
        for p in (lesson_listener, lesson_player, main_listener):
            p.close()


def test_a_simulated_haptic_device_joins_the_engine(tmp_path: Path) -> None:
    """A site of its own, its default room's engine driving the device (``carillon serve
    --device sim://serve-test``)."""
    with serve(tmp_path, secret=SECRET, spawn_engines=True, device="sim://serve-test") as s:
        p = s.peer("performer")
        try:
            # connected, heard and without a safety fault (a late tick, TIMER, may show now
            # and then). Until the host's first commands, or when a busy machine leaves its
            # threads unscheduled, the device's watchdog trips for a moment (COMMUNICATION,
            # then re-armed): the health after that
            health = p.wait_for(
                "health",
                lambda m: bool(
                    m["device"]
                    and m["device"]["connected"]
                    and not m["device"]["stale"]
                    and set(m["device"]["faults"]) <= {"TIMER"}
                ),
                30.0,
            )
            assert health["device"]["url"] == "sim://serve-test"
            assert health["device"]["states"] > 0 and health["device"]["handshakes"] >= 1
        finally:
            p.close()
        assert not s.complaints(), s.complaints()
