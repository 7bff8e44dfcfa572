"""MIDI and WAV export of a recording, on its own profile and on another."""

from __future__ import annotations

import wave
from pathlib import Path
from typing import Any

import mido
import numpy as np
import pytest

import profiles
from server.app.recordings import RecordingStore
from server.engine.midi_input import note_ons
from server.sound import export
from server.sound import model as sound


def played(inst: profiles.Instrument, n: int = 80, seed: int = 5) -> list[dict[str, Any]]:
    """Strike messages as the engine sends them, starting a little after t0 = 100 s."""
    rng = np.random.default_rng(seed)
    t = 100.3 + np.cumsum(rng.uniform(0.0, 0.25, n))
    t[10] = t[9]  # two bells at once
    bells = rng.choice([b.bell for b in inst.bells], n)
    bells[20:24] = 7  # a repeated bell: each note ends at the next strike
    v = rng.uniform(0.02, 1.5, n)
    return [
        {
            "type": "strike",
            "seq": i + 1,
            "bell": int(b),
            "t": float(tk),
            "velocity_m_s": float(vk),
            "contact_s": 0.0008,
            "still_moving": False,
            "resting": i % 17 == 5,
        }
        for i, (tk, b, vk) in enumerate(zip(t, bells, v, strict=True))
    ]


def read_notes(path: Path) -> list[tuple[int, int, int]]:
    """(absolute tick, note, velocity) of every note-on; checks the file's timing header."""
    midi = mido.MidiFile(str(path))
    assert midi.ticks_per_beat == 480 and len(midi.tracks) == 1
    out, offs, tick = [], [], 0
    for msg in midi.tracks[0]:
        tick += msg.time
        if msg.type == "set_tempo":
            assert msg.tempo == 500_000
        if msg.type == "note_on" and msg.velocity > 0:
            out.append((tick, msg.note, msg.velocity))
        elif msg.type in ("note_off", "note_on"):
            offs.append(tick)
    assert len(offs) == len(out)
    return out


def test_velocity_mapping() -> None:
    assert export.midi_velocity(1.0) == 127 and export.midi_velocity(3.0) == 127
    assert export.midi_velocity(0.01) == 1 and export.midi_velocity(0.0) == 1
    assert export.midi_velocity(0.1) == 64
    speeds = np.geomspace(0.005, 2.0, 200)
    v = [export.midi_velocity(float(s)) for s in speeds]
    assert v == sorted(v) and len(set(v)) > 100


def test_midi_round_trip(tmp_path: Path, canberra: profiles.Instrument) -> None:
    strikes = played(canberra)
    recording = {"id": 3, "t0": 100.0, "title": "Round trip"}
    report = export.write_midi(tmp_path / "r.mid", recording, strikes, canberra)
    assert (report.written, report.skipped) == (len(strikes), 0)
    got = read_notes(tmp_path / "r.mid")
    keys = {k["bell"]: k["key_midi"] for k in profiles.keyboard(canberra)}
    assert [n for _, n, _ in got] == [keys[s["bell"]] for s in strikes]
    for (tick, _, _), s in zip(got, strikes, strict=True):
        assert abs(tick - (s["t"] - 100.0) * 960) <= 1
    by_speed = sorted(
        zip((s["velocity_m_s"] for s in strikes), (v for _, _, v in got), strict=True)
    )
    velocities = [v for _, v in by_speed]
    assert velocities == sorted(velocities) and velocities[0] < velocities[-1]
    # the engine's own reader hears the same keys at the same times (s)
    ons = note_ons(tmp_path / "r.mid")
    assert [k for _, k, _ in ons] == [keys[s["bell"]] for s in strikes]
    assert np.allclose([t for t, _, _ in ons], [s["t"] - 100.0 for s in strikes], atol=1.1e-3)


def test_note_lengths(canberra: profiles.Instrument) -> None:
    strikes = played(canberra)
    notes, skipped = export.notes({"t0": 100.0}, strikes, canberra)
    assert skipped == []
    for i in range(20, 23):  # bell 7 struck again: the note ends there
        assert notes[i].bell == 7 and notes[i].off_tick == notes[i + 1].on_tick
    for n in notes:
        assert n.on_tick < n.off_tick <= n.on_tick + 4 * 960
    nominal_t60 = sound.t60_s(canberra, 55)
    last = export.notes({"t0": 0.0}, [dict(strikes[0], bell=55, t=1.0)], canberra)[0][0]
    assert last.off_tick - last.on_tick == round(min(nominal_t60, 4.0) * 960)
    rest = export.notes({"t0": 0.0}, [dict(strikes[0], bell=55, t=1.0, resting=True)], canberra)[0][
        0
    ]
    factor = canberra.acoustics.resting_damping_factor
    assert rest.off_tick - rest.on_tick == round(min(nominal_t60 / factor, 4.0) * 960)


def test_exported_recording_from_the_store(
    tmp_path: Path,
    canberra: profiles.Instrument,
) -> None:
    store = RecordingStore(tmp_path / "rec.db")
    rid = store.start("hall", "canberra", canberra, "performer", t0=100.0, title="From the store")
    strikes = played(canberra, 30)
    for s in strikes:
        store.add_strike(rid, s)
    store.stop(rid)
    store.flush()
    recording = store.get(rid)
    store_doc = recording["profile"]
    strikes = [dict(s) for s in store.strikes(rid)]
    report = export.write_midi(tmp_path / "s.mid", recording, strikes, canberra)
    store.close()
    assert report.written == 30
    assert profiles.resolve(store_doc).bells == canberra.bells  # the profile as used
    assert mido.MidiFile(str(tmp_path / "s.mid")).tracks[0][0].name == "From the store"


def test_wav_on_its_own_profile(tmp_path: Path, canberra: profiles.Instrument) -> None:
    strikes = played(canberra, 20)
    report = export.to_wav(tmp_path / "a.wav", strikes, canberra, 22050, t0=100.0)
    assert (report.written, report.skipped) == (20, 0)
    with wave.open(str(tmp_path / "a.wav"), "rb") as w:
        assert (w.getnchannels(), w.getsampwidth(), w.getframerate()) == (1, 2, 22050)
        pcm = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
    assert pcm.size == round(report.duration_s * 22050)
    first = round((strikes[0]["t"] - 100.0) * 22050)
    assert np.abs(pcm[:first]).max() == 0 and np.abs(pcm[first : first + 2000]).max() > 1000
    assert np.abs(pcm).max() == round(32767 * 10 ** (-1 / 20))


def test_rerender_on_another_profile(
    tmp_path: Path, canberra: profiles.Instrument, loughborough: profiles.Instrument
) -> None:
    strikes = played(canberra, 120, seed=9)
    there = {k["key_midi"] for k in profiles.keyboard(loughborough)}
    keys = {k["bell"]: k["key_midi"] for k in profiles.keyboard(canberra)}
    lacking = [s for s in strikes if keys[s["bell"]] not in there]
    assert lacking, "the test should cover bells Loughborough lacks"
    moved, skipped = export.retarget(strikes, canberra, loughborough)
    assert len(moved) + len(skipped) == len(strikes)
    assert skipped == [s["bell"] for s in lacking]
    lkeys = {k["bell"]: k["key_midi"] for k in profiles.keyboard(loughborough)}
    kept = [s for s in strikes if keys[s["bell"]] in there]
    assert [lkeys[m["bell"]] for m in moved] == [keys[s["bell"]] for s in kept]
    ref = sound.reference_contact_s
    for m, s in zip(moved, kept, strict=True):
        if not s["resting"]:
            assert m["contact_s"] / ref(loughborough, m["bell"]) == pytest.approx(
                s["contact_s"] / ref(canberra, s["bell"])
            )
    report = export.to_wav(
        tmp_path / "l.wav", strikes, loughborough, 16000, t0=100.0, source=canberra
    )
    assert (report.written, report.skipped) == (len(moved), len(lacking))
    assert set(report.skipped_bells) == {s["bell"] for s in lacking}
    # by sounding note instead: Canberra's F#3 bourdon has no counterpart (Loughborough
    # starts at G#3), and G#3 lands on Loughborough's bell 1
    by_note, skipped_note = export.retarget(
        [dict(strikes[0], bell=1), dict(strikes[0], bell=2)], canberra, loughborough, "note"
    )
    assert skipped_note == [1] and by_note[0]["bell"] == 1
    # without a source, bell numbers Loughborough lacks are skipped and counted
    direct = export.to_wav(tmp_path / "d.wav", strikes, loughborough, 16000, t0=100.0)
    assert direct.skipped == sum(s["bell"] > len(loughborough.bells) for s in strikes)
    with wave.open(str(tmp_path / "l.wav"), "rb") as w:
        assert w.getnframes() > 0
