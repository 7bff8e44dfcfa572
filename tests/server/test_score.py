"""A MIDI file as strokes of an instrument (``server.music.score``): reading from bytes, the
notes placed on the clavier with transpose and fold, what falls outside, the strokes' forces;
and ``carillon engine --midi-file --transpose/--fold``, which prints the count."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

import profiles
from server.music.score import (
    MAX_TRANSPOSE,
    Clavier,
    MidiMapping,
    Note,
    notes_of,
    place,
    read_midi,
    strokes,
)

from .pieces import WESTMINSTER, midi_bytes


@pytest.fixture(scope="module")
def clavier(canberra: profiles.Instrument) -> Clavier:
    return Clavier.of(canberra)


def westminster(gap_s: float = 0.5) -> list[Note]:
    return [Note(i * gap_s, k, 80) for i, k in enumerate(WESTMINSTER)]


def test_a_file_is_read_from_its_bytes_in_time_order() -> None:
    notes = notes_of(read_midi(midi_bytes([60, 64, 67], 0.25, [1, 64, 127], first_s=0.5)))
    assert [(round(n.t_s, 6), n.key, n.velocity) for n in notes] == [
        (0.5, 60, 1),
        (0.75, 64, 64),
        (1.0, 67, 127),
    ]


def test_an_unreadable_file_says_what_mido_could_not_read() -> None:
    with pytest.raises(ValueError, match=r"^the upload: not a readable MIDI file: .+"):
        read_midi(b"RIFF\x00\x00\x00\x00WAVEfmt ", "the upload")
    with pytest.raises(ValueError, match="the file: not a readable MIDI file"):
        read_midi(b"MThd\x00\x00\x00\x06\x00\x00\x00\x01")  # a header that stops short


def test_westminster_in_c3_a3_on_canberra_drops_its_cs_and_fs(clavier: Clavier) -> None:
    assert clavier.range_names == "G3–D8"
    p = place(westminster(), clavier)
    assert (p.notes, p.outside, len(p.played)) == (16, 8, 8)
    assert p.outside_report() == {
        "count": 8,
        "dropped": [
            {"key": 48, "name": "C3", "notes": 3},
            {"key": 53, "name": "F3", "notes": 5},
        ],
        "folded": [],
    }
    assert p.outside_line("canberra") == "8 of 16 notes outside canberra's range (C3 F3): dropped"
    # the kept notes, in the file's order and times: G3 on bell 1, A3 on bell 2 (no G#3)
    assert [(x.key, x.bell) for x in p.played] == [
        (k, {55: 1, 57: 2}[k]) for k in WESTMINSTER if k in (55, 57)
    ]
    assert [x.t_s for x in p.played] == [i * 0.5 for i, k in enumerate(WESTMINSTER) if k >= 55]


def test_fold_moves_them_up_an_octave_and_transpose_moves_everything(clavier: Clavier) -> None:
    p = place(westminster(), clavier, fold=True)
    assert (p.notes, p.outside, len(p.played)) == (16, 8, 16)
    assert p.outside_report()["folded"] == [
        {"key": 48, "name": "C3", "to": 60, "to_name": "C4", "notes": 3},
        {"key": 53, "name": "F3", "to": 65, "to_name": "F4", "notes": 5},
    ]
    assert p.outside_report()["dropped"] == []
    assert [x.key for x in p.played] == [{48: 60, 53: 65}.get(k, k) for k in WESTMINSTER]
    assert [x.written for x in p.played] == WESTMINSTER
    assert p.outside_line("canberra") == (
        "8 of 16 notes outside canberra's range (C3 F3): folded by octaves"
    )
    up = place(westminster(), clavier, transpose=12)
    assert (up.outside, [x.key for x in up.played]) == (0, [k + 12 for k in WESTMINSTER])
    assert up.outside_line("canberra") == "0 of 16 notes outside canberra's range"
    # a fifth down puts the Gs and As below too; the file's keys stay what they were
    down = place(westminster(), clavier, transpose=-7)
    assert down.outside == 16 and not down.played
    assert sorted(down.dropped) == [41, 46, 48, 50]


def test_fold_goes_down_from_above_and_to_the_nearest_octave(clavier: Clavier) -> None:
    assert clavier.fold(127) == 103  # G9 to G7: two octaves down (D8 is the top)
    assert clavier.fold(20) == 68  # G#0 up to G#4: the first G# the clavier has
    assert clavier.fold(60) == 60  # on the clavier already
    gaps = Clavier({60: 1, 62: 2, 84: 3})  # an instrument with gaps: C4 D4 C6
    assert gaps.fold(48) == 60 and gaps.fold(96) == 84 and gaps.fold(72) == 84  # up when even
    assert gaps.fold(61) is None  # no C# at all: dropped even with fold
    p = place([Note(0.0, 61, 10), Note(1.0, 72, 10)], gaps, fold=True)
    assert p.dropped == {61: 1} and p.folded == {72: (84, 1)}
    assert p.outside_line("tiny") == (
        "2 of 2 notes outside tiny's range (C#4 C5): folded by octaves, 1 dropped"
    )


@given(
    keys=st.lists(st.integers(0, 127), min_size=1, max_size=40),
    transpose=st.integers(-MAX_TRANSPOSE, MAX_TRANSPOSE),
    fold=st.booleans(),
)
def test_every_note_is_played_or_counted_outside(
    clavier: Clavier, keys: list[int], transpose: int, fold: bool
) -> None:
    p = place([Note(float(i), k, 64) for i, k in enumerate(keys)], clavier, transpose, fold)
    assert len(p.played) + sum(p.dropped.values()) == len(keys)
    inside = [k + transpose for k in keys if k + transpose in clavier.bell_of_key]
    assert p.outside == len(keys) - len(inside)
    for x in p.played:
        assert clavier.bell_of_key[x.key] == x.bell
        assert (x.key - (x.written + transpose)) % 12 == 0  # moved by whole octaves, if at all
        assert fold or x.key == x.written + transpose
    if fold:  # Canberra spans more than an octave without gaps: every note folds onto it
        assert not p.dropped and len(p.played) == len(keys)


def test_transpose_is_bounded(clavier: Clavier) -> None:
    with pytest.raises(ValueError, match="transpose: 49 semitones is beyond ±48"):
        place(westminster(), clavier, transpose=49)


def test_strokes_take_the_engines_force_from_velocity_and_each_bells_hold() -> None:
    c = Clavier({60: 7, 62: 8})
    p = place([Note(0.5, 60, 1), Note(0.75, 62, 127)], c)
    hold = {7: 10.0, 8: 2.0}
    out = strokes(p, hold, MidiMapping(press_s=0.15))
    assert [(s.t_s, s.bell, s.press_s) for s in out] == [(0.5, 7, 0.15), (0.75, 8, 0.15)]
    assert out[0].peak_n == pytest.approx(10.0 * (2.5 + 3.5 / 127))
    assert out[1].peak_n == pytest.approx(2.0 * 6.0)


def _engine(*args: str) -> subprocess.CompletedProcess[str]:
    """``carillon engine`` as a process (it registers a signal handler on the real stderr)."""
    return subprocess.run(
        [sys.executable, "-m", "server", "engine", "--no-realtime", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_engine_command_prints_the_count_and_plays_the_rest(tmp_path: Path) -> None:
    path = tmp_path / "quarters.mid"
    path.write_bytes(midi_bytes(WESTMINSTER[:8], 0.3))  # F A G C F G A F: 4 in, 4 out
    args = ("--strikes", "--midi-file", str(path), "--seconds", "3.5")
    run = _engine(*args)
    assert run.returncode == 0, run.stderr
    out = run.stdout.splitlines()
    assert out[0] == "engine: 4 of 8 notes outside canberra's range (C3 F3): dropped"
    assert out[1].startswith("engine: canberra, 55 bells") and out[2] == "ready"
    struck = [json.loads(line)["bell"] for line in out if line.startswith('{"type": "strike"')]
    assert struck == [2, 1, 1, 2]  # A3 G3 | G3 A3: bells 2 and 1, the rest dropped
    run = _engine(*args, "--fold")
    assert run.returncode == 0, run.stderr
    out = run.stdout.splitlines()
    assert out[0] == "engine: 4 of 8 notes outside canberra's range (C3 F3): folded by octaves"
    struck = [json.loads(line)["bell"] for line in out if line.startswith('{"type": "strike"')]
    assert struck == [{65: 10, 57: 2, 55: 1, 60: 5}[k] for k in (65, 57, 55, 60, 65, 55, 57, 65)]
    run = _engine("--midi-file", str(path), "--transpose", "-60", "--seconds", "1")
    assert run.returncode == 2
    assert "--transpose must be within ±48 semitones" in run.stderr


def test_on_time_starts_each_stroke_ahead_of_its_note_by_its_lead() -> None:
    from server.music.score import Stroke, on_time

    played = [Stroke(0.0, 1, 60.0, 0.2), Stroke(0.5, 55, 3.0, 0.2), Stroke(1.0, 9, 20.0, 0.2)]
    leads = {1: 0.21, 55: 0.05, 9: float("nan")}  # (bell 9's press did not strike: at its note)
    out = on_time(played, lambda s: leads[s.bell])
    assert [s.sounds_s for s in out] == pytest.approx([0.21, 0.71, 1.21])  # all 0.21 s later
    assert [s.t_s for s in out] == pytest.approx([0.0, 0.66, 1.21])  # each its lead ahead
    assert [s.note_s for s in out] == [s.sounds_s for s in out]
    assert [(s.bell, s.peak_n, s.press_s) for s in out] == [
        (s.bell, s.peak_n, s.press_s) for s in played
    ]
    assert on_time([], lambda s: 1.0) == []
