"""A recording's strikes as a MIDI file or a WAV render, on its own profile or another.

MIDI (docs/recordings.md): one track, 480 ticks per beat at 120 bpm, so a tick is 1/960 s and a
strike at engine time t starts at round((t − t0) · 960) ticks, t0 the recording's start. The
note number is the bell's written key (``profiles.keyboard``), so that playing the file into an
engine (which maps written keys to bells through the keyboard transposition) strikes the same
bells. The velocity is linear in the strike's level in dB (the sound's amplitude is linear in
impact speed): velocity = clamp(round(1 + 126 · (20 log10(v / V_FF) + RANGE_DB) / RANGE_DB),
1, 127) with V_FF = 1 m/s (the sound model's reference strike) and RANGE_DB = 40 dB (so
0.01 m/s and below → 1). A note lasts while its bell audibly rings: until the next strike of
that bell, or the nominal's T60 (divided by the resting-damping factor for a resting strike),
at most 4 s, at least one tick. Note-offs at a tick come before note-ons at that tick.

Another profile: ``retarget`` maps each strike to the target's bell with the same written key
(``by="key"``: what playing the exported MIDI file on that instrument would strike) or the same
sounding note (``by="note"``), and scales its contact time by the two bells' reference contacts.
Strikes whose key (or note) the target lacks are skipped and counted, never guessed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import mido

import profiles
from server.sound import model as sound

TICKS_PER_BEAT = 480
TEMPO_US_PER_BEAT = 500_000  # 120 bpm
TICKS_PER_S = TICKS_PER_BEAT * 1_000_000 / TEMPO_US_PER_BEAT  # 960
V_FF_M_S = 1.0
RANGE_DB = 40.0
MAX_NOTE_S = 4.0
PROGRAM = 14  # General MIDI "Tubular Bells": the nearest a generic synthesiser has


@dataclass(frozen=True)
class Note:
    """One strike as a MIDI note: times in ticks from the recording's start."""

    bell: int
    key: int
    velocity: int
    on_tick: int
    off_tick: int


@dataclass(frozen=True)
class ExportReport:
    """What an export wrote: strikes written, strikes skipped (their bell has no counterpart
    on the instrument) and those bells, the length (s), and for WAV the gain applied."""

    written: int
    skipped: int
    skipped_bells: tuple[int, ...]
    duration_s: float
    gain: float | None = None


def midi_velocity(velocity_m_s: float) -> int:
    """MIDI velocity (1–127) of an impact speed (m/s): linear in dB, 40 dB below 1 m/s → 1."""
    if velocity_m_s <= 0.0:
        return 1
    db = 20.0 * math.log10(velocity_m_s / V_FF_M_S)
    return int(min(127, max(1, round(1.0 + 126.0 * (db + RANGE_DB) / RANGE_DB))))


def _start(recording: Mapping[str, Any], strikes: Sequence[Mapping[str, Any]]) -> float:
    if recording.get("t0") is not None:
        return float(recording["t0"])
    return min((float(s["t"]) for s in strikes), default=0.0)


def notes(
    recording: Mapping[str, Any],
    strikes: Sequence[Mapping[str, Any]],
    instrument: profiles.Instrument,
) -> tuple[list[Note], list[int]]:
    """The notes of ``strikes`` in strike order (by time, then as given), and the bells of the
    strikes skipped because ``instrument`` has no such bell."""
    keys = {k["bell"]: int(k["key_midi"]) for k in profiles.keyboard(instrument)}
    t0 = _start(recording, strikes)
    order = sorted(range(len(strikes)), key=lambda i: float(strikes[i]["t"]))
    skipped = [int(strikes[i]["bell"]) for i in order if int(strikes[i]["bell"]) not in keys]
    kept = [strikes[i] for i in order if int(strikes[i]["bell"]) in keys]
    ticks = [max(0, round((float(s["t"]) - t0) * TICKS_PER_S)) for s in kept]
    next_on: dict[int, int] = {}
    ends = [0] * len(kept)
    factor = instrument.acoustics.resting_damping_factor
    ring = {b: sound.t60_s(instrument, b) for b in {int(s["bell"]) for s in kept}}
    for i in range(len(kept) - 1, -1, -1):
        bell = int(kept[i]["bell"])
        length = min(ring[bell] / (factor if kept[i].get("resting") else 1.0), MAX_NOTE_S)
        end = ticks[i] + round(length * TICKS_PER_S)
        if bell in next_on:
            end = min(end, next_on[bell])
        ends[i] = max(end, ticks[i] + 1)
        next_on[bell] = ticks[i]
    out = [
        Note(int(s["bell"]), keys[int(s["bell"])], midi_velocity(float(s["velocity_m_s"])), on, off)
        for s, on, off in zip(kept, ticks, ends, strict=True)
    ]
    return out, skipped


def to_midi(
    recording: Mapping[str, Any],
    strikes: Sequence[Mapping[str, Any]],
    instrument: profiles.Instrument,
) -> mido.MidiFile:
    """A one-track ``mido.MidiFile`` of the strikes (see the module docstring)."""
    played, _ = notes(recording, strikes, instrument)
    events: list[tuple[int, int, int, Any]] = []
    for i, n in enumerate(played):
        events.append((n.on_tick, 1, i, mido.Message("note_on", note=n.key, velocity=n.velocity)))
        events.append((n.off_tick, 0, i, mido.Message("note_off", note=n.key, velocity=0)))
    events.sort(key=lambda e: e[:3])
    track = mido.MidiTrack()
    title = recording.get("title") or f"recording {recording.get('id', '')}".strip()
    track.append(mido.MetaMessage("track_name", name=str(title), time=0))
    track.append(mido.MetaMessage("set_tempo", tempo=TEMPO_US_PER_BEAT, time=0))
    track.append(mido.Message("program_change", program=PROGRAM, time=0))
    now = 0
    for tick, _, _, msg in events:
        track.append(msg.copy(time=tick - now))
        now = tick
    track.append(mido.MetaMessage("end_of_track", time=0))
    midi = mido.MidiFile(type=0, ticks_per_beat=TICKS_PER_BEAT)
    midi.tracks.append(track)
    return midi


def write_midi(
    path: str | Path,
    recording: Mapping[str, Any],
    strikes: Sequence[Mapping[str, Any]],
    instrument: profiles.Instrument,
) -> ExportReport:
    """Write ``to_midi`` to ``path``."""
    played, skipped = notes(recording, strikes, instrument)
    to_midi(recording, strikes, instrument).save(str(path))
    end = max((n.off_tick for n in played), default=0) / TICKS_PER_S
    return ExportReport(len(played), len(skipped), tuple(sorted(set(skipped))), end)


def retarget(
    strikes: Sequence[Mapping[str, Any]],
    source: profiles.Instrument,
    target: profiles.Instrument,
    by: Literal["key", "note"] = "key",
) -> tuple[list[dict[str, Any]], list[int]]:
    """The strikes moved to ``target``'s bells with the same written key (or sounding note),
    contact times scaled by the bells' reference contacts; and the source bells skipped."""

    def index(inst: profiles.Instrument) -> dict[int, int]:
        if by == "key":
            return {int(k["bell"]): int(k["key_midi"]) for k in profiles.keyboard(inst)}
        return {b.bell: b.midi for b in inst.bells}

    src, dst = index(source), {v: k for k, v in index(target).items()}
    out: list[dict[str, Any]] = []
    skipped: list[int] = []
    for s in strikes:
        bell = int(s["bell"])
        there = dst.get(src[bell]) if bell in src else None
        if there is None:
            skipped.append(bell)
            continue
        moved = dict(s, bell=there)
        contact = float(s.get("contact_s") or 0.0)
        if contact > 0.0 and not s.get("resting"):
            moved["contact_s"] = contact * (
                sound.reference_contact_s(target, there) / sound.reference_contact_s(source, bell)
            )
        out.append(moved)
    return out, skipped


def to_wav(
    path: str | Path,
    strikes: Sequence[Mapping[str, Any]],
    instrument: profiles.Instrument,
    sample_rate: int = 48000,
    t0: float | None = None,
    source: profiles.Instrument | None = None,
    by: Literal["key", "note"] = "key",
    duration_s: float | None = None,
) -> ExportReport:
    """Render the strikes with ``server.sound.model`` and write a 16-bit WAV (peak at −1 dBFS).
    With ``source`` (the instrument they were played on) they are first moved onto
    ``instrument`` by ``retarget``; without it, strikes of bells ``instrument`` lacks are
    skipped. ``t0`` (engine s) is time 0 of the file, default the first strike."""
    if source is not None:
        kept, skipped = retarget(strikes, source, instrument, by)
    else:
        have = {b.bell for b in instrument.bells}
        kept = [dict(s) for s in strikes if int(s["bell"]) in have]
        skipped = [int(s["bell"]) for s in strikes if int(s["bell"]) not in have]
    samples = sound.render(kept, instrument, sample_rate, duration_s=duration_s, t0=t0)
    gain = sound.write_wav(path, samples, sample_rate)
    return ExportReport(
        len(kept), len(skipped), tuple(sorted(set(skipped))), samples.size / sample_rate, gain
    )
