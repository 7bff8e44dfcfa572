"""``/api/rooms/{room}/performances`` against the whole app served in this process with the
default room's real engine child (``tests/server/inprocess.py``): a MIDI file played to a
listener (every note a strike, in order, each at its scheduled engine time plus the model's own
press-to-strike time, within a tick), the teacher's reference notes, stop (strikes stop,
every baton let go), 409, every refusal, transpose and fold, and the Westminster quarters'
notes outside Canberra. Waits are on messages, never sleeps."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import mido
import pytest

import profiles
from server.link.protocol import decode_state
from server.music.score import Clavier, MidiMapping, notes_of, place, read_midi, strokes

from .inprocess import Site, serve, serve_with_engine
from .pieces import WESTMINSTER, midi_bytes, press_to_strike_s
from .serving import SECRET
from .wsclient import Peer

TICK_S = 1e-3


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    with serve_with_engine(tmp_path_factory.mktemp("performances"), secret=SECRET) as s:
        yield s


def url(site: Site, room: str = "main") -> str:
    return f"{site.base_url}/api/rooms/{room}/performances"


def headers(site: Site, role: str = "performer", kind: str = "audio/midi") -> dict[str, str]:
    return {
        "Authorization": f"Bearer {site.token(role)}",
        "Origin": site.origin,
        "Content-Type": kind,
    }


def post(site: Site, body: bytes, role: str = "performer", **params: Any) -> httpx.Response:
    return httpx.post(
        url(site), content=body, headers=headers(site, role), params=params, timeout=30
    )


def stop(site: Site, role: str = "performer") -> httpx.Response:
    return httpx.delete(url(site), headers=headers(site, role), timeout=30)


def ended(peer: Peer, perf_id: str) -> dict[str, Any]:
    return peer.wait_for(
        "performance", lambda m: m["id"] == perf_id and m["state"] != "playing", timeout_s=60
    )


def still(peer: Peer) -> None:
    """Until the room's engine has rested through most of a health period: every bell asleep,
    nothing pressed."""

    def rested() -> bool:
        ticks = [h["loop"]["rested_ticks"] for h in peer.of("health")]
        return any(b - a >= 400 for a, b in zip(ticks, ticks[1:], strict=False))

    assert peer.wait(rested, 30.0)


@pytest.mark.parametrize("on_time", [True, False])
def test_a_file_is_played_to_a_listener_note_for_note_on_time(
    site: Site, canberra: profiles.Instrument, on_time: bool
) -> None:
    """Every note a strike, in order. On time (the default), each stroke starts ahead of its
    note by the model's press-to-strike time, so the bells sound on the notes (all later by
    the longest such lead); with ``on_time=false`` each stroke starts at its note and sounds
    that long after it."""
    bells = [28, 55, 4, 40, 12, 50]  # each from rest
    keys = {k["bell"]: k["key_midi"] for k in profiles.keyboard(canberra)}
    velocities = [1, 127, 64, 90, 30, 110]
    body = midi_bytes([keys[b] for b in bells], 0.3, velocities, first_s=0.1)
    listener, teacher = site.peer("listener"), site.peer("teacher")
    try:
        listener.wait_for("welcome")
        teacher.wait_for("welcome")
        expected = strokes(
            place(notes_of(read_midi(body)), Clavier.of(canberra)),
            {b["bell"]: b["hold_force_n"] for b in teacher.of("welcome")[0]["instrument"]["bells"]},
            MidiMapping(),
        )
        # (the model's times first: on a busy machine they take longer than the piece)
        model = [press_to_strike_s(canberra, s.bell, s.peak_n, s.press_s) for s in expected]
        still(teacher)  # (the other case's bells at rest again: each stroke from rest)
        r = post(site, body, on_time=str(on_time).lower())
        assert r.status_code == 201, r.text
        status = httpx.get(url(site), headers=headers(site, "listener")).json()
        answer = r.json()
        assert answer["notes"] == 6 and answer["file_notes"] == 6
        assert answer["bells"] == sorted(bells)
        assert answer["outside"] == {"count": 0, "dropped": [], "folded": []}
        assert (answer["transpose"], answer["fold"], answer["by"]) == (0, False, "performer")
        assert answer["on_time"] is on_time
        shift = max(model) if on_time else 0.0
        notes = [shift + 0.1 + 0.3 * i for i in range(6)]
        if on_time:
            assert answer["duration_s"] >= notes[-1]
        else:
            assert answer["duration_s"] == pytest.approx(0.1 + 5 * 0.3 + 0.2)
        start = answer["start_t"]
        # the teacher is given the reference notes (when each is to sound), on engine time
        shown = teacher.wait_for("performance", lambda m: m["state"] == "playing")
        assert shown["id"] == answer["id"] and shown["start_t"] == start
        assert [n["bell"] for n in shown["notes"]] == bells
        assert [n["t"] for n in shown["notes"]] == pytest.approx(
            [start + t for t in notes], abs=2 * TICK_S
        )
        if status is not None:  # (None: a machine so busy that the piece had already ended,
            # which its own end message, below, says)
            assert status["id"] == answer["id"] and status["state"] == "playing"
            assert status["notes"] == 6 and -0.3 < status["position_s"] < 2.5
        done = ended(listener, answer["id"])
        assert (done["state"], done["played"], done["strokes"]) == ("finished", 6, 6)
        listener.round_trip()
        heard = [s for s in listener.of("strike") if s["t"] >= start]
        assert [s["bell"] for s in heard] == bells  # every note a strike, in order, no more
        for strike, note, lead in zip(heard, notes, model, strict=True):
            # on time: on its note; else its press time after it. To within two ticks: a
            # stroke due between two ticks begins at the next, its half sine sampled there
            due = start + note + (0.0 if on_time else lead)
            assert abs(strike["t"] - due) <= 2 * TICK_S, (strike["t"], due)
        assert httpx.get(url(site), headers=headers(site, "listener")).json() is None
    finally:
        listener.close()
        teacher.close()


def test_stop_ends_it_at_once_and_lets_go_of_every_baton(site: Site) -> None:
    long = midi_bytes([60 + (i * 5) % 40 for i in range(60)], 0.25)  # 15 s
    teacher = site.peer("teacher")
    try:
        teacher.wait_for("welcome")
        r = post(site, long)
        assert r.status_code == 201, r.text
        perf = r.json()["id"]
        teacher.wait_for("strike", lambda m: m["t"] > r.json()["start_t"] + 0.5)
        # a page that joins while it plays is given it, notes and all, after its welcome
        late = site.peer("listener")
        try:
            late.wait(lambda: len(late.messages) >= 2)
            assert [m["type"] for m in late.messages[:2]] == ["welcome", "performance"]
            joined = late.messages[1]
            assert (joined["id"], joined["state"], len(joined["notes"])) == (perf, "playing", 60)
        finally:
            late.close()
        # a second one while it plays: 409, naming the one that plays
        again = post(site, long, role="editor")
        assert again.status_code == 409
        assert f"performance {perf} is playing" in again.json()["detail"]
        s = stop(site, "editor")
        assert s.status_code == 200, s.text
        stopped = s.json()
        assert (stopped["id"], stopped["state"], stopped["stopped_by"]) == (
            perf,
            "stopped",
            "editor",
        )
        assert 2 <= stopped["played"] < 60 and stopped["position_s"] > 0.5
        told = ended(teacher, perf)
        assert (told["state"], told["stopped_by"]) == ("stopped", "editor")
        t_stop = stopped["t"]
        # the state stream a second on: no force on any baton, nothing struck since
        n = len(teacher.frames)
        assert teacher.wait(
            lambda: any(decode_state(f).time_s > t_stop + 1.0 for f in teacher.frames[n:]),
            timeout_s=10,
        )
        later = [decode_state(f) for f in teacher.frames if decode_state(f).time_s > t_stop + 0.05]
        assert later and all(not f.force_n.any() for f in later)
        assert not [s for s in teacher.of("strike") if s["t"] > t_stop + 0.1]
        assert httpx.get(url(site), headers=headers(site, "teacher")).json() is None
        gone = stop(site)
        assert (
            gone.status_code == 404 and gone.json()["detail"] == "nothing is playing in room 'main'"
        )
    finally:
        teacher.close()


def test_the_westminster_quarters_on_canberra_transpose_and_fold(site: Site) -> None:
    body = midi_bytes(WESTMINSTER, 0.3)
    listener = site.peer("listener")
    try:
        listener.wait_for("welcome")
        r = post(site, body)
        assert r.status_code == 201, r.text
        a = r.json()
        assert (a["notes"], a["file_notes"], a["bells"]) == (8, 16, [1, 2])
        assert a["outside"] == {
            "count": 8,
            "dropped": [
                {"key": 48, "name": "C3", "notes": 3},
                {"key": 53, "name": "F3", "notes": 5},
            ],
            "folded": [],
        }
        ended(listener, a["id"])
        listener.round_trip()
        heard = [s["bell"] for s in listener.of("strike") if s["t"] >= a["start_t"]]
        assert heard == [{55: 1, 57: 2}[k] for k in WESTMINSTER if k >= 55]
        folded = post(site, body, fold="true")
        assert folded.status_code == 201, folded.text
        f = folded.json()
        assert (f["notes"], f["fold"], f["outside"]["count"]) == (16, True, 8)
        assert f["outside"]["folded"] == [
            {"key": 48, "name": "C3", "to": 60, "to_name": "C4", "notes": 3},
            {"key": 53, "name": "F3", "to": 65, "to_name": "F4", "notes": 5},
        ]
        assert f["bells"] == [1, 2, 5, 10] and f["outside"]["dropped"] == []
        assert stop(site).status_code == 200
        up = post(site, body, transpose=12)
        assert up.status_code == 201, up.text
        u = up.json()
        assert (u["notes"], u["transpose"], u["outside"]["count"]) == (16, 12, 0)
        assert u["bells"] == [5, 10, 12, 14]  # C4 F4 G4 A4
        assert stop(site).status_code == 200
    finally:
        listener.close()


def _no_notes() -> bytes:
    mid = mido.MidiFile()
    track = mido.MidiTrack()
    mid.tracks.append(track)
    track.append(mido.MetaMessage("track_name", name="silence", time=0))
    track.append(mido.Message("program_change", program=14, time=10))
    track.append(mido.Message("note_on", note=60, velocity=0, time=10))  # an off, not a note
    buf = io.BytesIO()
    mid.save(file=buf)
    return buf.getvalue()


def test_refusals_name_what_is_wrong(site: Site) -> None:
    one = midi_bytes([60], 0.1)
    cases = [
        (
            post(site, b"MThd not really", role="performer"),
            400,
            "the MIDI file: not a readable MIDI file: ",
        ),
        (post(site, _no_notes()), 422, "the MIDI file has no notes"),
        (post(site, b"\0" * (1024 * 1024 + 1)), 413, "the body is over 1048576 bytes"),
        (
            post(site, midi_bytes([60, 62], 1900.0)),
            413,
            "the MIDI file lasts 1900 s, over 1800 s (30 minutes)",
        ),
        (post(site, midi_bytes([60] * 4001, 0.05)), 413, "the MIDI file has 4001 notes, over 4000"),
        (
            post(site, midi_bytes([20, 21], 0.1)),
            422,
            "none of the file's 2 notes is on canberra's clavier (G3–D8)",
        ),
        (
            post(site, one, role="listener"),
            403,
            "a listener may not do this (needs performer or editor)",
        ),
        (post(site, one, role="teacher"), 403, "a teacher may not do this"),
        (
            post(site, one, transpose=49),
            422,
            "query.transpose: Input should be less than or equal to 48",
        ),
        (post(site, one, fold="maybe"), 422, "query.fold"),
        (stop(site, "listener"), 403, "a listener may not do this"),
    ]
    for r, status, detail in cases:
        assert r.status_code == status, (status, r.text)
        assert detail in r.json()["detail"], (detail, r.text)
    r = httpx.post(url(site), content=b"{}", headers=headers(site, kind="application/json"))
    assert r.status_code == 415 and "a performance is a MIDI file" in r.json()["detail"]
    other = httpx.post(
        f"{site.base_url}/api/rooms/nowhere/performances",
        content=one,
        headers=headers(site),
    )
    assert other.status_code in (403, 404)  # a token of room main, for another room
    assert httpx.get(url(site), headers=headers(site, "listener")).json() is None  # none started


def test_without_its_engine_a_room_refuses_a_performance(tmp_path: Path) -> None:
    with serve(tmp_path) as s:  # no engine child: the room's engine never connects
        r = httpx.post(url(s), content=midi_bytes([60], 0.1), headers=headers(s))
        assert r.status_code == 503, r.text
        assert r.json()["detail"] == "room 'main': the engine is not connected (it is starting)"


def test_the_recording_keeps_its_strikes_and_its_notes(site: Site) -> None:
    teacher = headers(site, "teacher", kind="application/json")
    started = httpx.post(
        f"{site.base_url}/api/rooms/main/recording",
        json={"action": "start", "title": "quarters"},
        headers=teacher,
    )
    assert started.status_code == 200, started.text
    rec_id = started.json()["recording"]["id"]
    listener = site.peer("listener")
    try:
        listener.wait_for("welcome")
        r = post(site, midi_bytes([60, 64, 67], 0.3))
        assert r.status_code == 201, r.text
        ended(listener, r.json()["id"])
        listener.round_trip()
        heard = [s["seq"] for s in listener.of("strike") if s["t"] >= r.json()["start_t"]]
        ends = {e["seq"]: e for e in listener.of("strike_end") if e["seq"] in heard}
    finally:
        listener.close()
    stopped = httpx.post(
        f"{site.base_url}/api/rooms/main/recording", json={"action": "stop"}, headers=teacher
    )
    assert stopped.status_code == 200, stopped.text
    base = f"{site.base_url}/api/recordings/{rec_id}"
    strikes = httpx.get(f"{base}/strikes", headers=teacher).json()
    assert [s["seq"] for s in strikes][-3:] == heard
    assert [s["bell"] for s in strikes][-3:] == [5, 9, 12]  # C4 E4 G4
    # recorded at the impact, made whole by the end that followed each (what the exports use)
    assert sorted(ends) == heard
    for s in strikes[-3:]:
        assert s["contact_s"] == ends[s["seq"]]["contact_s"] > 0.0
        assert s["resting"] == ends[s["seq"]]["resting"]
    kept = [
        i for i in httpx.get(f"{base}/inputs", headers=teacher).json() if i["kind"] == "performance"
    ]
    assert [i["msg"]["state"] for i in kept] == ["playing", "finished"]
    assert [n["bell"] for n in kept[0]["msg"]["notes"]] == [5, 9, 12]
    assert kept[0]["t"] == pytest.approx(kept[0]["msg"]["t"])
