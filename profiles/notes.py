"""Note names at the edge: ``"F#3"`` ↔ MIDI number."""

from __future__ import annotations

import re

_STEPS = {"C": 0, "D": 2, "E": 4, "F": 5, "G": 7, "A": 9, "B": 11}
_SHARP_NAMES = ("C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B")
_NOTE = re.compile(r"^([A-Ga-g])([#b]?)(-?\d)$")


def midi_of(note: str) -> int:
    """MIDI number of a note name such as ``"F#3"`` or ``"Bb4"``; ``ValueError`` if malformed."""
    m = _NOTE.match(note.strip())
    if not m:
        raise ValueError(f"not a note name: {note!r} (expected e.g. 'F#3' or 'Bb4')")
    letter, accidental, octave = m.groups()
    shift = {"#": 1, "b": -1, "": 0}[accidental]
    return 12 * (int(octave) + 1) + _STEPS[letter.upper()] + shift


def name_of(midi: int) -> str:
    """Note name (sharps) of a MIDI number."""
    return f"{_SHARP_NAMES[midi % 12]}{midi // 12 - 1}"
