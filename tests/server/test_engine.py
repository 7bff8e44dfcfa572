"""The engine in real time, without a device: commands, MIDI, scripted performances, the link."""

from __future__ import annotations

import functools
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mido
import numpy as np
import pytest

import profiles
from dynamics import layout as L
from server.app.link_server import ThreadedLinkServer
from server.engine.core import Engine, EngineConfig, make_hello
from server.engine.inputs import Performance, ScriptedStroke, load_performance
from server.engine.link_client import LinkClient
from server.engine.midi_input import MidiFilePlayer, note_ons
from server.link.protocol import Message, Strike, StrikeEnd, decode_state

TOKEN = "test-token"


def acked(client: LinkClient) -> bool:
    return client.unacked == 0


class Running:
    """An engine on a thread, its strikes and events collected."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.strikes: list[Strike] = []
        self.events: list[Message] = []
        self.changed = threading.Condition()
        engine.strike_listeners.append(self._strike)
        engine.event_listeners.append(self._event)
        self.thread = threading.Thread(target=engine.run, daemon=True)

    def _strike(self, msg: Strike) -> None:
        with self.changed:
            self.strikes.append(msg)
            self.changed.notify_all()

    def _event(self, msg: Message) -> None:
        with self.changed:
            self.events.append(msg)
            self.changed.notify_all()

    def wait_for(self, predicate: Any, timeout_s: float = 10.0) -> bool:
        with self.changed:
            return bool(self.changed.wait_for(predicate, timeout_s))


@pytest.fixture
def running(canberra: profiles.Instrument) -> Iterator[Running]:
    r = Running(Engine(canberra, EngineConfig(realtime=False)))
    r.thread.start()
    yield r
    r.engine.stop()
    r.thread.join(5.0)
    assert not r.thread.is_alive()


def test_strokes_and_forces_sound_their_bells(running: Running) -> None:
    e = running.engine
    e.submit({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})
    assert running.wait_for(lambda: any(s["bell"] == 28 for s in running.strikes))
    e.submit({"type": "force", "bell": 10, "action": "press", "force_n": 60.0})
    assert running.wait_for(lambda: any(s["bell"] == 10 for s in running.strikes))
    e.submit({"type": "force", "bell": 10, "action": "release"})
    strikes = list(running.strikes)
    assert [s["seq"] for s in strikes] == list(range(1, len(strikes) + 1))
    first = strikes[0]
    assert first["velocity_m_s"] > 0 and first["contact_s"] > 0 and not first["resting"]


def test_bad_commands_get_an_error_and_change_nothing(running: Running) -> None:
    e = running.engine
    bad: list[dict[str, Any]] = [
        {"type": "stroke", "bell": 99, "peak_n": 10, "press_s": 0.1},
        {"type": "stroke", "bell": 4, "peak_n": float("nan"), "press_s": 0.1},
        {"type": "force", "bell": 4, "action": "shove", "force_n": 10},
        {"type": "force", "bell": 4, "action": "press", "force_n": 1e6},
        {"type": "cue", "kind": "metronome", "bpm": 5000},
        {"type": "profile", "profile": {"id": "broken"}},
        {"type": "nonsense"},
    ]
    for msg in bad:
        e.submit(msg)
    assert running.wait_for(lambda: sum(ev["type"] == "error" for ev in running.events) == len(bad))
    errors = [ev["message"] for ev in running.events if ev["type"] == "error"]
    assert "no bell 99" in errors[0]
    assert "peak_n" in errors[1] and "action" in errors[2] and "force_n" in errors[3]
    assert "bpm" in errors[4] and "Field required" in errors[5] and "nonsense" in errors[6]
    # still playing
    e.submit({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})
    assert running.wait_for(lambda: any(s["bell"] == 28 for s in running.strikes))
    assert not running.strikes[:-1] or all(s["bell"] == 28 for s in running.strikes)


def test_a_profile_change_applies_without_a_restart(
    running: Running, canberra: profiles.Instrument
) -> None:
    doc = json.loads(profiles.dump_json(canberra))
    for bell in doc["bells"]:  # each bell's own breakaway (a law of its weight, issue 14)
        bell.setdefault("friction", {})["breakaway_n"] = 0.5
    running.engine.submit({"type": "profile", "profile": doc})
    assert running.wait_for(lambda: any(ev["type"] == "profile_applied" for ev in running.events))
    assert running.engine.action.params[:, 0].tolist() != canberra.params()[:, 0].tolist()


def _midi_file(path: Path, keys: list[int], velocities: list[int], gap_s: float) -> None:
    mid = mido.MidiFile()
    track = mido.MidiTrack()
    mid.tracks.append(track)
    track.append(mido.MetaMessage("set_tempo", tempo=500_000))  # 0.5 s a beat
    ticks = int(mid.ticks_per_beat * gap_s / 0.5)
    for key, v in zip(keys, velocities, strict=True):
        track.append(mido.Message("note_on", note=key, velocity=v, time=ticks // 2))
        track.append(mido.Message("note_off", note=key, velocity=0, time=ticks - ticks // 2))
    mid.save(path)


def test_a_midi_file_gives_one_strike_per_note_on_in_order(
    running: Running, canberra: profiles.Instrument, tmp_path: Path
) -> None:
    keys = profiles.keyboard(canberra)
    rng = np.random.default_rng(4)
    chosen = [keys[i] for i in (0, 54, 3, 27, 40, 12, 33, 1, 20, 50, 8, 30)]
    velocities = [127, 1, *rng.integers(1, 128, len(chosen) - 2).tolist()]
    path = tmp_path / "piece.mid"
    _midi_file(path, [k["key_midi"] for k in chosen], velocities, gap_s=0.35)
    assert [n[1] for n in note_ons(path)] == [k["key_midi"] for k in chosen]
    # the loop running (its first health): notes queued before its warm-up would all be taken
    # by its first tick, and the light bells' quicker strokes sound first
    assert running.wait_for(lambda: any(e["type"] == "health" for e in running.events))
    player = MidiFilePlayer(path, running.engine).start()
    assert player.done.wait(10.0)
    expected = [k["bell"] for k in chosen]
    assert running.wait_for(lambda: len(running.strikes) >= len(expected), 5.0)
    # and no stray second strike after the last one has had time to come
    running.wait_for(lambda: len(running.strikes) > len(expected), 0.6)
    assert [s["bell"] for s in running.strikes] == expected


def test_a_scripted_performance_plays(canberra: profiles.Instrument, tmp_path: Path) -> None:
    path = tmp_path / "perf.json"
    path.write_text(
        json.dumps(
            {
                "strokes": [
                    {"t": 0.05, "bell": 28, "peak_n": 12, "press_s": 0.1},
                    {"t": 0.30, "bell": 55, "peak_n": 8, "press_s": 0.08},
                    {"t": 0.50, "bell": 4, "peak_n": 110, "press_s": 0.25},
                ]
            }
        )
    )
    engine = Engine(canberra, EngineConfig(realtime=False))
    engine.performance = Performance(load_performance(path), engine.column)
    r = Running(engine)
    r.thread.start()
    try:
        assert r.wait_for(lambda: {28, 55, 4} <= {s["bell"] for s in r.strikes})
    finally:
        engine.stop()
        r.thread.join(5.0)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"strokes": [{"t": 0.1, "bell": 4}]}))
    with pytest.raises(ValueError, match="stroke 0"):
        load_performance(bad)
    with pytest.raises(ValueError, match="lacks"):
        Performance([ScriptedStroke(0.1, 99, 10.0, 0.1)], engine.column)


@pytest.fixture
def linked(
    canberra: profiles.Instrument,
) -> Iterator[tuple[Running, ThreadedLinkServer, LinkClient]]:
    server = ThreadedLinkServer(TOKEN).start()
    engine = Engine(canberra, EngineConfig(realtime=False))
    client = LinkClient(server.url, make_hello(engine, TOKEN, "test-engine"), engine.submit)
    engine.link = client
    r = Running(engine)
    client.start()
    r.thread.start()
    yield r, server, client
    engine.stop()
    r.thread.join(5.0)
    client.stop()
    server.stop()


def test_strikes_states_and_commands_cross_the_link(
    linked: tuple[Running, ThreadedLinkServer, LinkClient],
) -> None:
    r, server, client = linked
    assert client.connected.wait(5.0)
    assert server.send({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})
    assert server.wait_for(lambda: len(server.strikes) >= 1, 5.0)
    msg, _t = server.strikes[0]
    assert msg["bell"] == 28 and msg["seq"] == 1
    assert server.wait_for(lambda: server.latest_state is not None, 5.0)
    state = server.latest_state
    assert state is not None and state.baton_rad.size == 55
    assert server.wait_for(lambda: any(m["type"] == "health" for m, _ in server.messages), 5.0)
    health = next(m for m, _ in server.messages if m["type"] == "health")
    assert set(health["loop"]["lateness_us"]) == {"p50", "p99", "p999", "max"}
    assert server.send({"type": "ping", "id": 7})
    assert server.wait_for(
        lambda: any(m["type"] == "pong" and m["id"] == 7 for m, _ in server.messages), 5.0
    )
    assert server.wait_for(lambda: client.unacked == 0, 5.0) or client.unacked == 0


def test_a_dropped_link_loses_no_strike(
    linked: tuple[Running, ThreadedLinkServer, LinkClient],
) -> None:
    r, server, client = linked
    assert client.connected.wait(5.0)
    for k in range(6):
        if k == 2:
            server.drop_engine()  # mid-performance
        r.engine.submit({"type": "stroke", "bell": 28 + k, "peak_n": 14.0, "press_s": 0.1})
        assert r.wait_for(lambda k=k: len(r.strikes) > k, 5.0)
    assert server.wait_for(lambda: server.link.counters.strikes >= len(r.strikes), 10.0)
    seqs = [m["seq"] for m, _ in server.strikes]
    assert seqs == list(range(1, len(r.strikes) + 1))
    assert server.link.counters.gaps == 0
    assert server.link.counters.connections >= 2


def test_a_restarted_engine_is_heard_from_its_first_strike(canberra: profiles.Instrument) -> None:
    """A new engine run numbers its strikes from 1 again: none of them may be taken for a
    resend of the old run's (they were dropped as duplicates up to the old run's count)."""
    with ThreadedLinkServer(TOKEN) as server:
        for run, bells in (("engine-1", (28, 29, 30)), ("engine-2", (31,))):
            engine = Engine(canberra, EngineConfig(realtime=False))
            client = LinkClient(server.url, make_hello(engine, TOKEN, run), engine.submit)
            engine.link = client
            r = Running(engine)
            client.start()
            r.thread.start()
            try:
                assert client.connected.wait(5.0)
                for k, bell in enumerate(bells):
                    engine.submit({"type": "stroke", "bell": bell, "peak_n": 14.0, "press_s": 0.1})
                    assert r.wait_for(lambda k=k, r=r: len(r.strikes) > k, 5.0)
                assert server.wait_for(functools.partial(acked, client), 5.0)
            finally:
                engine.stop()
                r.thread.join(5.0)
                client.stop()
        assert [m["bell"] for m, _ in server.strikes] == [28, 29, 30, 31]
        assert server.link.counters.duplicates == 0 and server.link.counters.runs == 2


def test_the_room_reports_the_scheduler_the_loop_got(
    canberra: profiles.Instrument, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The engine dials the server (its hello) before its loop asks for SCHED_FIFO: the hello
    says nothing of it, and once the loop has it, ``welcome.engine.sched`` says what
    ``health.loop.sched`` says. (SCHED_FIFO granted is stood in for: no real-time thread.)"""
    from server.engine import rtloop
    from tests.server.inprocess import serve

    monkeypatch.setattr(rtloop, "request_fifo", lambda: "fifo")
    monkeypatch.setattr(rtloop, "drop_fifo", lambda: None)
    with serve(tmp_path) as site:
        room = site.room()
        url, token = site.call(lambda: (room.link.url, room.link.token))
        engine = Engine(canberra, EngineConfig(realtime=True))
        client = LinkClient(url, make_hello(engine, token, "engine-test"), engine.submit)
        engine.link = client
        thread = threading.Thread(target=engine.run, daemon=True)
        early = site.peer("teacher")
        late = None
        try:
            assert early.wait_for("welcome")["engine"]["connected"] is False
            client.start()
            hello = early.wait_for("engine", lambda m: m["connected"])
            assert hello["sched"] is None  # not "other": the loop has not asked yet
            thread.start()
            health = early.wait_for("health", lambda m: m["loop"]["sched"] is not None)
            assert health["loop"]["sched"] == "fifo"
            late = site.peer("teacher")
            assert late.wait_for("welcome")["engine"]["sched"] == "fifo"
            assert site.call(room.engine_status)["sched"] == "fifo"  # GET /api/rooms's
        finally:
            engine.stop()
            if thread.is_alive():
                thread.join(5.0)
            client.stop()
            early.close()
            if late is not None:
                late.close()


def test_a_wrong_token_is_refused(canberra: profiles.Instrument) -> None:
    with ThreadedLinkServer(TOKEN) as server:
        engine = Engine(canberra, EngineConfig(realtime=False))
        client = LinkClient(server.url, make_hello(engine, "forged", "x"), engine.submit)
        client.start()
        client._thread.join(5.0)
        assert client.refused == "bad token"
        assert server.link.counters.refused == 1 and server.link.counters.connections == 0
        client.stop()


def test_state_frames_round_trip() -> None:
    from server.link.protocol import LinkError, encode_state

    n = 5
    a = np.linspace(0, 0.2, n)
    frame = encode_state(3, 1.25, a, 2 * a, a / 10, a * 100, np.array([0, 1, 0, 2, 3]))
    back = decode_state(frame)
    assert back.seq == 3 and back.time_s == 1.25
    np.testing.assert_allclose(back.crank_rad, 2 * a, rtol=1e-6)
    assert back.flags.tolist() == [0, 1, 0, 2, 3]
    with pytest.raises(LinkError):
        decode_state(frame[:-1])
    with pytest.raises(LinkError):
        decode_state(b"XX" + frame[2:])


def test_the_engine_command_runs_and_reports(tmp_path: Path) -> None:
    import subprocess
    import sys

    perf = tmp_path / "perf.json"
    perf.write_text(json.dumps({"strokes": [{"t": 0.2, "bell": 28, "peak_n": 12, "press_s": 0.1}]}))
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "engine",
            "--profile",
            "canberra",
            "--seconds",
            "1",
            "--no-realtime",
            "--strikes",
            "--performance",
            str(perf),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[1] == "ready"
    strikes = [json.loads(x) for x in lines if x.startswith('{"type": "strike"')]
    assert [s["bell"] for s in strikes] == [28]
    summary = json.loads(lines[-1])
    assert summary["type"] == "summary" and summary["strikes"] == 1
    # a second of 1 ms periods: each one ticked or, on a busy machine, counted missed and
    # caught up (simulated time kept to the wall clock; how many are missed is the machine's
    # doing, `bench loop`'s figure: more than half with four test workers on two cores)
    assert summary["ticks"] + summary["missed_ticks"] >= 990 and summary["sched"] == "other"
    assert summary["ticks"] > 0
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "engine",
            "--device",
            "sim://x",
            "--device-bells",
            "1,99",
            "--seconds",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert bad.returncode == 2 and "no bell 99" in bad.stderr


def test_a_live_midi_port_that_is_not_there_is_a_clear_error(running: Running) -> None:
    from server.engine.midi_input import MidiPortInput

    with pytest.raises(ValueError, match="MIDI"):
        MidiPortInput("No Such Clavier", running.engine)


def test_a_held_midi_key_keeps_the_baton_down_until_note_off(canberra: profiles.Instrument) -> None:
    from server.engine.core import MidiMapping

    engine = Engine(canberra, EngineConfig(realtime=False), midi=MidiMapping(hold=True))
    r = Running(engine)
    r.thread.start()
    try:
        key = profiles.keyboard(canberra)[27]["key_midi"]  # bell 28
        col = canberra.bell_index(28)
        engine.note_on(key, 90)
        assert r.wait_for(lambda: len(r.strikes) == 1)
        stroke_m = canberra.bells[col].baton.full_stroke_rad * canberra.bells[col].baton.tip_arm_m
        tip = engine.action.params[L.P_BATON_TIP_ARM, col]
        # held down: the baton stays at full stroke; the clapper, rebounding off the bell onto
        # the held cable, may touch the bell again, but only softly
        held_from = engine.time_s
        assert r.wait_for(lambda: engine.time_s > held_from + 0.5, 5.0)  # (health wakes us)
        assert engine.action.state[L.S_BATON_ANGLE, col] * tip > 0.9 * stroke_m
        first, *rest = r.strikes
        assert all(s["velocity_m_s"] < 0.4 * first["velocity_m_s"] for s in rest)
        engine.note_off(key)
        assert r.wait_for(lambda: engine.action.state[L.S_BATON_ANGLE, col] * tip < 0.002, 3.0)
        assert {s["bell"] for s in r.strikes} == {28}
    finally:
        engine.stop()
        r.thread.join(5.0)


def _play(canberra: profiles.Instrument, start: Any, seconds: float = 3.0) -> Engine:
    """A fresh engine (not real time) ticked by hand: ``start(engine)``, then ``seconds``."""
    engine = Engine(canberra, EngineConfig(realtime=False))
    engine.warm_up()
    start(engine)
    for _ in range(round(seconds / engine.config.tick_s)):
        engine.tick()
    return engine


FOLLOWED_BELLS = (7, 9, 13, 15)  # where the bouncing action sent the clapper back (issue 14)


@pytest.mark.parametrize("factor", [1.5, 3.0, 6.0])
def test_every_stroke_sounds_its_bell_once(canberra: profiles.Instrument, factor: float) -> None:
    """After the strike the hand follows the baton up (a light damped finger, 0.25 s): the
    clapper's rebound, bounced off the détente stop, does not come back to the bell. Strokes
    of 0.1 and 0.2 s at ``factor`` × the bell's sounding threshold, and MIDI note-ons whose
    peak is ``factor`` × the holding force (1.5: the softest note-on, 2.5 ×), all sound once,
    and every follow-through has lifted off by the end."""
    from dynamics.analysis import sounding_thresholds

    params = canberra.params()
    cols = [canberra.bell_index(b) for b in FOLLOWED_BELLS]
    keys = {k["bell"]: k["key_midi"] for k in profiles.keyboard(canberra)}
    plays: list[tuple[str, Any]] = []
    for press in (0.1, 0.2):
        peaks = [factor * float(sounding_thresholds(params, c, np.array([press]))[0]) for c in cols]

        def strokes(engine: Engine, press: float = press, peaks: list[float] = peaks) -> None:
            for bell, peak in zip(FOLLOWED_BELLS, peaks, strict=True):
                engine.submit({"type": "stroke", "bell": bell, "peak_n": peak, "press_s": press})

        plays.append((f"{press} s stroke", strokes))
    velocity = max(1, round((factor - 2.5) / 3.5 * 127))  # peak = (2.5 + 3.5 v/127) × hold

    def notes(engine: Engine) -> None:
        for bell in FOLLOWED_BELLS:
            engine.note_on(keys[bell], velocity)

    plays.append((f"note-on {velocity}", notes))
    wrong = []
    for name, start in plays:
        strikes: list[dict[str, Any]] = []
        engine = _play(
            canberra,
            lambda e, start=start, heard=strikes.append: (
                e.strike_listeners.append(heard),
                start(e),
            ),
        )
        for bell in FOLLOWED_BELLS:
            mine = [round(s["velocity_m_s"], 3) for s in strikes if s["bell"] == bell]
            if len(mine) != 1:
                wrong.append(f"bell {bell}, {name}: {mine}")
        assert {s["bell"] for s in strikes} <= set(FOLLOWED_BELLS)
        assert (engine.action.inputs[L.U_FINGER_STIFFNESS, cols] == 0.0).all()
    assert not wrong, wrong


def test_a_new_stroke_or_force_takes_the_baton_from_a_following_hand(
    canberra: profiles.Instrument,
) -> None:
    col = canberra.bell_index(28)
    strikes: list[Strike] = []

    def start(e: Engine) -> None:
        e.strike_listeners.append(strikes.append)
        e.submit({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})

    engine = _play(canberra, start, 0.15)
    assert len(strikes) == 1 and engine.pulses.following(col)
    assert engine.action.inputs[L.U_FINGER_STIFFNESS, col] > 0.0
    engine.submit({"type": "force", "bell": 28, "action": "press", "force_n": 5.0})
    engine.tick()
    assert not engine.pulses.following(col)
    assert engine.action.inputs[L.U_FINGER_STIFFNESS, col] == 0.0
    engine.submit({"type": "force", "bell": 28, "action": "release"})
    for _ in range(1500):
        engine.tick()
    engine.submit({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})
    for _ in range(150):
        engine.tick()
    assert len(strikes) == 2 and engine.pulses.following(col)
    engine.submit({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})
    engine.tick()
    assert not engine.pulses.following(col)  # the hand strikes again: it presses, not follows
    for _ in range(1500):
        engine.tick()
    assert len(strikes) == 3 and engine.action.inputs[L.U_FINGER_STIFFNESS, col] == 0.0


def test_an_input_that_ends_a_rest_meets_the_engine_time_caught_up(
    canberra: profiles.Instrument,
) -> None:
    """The loop rests a still engine until its next health; a ping that wakes it halfway is
    answered at the engine time of the wake, not of where the rest began (the ticks rested
    through are fast-forwarded first, whatever the input changed)."""
    engine = Engine(canberra, EngineConfig(realtime=False))
    engine.warm_up()
    pongs: list[Message] = []
    engine.event_listeners.append(lambda m: pongs.append(m) if m["type"] == "pong" else None)
    engine._tick(1)
    for _ in range(3):  # to the first frame of the still action: then it rests to the health
        horizon = round(engine.rest_s() / engine.config.tick_s)
        engine._tick(1 + horizon)
    horizon = round(engine.rest_s() / engine.config.tick_s)
    assert horizon > 400  # until the health
    start = engine.tick_count
    engine.submit({"type": "ping", "id": 7})  # halfway through that rest
    engine._tick(1 + horizon // 2)
    assert engine.tick_count == start + 1 + horizon // 2
    # (taken at the start of the wake's tick)
    assert pongs and pongs[0]["t"] == pytest.approx(engine.time_s - engine.config.tick_s)


class Frames:
    """A link stand-in that counts what the engine publishes."""

    def __init__(self) -> None:
        self.states = 0
        self.health: list[Message] = []

    def publish_state(self, frame: bytes) -> None:
        self.states += 1

    def publish(self, msg: Message) -> None:
        if msg["type"] == "health":
            self.health.append(msg)

    def publish_strike(self, msg: Strike) -> None:
        pass

    def publish_strike_end(self, msg: StrikeEnd) -> None:
        pass


def test_an_idle_engine_rests_yet_keeps_time_frames_and_health(
    canberra: profiles.Instrument,
) -> None:
    """Nothing pressed, every bell asleep: the loop rests between the ticks that publish, yet
    engine time follows the wall clock and no health is left out; once a frame of the still
    action has gone out, the next go with the health only (they would repeat it); a stroke
    then wakes it, the frames come at the full rate again, and its bell sounds."""
    engine = Engine(canberra, EngineConfig(realtime=False))
    engine.warm_up()
    assert engine.action.state[L.S_ASLEEP].all()  # settled off the clock by the warm-up
    assert engine.time_s == 0.0
    start = engine.tick_count
    frames = Frames()
    engine.link = frames
    summary = engine.run(duration_s=2.0)
    ticks = engine.tick_count - start
    periods = round(2.0 / engine.config.tick_s)
    assert periods - 2 <= ticks <= periods
    assert summary.rested_ticks > 100 * summary.ticks  # real ticks: the frame's and health's
    assert summary.ticks + summary.rested_ticks + summary.missed_ticks == ticks
    every = engine._state_every, engine._health_every
    assert len(frames.health) == engine.tick_count // every[1] - start // every[1] == 4
    assert frames.states == 1 + len(frames.health)  # the still action's frame, then the health's
    assert all(h["loop"]["rested_ticks"] > 0 for h in frames.health[1:])
    before, frames.states = engine.tick_count, 0
    engine.submit({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})
    engine.tick()
    assert frames.states == 1  # the action as the stroke found it, at once
    for _ in range(20 * every[0]):  # moving: a frame every `every[0]` ticks again
        engine.tick()
    assert frames.states >= 1 + (engine.tick_count - before - 1) // every[0]

    r = Running(Engine(canberra, EngineConfig(realtime=False)))
    r.thread.start()
    try:
        assert r.wait_for(lambda: r.engine.loop.stats.rested > 100, 30.0)  # resting
        r.engine.submit({"type": "stroke", "bell": 28, "peak_n": 12.0, "press_s": 0.1})
        assert r.wait_for(lambda: any(s["bell"] == 28 for s in r.strikes))
    finally:
        r.engine.stop()
        r.thread.join(5.0)
    assert not r.thread.is_alive()


def test_the_server_acknowledges_a_strike_once_whole_and_asks_again_for_its_end(
    canberra: profiles.Instrument,
) -> None:
    """The link's contract, spoken by hand: a strike sent at its impact is acknowledged only
    with its end (every strike up to the ack is held whole); an engine that reconnects
    before sending an end is welcomed from that strike, resends it (a duplicate, dropped)
    and its end, and is acknowledged."""
    from websockets.sync.client import connect

    from server.link.protocol import Ack, Welcome, decode_command, dumps

    engine = Engine(canberra, EngineConfig(realtime=False))
    hello = dumps(make_hello(engine, TOKEN, "by-hand"))
    impact = Strike(seq=1, bell=28, t=1.0, velocity_m_s=0.3, still_moving=False)
    end = StrikeEnd(seq=1, bell=28, t=1.0015, contact_s=0.0015, resting=False)
    second = Strike(seq=2, bell=30, t=1.2, velocity_m_s=0.2, still_moving=False)
    with ThreadedLinkServer(TOKEN) as server:
        with connect(server.url) as ws:
            ws.send(hello)
            assert decode_command(ws.recv(5.0)) == Welcome(resend_from=1)
            ws.send(dumps(impact))
            ws.send(dumps(second))  # struck during the first's contact
            assert server.wait_for(lambda: len(server.strikes) == 2, 5.0)
            assert server.link.counters.whole_upto == 0  # nothing acknowledged yet
        with connect(server.url) as ws:  # the link dropped before the ends went
            ws.send(hello)
            assert decode_command(ws.recv(5.0)) == Welcome(resend_from=1)
            ws.send(dumps(impact))  # resent: held already
            ws.send(dumps(end))
            assert decode_command(ws.recv(5.0)) == Ack(seq=1)
            ws.send(dumps(second))
            ws.send(dumps(StrikeEnd(seq=2, bell=30, t=1.22, contact_s=0.02, resting=True)))
            assert decode_command(ws.recv(5.0)) == Ack(seq=2)
        c = server.link.counters
        assert c.strikes == 2 and c.ends == 2 and c.duplicates == 2 and not c.open
        assert [s.contact_s for s in server.whole_strikes()] == [0.0015, 0.02]
        assert [s.resting for s in server.whole_strikes()] == [False, True]


def test_every_strike_crosses_the_link_at_its_impact_then_its_end(
    linked: tuple[Running, ThreadedLinkServer, LinkClient],
) -> None:
    """Strikes leave at their impact, each end after its own strike; what arrives, made whole,
    is what the engine heard in process; across a dropped link too."""
    r, server, client = linked
    assert client.connected.wait(5.0)
    for k in range(6):
        if k == 3:
            server.drop_engine()
        r.engine.submit({"type": "stroke", "bell": 20 + 3 * k, "peak_n": 14.0, "press_s": 0.1})
        assert r.wait_for(lambda k=k: len(r.strikes) > k, 5.0)
    assert server.wait_for(lambda: len(server.ends) >= len(r.strikes), 10.0)
    assert server.wait_for(lambda: client.unacked == 0, 5.0)
    arrived = {s.seq: t for s, t in server.strikes}
    assert all(arrived[e.seq] <= t for e, t in server.ends)
    assert all(not s.whole for s, _ in server.strikes)  # at the impact: the contact to come
    assert server.whole_strikes() == r.strikes
