"""MIDI files for the performance tests, built with mido, and the model's own press-to-strike
time of a stroke (a manually ticked engine: the same model, the same ticks)."""

from __future__ import annotations

import io

import mido

import profiles
from server.engine.core import Engine, EngineConfig
from server.link.protocol import Strike, StrokeCommand

# The Westminster quarters' hour (changes 2, 3, 4, 5) written in F, C3–A3: on Canberra, whose
# clavier starts at G3 (its bell 1 sounds F#3), its 8 Cs and Fs are outside.
WESTMINSTER = [53, 57, 55, 48, 53, 55, 57, 53, 57, 53, 55, 48, 48, 55, 57, 53]


def midi_bytes(
    keys: list[int],
    gap_s: float,
    velocities: list[int] | None = None,
    first_s: float = 0.0,
    ticks_per_beat: int = 480,
) -> bytes:
    """A one-track MIDI file at 120 bpm: ``keys`` as notes ``gap_s`` apart from ``first_s``,
    each held 0.1 s (its note-off before the next note when ``gap_s`` allows)."""
    mid = mido.MidiFile(ticks_per_beat=ticks_per_beat)
    track = mido.MidiTrack()
    mid.tracks.append(track)
    track.append(mido.MetaMessage("set_tempo", tempo=500_000))  # 0.5 s a beat
    per_s = ticks_per_beat * 2
    held = min(0.1, gap_s / 2) if gap_s > 0 else 0.1
    now = 0  # ticks
    vs = velocities or [80] * len(keys)
    for i, (key, v) in enumerate(zip(keys, vs, strict=True)):
        at = round((first_s + i * gap_s) * per_s)
        track.append(mido.Message("note_on", note=key, velocity=v, time=at - now))
        off = at + round(held * per_s)
        track.append(mido.Message("note_off", note=key, velocity=0, time=off - at))
        now = off
    buf = io.BytesIO()
    mid.save(file=buf)
    return buf.getvalue()


def press_to_strike_s(
    instrument: profiles.Instrument, bell: int, peak_n: float, press_s: float
) -> float:
    """The model's time from a stroke's start to its strike, from rest (s)."""
    engine = Engine(instrument, EngineConfig(realtime=False))
    struck: list[Strike] = []
    engine.strike_listeners.append(struck.append)
    start = engine.time_s
    engine.submit(StrokeCommand(bell=bell, peak_n=peak_n, press_s=press_s))
    for _ in range(round((press_s + 0.5) / engine.config.tick_s)):
        engine.tick()
        if struck:
            return struck[0].t - start
    raise AssertionError(f"bell {bell}: a stroke of {peak_n:.1f} N did not strike")
