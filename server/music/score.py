"""A MIDI file as strokes of one instrument: its notes read (from a path or from bytes in
memory), each note-on's written key transposed and, if asked, folded by octaves onto the
clavier, then mapped to the bell that key plays and to a stroke of that bell
(``MidiMapping``: the press's peak force from the note's velocity and the bell's holding force).

What falls outside the clavier is counted by written key (``Placement.outside``): dropped, or,
with ``fold``, moved by whole octaves onto a key the clavier has (the nearest such octave).
Times in s from the file's start (its tempo map applied), forces in N at the baton tip.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mido

import profiles
from profiles.notes import name_of

MAX_TRANSPOSE = 48  # semitones either way: four octaves


@dataclass(frozen=True)
class MidiMapping:
    """How a MIDI note-on becomes a stroke: a half-sine press lasting ``press_s`` whose peak is
    the bell's full-stroke holding force × (``min_factor`` + (``max_factor`` − ``min_factor``)
    · (velocity / 127) ^ ``gamma``). The factors are chosen so that velocity 1 still sounds every
    Canberra bell (its sounding threshold for a 0.2 s press is 1.9–2.1 × its holding force).
    The press stops at the strike, as a carillonneur's stroke does (pressing on into the
    clapper's kick-back would strike twice), and the hand follows the baton back up, as every
    stroke's does (``server.engine.inputs.Pulses``: a light damped finger for 0.25 s that takes the
    rebound, so that the clapper does not come back to the bell). With ``hold`` the key kept
    down instead holds the baton at full stroke as a hand does, a stiff, well-damped finger that
    pushes but never pulls (a held force would let the kick-back lift the baton and strike
    again), until the note-off releases it; without it a note-off has nothing left to release.
    Held so, the clapper rebounding onto the taut cable can touch the bell again, softly (a
    fifth of the stroke's speed on Canberra's middle bells)."""

    press_s: float = 0.2
    hold: bool = False
    hold_stiffness_n_m: float = 3.0e4
    min_factor: float = 2.5
    max_factor: float = 6.0
    gamma: float = 1.0

    def peak_n(self, velocity: int, hold_force_n: float) -> float:
        v = min(max(velocity, 1), 127) / 127.0
        return float(
            hold_force_n * (self.min_factor + (self.max_factor - self.min_factor) * v**self.gamma)
        )


def read_midi(source: str | Path | bytes, name: str | None = None) -> mido.MidiFile:
    """A MIDI file from a path or from its bytes, or ValueError naming it (``name``, else the
    path, else "the file") and what mido could not read. mido's parser lets damaged bytes out as
    many types (IndexError for a meta message shorter than its kind, KeySignatureError for a key
    it cannot name, EOFError, KeyError …): all are the file's."""
    label = name or (str(source) if not isinstance(source, bytes) else "the file")
    try:
        if isinstance(source, bytes):
            return mido.MidiFile(file=io.BytesIO(source))
        return mido.MidiFile(str(source))
    except Exception as e:  # whatever the parser raised, the file is unreadable
        raise ValueError(f"{label}: not a readable MIDI file: {e!r}") from None


@dataclass(frozen=True)
class Note:
    """A note-on of the file: at ``t_s`` (s from the start), written key ``key``, ``velocity``."""

    t_s: float
    key: int
    velocity: int


def notes_of(midi: mido.MidiFile) -> list[Note]:
    """Every note-on (velocity > 0) of a file, every track merged, in time order."""
    out = []
    t = 0.0
    for msg in midi:  # mido merges the tracks and gives each message's delta in seconds
        t += msg.time
        if msg.type == "note_on" and msg.velocity > 0:
            out.append(Note(t, int(msg.note), int(msg.velocity)))
    return out


class Clavier:
    """An instrument's written keys (MIDI numbers) and the bell each plays."""

    def __init__(self, bell_of_key: Mapping[int, int], instrument_id: str = "") -> None:
        if not bell_of_key:
            raise ValueError("a clavier has at least one key")
        self.bell_of_key = dict(bell_of_key)
        self.instrument_id = instrument_id
        self.lowest = min(self.bell_of_key)
        self.highest = max(self.bell_of_key)

    @classmethod
    def of(cls, instrument: profiles.Instrument) -> Clavier:
        keys = profiles.keyboard(instrument)
        return cls({k["key_midi"]: k["bell"] for k in keys}, instrument.id)

    @property
    def range_names(self) -> str:
        return f"{name_of(self.lowest)}–{name_of(self.highest)}"

    def fold(self, key: int) -> int | None:
        """``key`` moved by whole octaves onto a key of the clavier, the nearest such octave
        (up before down when two are as near), or None if no octave of it is on the clavier."""
        candidates = [
            k
            for k in range(key % 12 + 12 * ((self.lowest - key % 12) // 12), self.highest + 1, 12)
            if k in self.bell_of_key
        ]
        if not candidates:
            return None
        return min(candidates, key=lambda k: (abs(k - key), -k))

    def key_for(self, written: int, transpose: int = 0, fold: bool = False) -> int | None:
        """The key a written key is played on: ``written + transpose`` if the clavier has it,
        else with ``fold`` its nearest octave on the clavier, else None (dropped)."""
        key = written + transpose
        if key in self.bell_of_key:
            return key
        return self.fold(key) if fold else None


@dataclass(frozen=True)
class Placed:
    """A note on the clavier: at ``t_s``, played on written key ``key`` (after transpose and
    fold), bell ``bell``; ``written`` is the file's own key."""

    t_s: float
    written: int
    key: int
    bell: int
    velocity: int


@dataclass
class Placement:
    """A file's notes on one clavier: those ``played`` and, by written key after transpose,
    those outside the clavier: ``dropped`` (key → how many) and ``folded`` (key → (to, how
    many))."""

    transpose: int
    fold: bool
    notes: int = 0
    played: list[Placed] = field(default_factory=list)
    dropped: dict[int, int] = field(default_factory=dict)
    folded: dict[int, tuple[int, int]] = field(default_factory=dict)

    @property
    def outside(self) -> int:
        """Notes whose key (after transpose) is not on the clavier, folded or dropped."""
        return sum(self.dropped.values()) + sum(n for _, n in self.folded.values())

    @property
    def duration_s(self) -> float:
        return self.played[-1].t_s if self.played else 0.0

    def outside_report(self) -> dict[str, Any]:
        """What the REST answer says: ``count``, then by written key ``dropped`` and
        ``folded``, each ``{key, name, notes}`` (folded with ``to`` and ``to_name``)."""
        return {
            "count": self.outside,
            "dropped": [
                {"key": k, "name": name_of(k), "notes": n} for k, n in sorted(self.dropped.items())
            ],
            "folded": [
                {"key": k, "name": name_of(k), "to": to, "to_name": name_of(to), "notes": n}
                for k, (to, n) in sorted(self.folded.items())
            ],
        }

    def outside_line(self, instrument_id: str) -> str:
        """One line for people: ``8 of 16 notes outside canberra's range (C3 F3): dropped``."""
        text = f"{self.outside} of {self.notes} notes outside {instrument_id}'s range"
        if not self.outside:
            return text
        keys = sorted({*self.dropped, *self.folded})
        parts = []
        if self.folded:
            parts.append("folded by octaves")
        if self.dropped:
            parts.append("dropped" if not self.folded else f"{sum(self.dropped.values())} dropped")
        return f"{text} ({' '.join(name_of(k) for k in keys)}): {', '.join(parts)}"


def place(
    notes: Iterable[Note], clavier: Clavier, transpose: int = 0, fold: bool = False
) -> Placement:
    """Each note's written key + ``transpose`` on ``clavier``: played where the clavier has
    the key; otherwise counted outside and, with ``fold``, moved by octaves onto it (dropped
    when no octave of it is there)."""
    if not -MAX_TRANSPOSE <= transpose <= MAX_TRANSPOSE:
        raise ValueError(f"transpose: {transpose} semitones is beyond ±{MAX_TRANSPOSE}")
    out = Placement(transpose, fold)
    for n in notes:
        out.notes += 1
        key = n.key + transpose
        to = clavier.key_for(n.key, transpose, fold)
        if to is None:
            out.dropped[key] = out.dropped.get(key, 0) + 1
            continue
        if to != key:
            _, count = out.folded.get(key, (to, 0))
            out.folded[key] = (to, count + 1)
        out.played.append(Placed(n.t_s, n.key, to, clavier.bell_of_key[to], n.velocity))
    return out


@dataclass(frozen=True)
class Stroke:
    """A stroke of a performance: at ``t_s`` (s from its start), bell ``bell``, a half-sine
    press of ``peak_n`` (N) lasting ``press_s`` (s); ``sounds_s``: when its bell is to sound
    (its note's time, on the same clock), where known (``on_time``)."""

    t_s: float
    bell: int
    peak_n: float
    press_s: float
    sounds_s: float | None = None

    @property
    def note_s(self) -> float:
        """When it is meant to be heard: ``sounds_s``, or else its start."""
        return self.t_s if self.sounds_s is None else self.sounds_s


def on_time(strokes: list[Stroke], lead_s: Callable[[Stroke], float]) -> list[Stroke]:
    """The strokes started ahead of their notes so that each bell sounds on its note: a bass
    bell's heavy action takes 0.2 s from the start of a press to its strike, a treble bell's
    0.05 s, and a piece played at the notes' times would drag in the bass. ``lead_s`` is that
    time for a stroke (the model's, from rest; NaN or 0 leaves it at its note). All move later
    together, by the longest lead, so that none starts before 0."""
    leads = [lead_s(s) for s in strokes]
    leads = [x if x == x and x > 0.0 else 0.0 for x in leads]  # (NaN: it did not strike)
    shift = max(leads, default=0.0)
    return [
        Stroke(s.t_s + shift - lead, s.bell, s.peak_n, s.press_s, sounds_s=s.t_s + shift)
        for s, lead in zip(strokes, leads, strict=True)
    ]


def strokes(
    placement: Placement, hold_force_n: Mapping[int, float], mapping: MidiMapping = MidiMapping()
) -> list[Stroke]:
    """The played notes as strokes: each bell's press force from the note's velocity and the
    bell's holding force (``hold_force_n``, by bell number, N), ``mapping``'s press time."""
    return [
        Stroke(p.t_s, p.bell, mapping.peak_n(p.velocity, hold_force_n[p.bell]), mapping.press_s)
        for p in placement.played
    ]
