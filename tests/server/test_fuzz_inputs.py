"""Bad input files: MIDI files (``carillon engine --midi-file``'s reader) of random, corrupted and
truncated bytes, and mutated profile documents (``profiles.load``): a clear error, never another
exception and never a hang. Hardware frames are fuzzed in ``tests/hw_bridge/test_protocol.py``
(random bytes, every bit flip, truncations, garbage between frames: counted, resynchronised)."""

from __future__ import annotations

import copy
import io
import json
import math
from pathlib import Path
from typing import Any

import mido
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from profiles.store import ProfileError, load
from server.engine.midi_input import MidiFilePlayer, note_ons

SHIPPED = Path(__file__).resolve().parents[2] / "profiles" / "canberra.json"


class Sink:
    def note_on(self, key: int, velocity: int) -> None: ...
    def note_off(self, key: int) -> None: ...


def _midi(tempo: int = 500_000) -> bytes:
    f = mido.MidiFile()
    track = mido.MidiTrack()
    track.append(mido.MetaMessage("set_tempo", tempo=tempo, time=0))
    track.append(mido.Message("note_on", note=60, velocity=90, time=0))
    track.append(mido.Message("note_off", note=60, time=240))
    f.tracks.append(track)
    buf = io.BytesIO()
    f.save(file=buf)
    return buf.getvalue()


GOOD = _midi()


def _broken(data: st.DataObject) -> bytes:
    kind = data.draw(st.sampled_from(["random", "truncated", "flipped"]))
    if kind == "random":
        return data.draw(st.binary(max_size=200))
    if kind == "truncated":
        return GOOD[: data.draw(st.integers(0, len(GOOD) - 1))]
    out = bytearray(GOOD)
    for i in data.draw(st.lists(st.integers(0, len(GOOD) - 1), min_size=1, max_size=4)):
        out[i] ^= 1 << data.draw(st.integers(0, 7))
    return bytes(out)


@settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_broken_midi_file_is_a_clear_error_or_plays(
    tmp_path_factory: Any, data: st.DataObject
) -> None:
    path = tmp_path_factory.mktemp("midi") / "x.mid"
    path.write_bytes(_broken(data))
    try:
        MidiFilePlayer(path, Sink())
    except ValueError as e:
        assert "not a readable MIDI file" in str(e) and str(path) in str(e)


def test_a_key_signature_mido_cannot_name_is_a_clear_error(tmp_path: Path) -> None:
    """7 sharps in mode 161 (a flipped bit, found by the fuzz above): mido raises its own
    KeySignatureError, an Exception that is no ValueError."""
    track = b"\x00\xff\x59\x02\x07\xa1" + b"\x00\xff\x2f\x00"
    path = tmp_path / "key.mid"
    path.write_bytes(
        b"MThd"
        + (6).to_bytes(4, "big")
        + bytes([0, 0, 0, 1, 1, 224])
        + b"MTrk"
        + len(track).to_bytes(4, "big")
        + track
    )
    with pytest.raises(ValueError, match="not a readable MIDI file.*KeySignatureError"):
        MidiFilePlayer(path, Sink())
    with pytest.raises(ValueError, match=str(path)):
        note_ons(path)


@pytest.mark.parametrize("tempo", [1, 0xFFFFFF])  # the smallest and the largest a file holds
def test_absurd_tempos_load(tmp_path: Path, tempo: int) -> None:
    path = tmp_path / "t.mid"
    path.write_bytes(_midi(tempo))
    player = MidiFilePlayer(path, Sink())
    assert math.isfinite(player.file.length)


# --- profiles ----------------------------------------------------------------------------------

BASE: dict[str, Any] = json.loads(SHIPPED.read_text())
_odd: st.SearchStrategy[Any] = st.sampled_from(
    [None, True, "x", -1, -1e300, 1e300, 10**400, [], {}, [1, "a"], {"a": {"b": {}}}, "NaN", 0]
)


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            out += _paths(v, (*prefix, i))
    return out


PATHS = [p for p in _paths(BASE) if p]


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(PATHS), st.sampled_from(["set", "drop", "nest"]), _odd),
        min_size=1,
        max_size=3,
    )
)
def test_a_mutated_profile_is_a_profile_error_naming_the_path(
    tmp_path_factory: Any, edits: list[tuple[tuple[Any, ...], str, Any]]
) -> None:
    doc = copy.deepcopy(BASE)
    for path, how, value in edits:
        parent: Any = doc
        try:
            for k in path[:-1]:
                parent = parent[k]
            key = path[-1]
            if how == "drop" and isinstance(parent, dict):
                parent.pop(key, None)
            elif how == "nest":
                parent[key] = {"wrapped": parent[key]}
            else:
                parent[key] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit moved this path away
    text = json.dumps(doc).replace('"NaN"', "NaN")
    f = tmp_path_factory.mktemp("prof") / "mutated.json"
    f.write_text(text)
    try:
        load(str(f))
    except ProfileError as e:
        assert str(e).strip() and ":" in str(e)
