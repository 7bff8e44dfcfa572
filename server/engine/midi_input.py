"""MIDI into the engine: a live input port (mido over python-rtmidi) or a MIDI file played in
real time. Note-ons become strokes (``engine.MidiMapping``), note-offs releases; the note number
is the written key of the clavier (the instrument's transposition maps it to its bell).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import mido

from server.music.score import read_midi


class NoteSink(Protocol):
    def note_on(self, key: int, velocity: int) -> None: ...
    def note_off(self, key: int) -> None: ...


def _deliver(sink: NoteSink, msg: Any, key_map: Callable[[int], int | None] | None = None) -> None:
    key = msg.note if key_map is None else key_map(msg.note)
    if key is None:
        return  # a note the clavier lacks, dropped (``server.music.score.place`` counts them)
    if msg.type == "note_on" and msg.velocity > 0:
        sink.note_on(key, msg.velocity)
    elif msg.type in ("note_off", "note_on"):
        sink.note_off(key)


def read_midi_file(path: str | Path) -> mido.MidiFile:
    """A MIDI file, or ValueError naming it and what mido could not read. mido's parser lets
    damaged bytes out as many types (IndexError for a meta message shorter than its kind,
    KeySignatureError for a key it cannot name, EOFError, KeyError …): all are the file's."""
    return read_midi(path)


def note_ons(path: str | Path) -> list[tuple[float, int, int]]:
    """``(time s, key, velocity)`` of every note-on in a MIDI file, in order."""
    out = []
    t = 0.0
    for msg in read_midi_file(path):
        t += msg.time
        if msg.type == "note_on" and msg.velocity > 0:
            out.append((t, msg.note, msg.velocity))
    return out


class MidiFilePlayer:
    """Plays a MIDI file into ``sink`` on its own thread, at the file's tempo, from ``start()``.
    Times are kept against the monotonic clock (no drift from a sleep per message).
    ``key_map`` moves each written key (transposed, folded: ``server.music.score``), None
    dropping it."""

    def __init__(
        self,
        path: str | Path,
        sink: NoteSink,
        key_map: Callable[[int], int | None] | None = None,
    ) -> None:
        self.file = read_midi_file(path)
        self.sink = sink
        self.key_map = key_map
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play, name="midi-file", daemon=True)
        self.sent = 0

    def start(self) -> MidiFilePlayer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _play(self) -> None:
        start = time.monotonic()
        t = 0.0
        for msg in self.file:
            t += msg.time
            if self._stop.wait(max(0.0, start + t - time.monotonic())):
                break
            if msg.type in ("note_on", "note_off"):
                _deliver(self.sink, msg, self.key_map)
                self.sent += 1
        self.done.set()


class MidiPortInput:
    """A live MIDI input port; ``name`` None opens the first one there is."""

    def __init__(self, name: str | None, sink: NoteSink) -> None:
        try:
            names = mido.get_input_names()
        except Exception as e:  # rtmidi raises SystemError where there is no MIDI system
            raise ValueError(f"no MIDI input is available here: {e}") from None
        if name is None and not names:
            raise ValueError("no MIDI input port is present")
        if name is not None and name not in names:
            raise ValueError(f"no MIDI input port named {name!r} (present: {names})")
        self.port = mido.open_input(name or names[0], callback=lambda m: _deliver(sink, m))

    def close(self) -> None:
        self.port.close()
