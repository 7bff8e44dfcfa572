"""The bell sound model (SOUND.md), in numpy: the modes of one strike and a fast renderer.

One model, realised twice: here for rendering recordings to WAV, and in the browser's
AudioWorklet for live listening. The worklet must follow these formulas exactly.

The modes of a strike of bell B at impact speed v (m/s) with contact time τ (s)
-------------------------------------------------------------------------------
Profile data: ``acoustics.partials`` (name, ratio, top_octave_ratio, ratio_cents_per_octave,
level_db, slope_db_per_octave, t0_s, b, t60_min_s, beat_hz, doublet_db), ``acoustics``'s
t60_max_s, clang_db, clang_modes, clang_t60_s, the bell's ``note`` (MIDI m), ``sound.cents``
(c), ``sound.t60_s`` (per-partial T60 overrides) and ``sound.seed``.

- Strike note: f_s = 440 · 2^((m − 69)/12 + c/1200) Hz; o = log2(f_s / 440 Hz).
- Top octave: bell B is in the top octave when m_top − m < 12 (m_top: the instrument's highest
  bell by note, so the twelve highest semitones); there a partial uses ``top_octave_ratio`` when
  it has one. Elsewhere its ratio drifts with the bell's size: ratio · 2^(r_c · o / 1200),
  r_c = ``ratio_cents_per_octave`` (the upper partials of treble bells run flat of a bass
  bell's). Partial frequency f_p = ratio · f_s.
- Level (dB against the nominal): L_p = level_db + slope_db_per_octave · o.
- Decay: T60_p = t0_s · (f_s / 200 Hz)^(−b), replaced by ``sound.t60_s[name]`` when the bell
  gives one, then clipped to [t60_min_s, t60_max_s] (treble bells ring longer than the power
  law says). Amplitude decay rate α_p = ln(1000) / T60_p (1/s).
- The bell's draws (``bell_draws``): a numpy ``default_rng(seed)``, seed = ``sound.seed``, else
  1000 · m + B; in this order: for each partial with ``beat_hz`` two uniforms u₁, u₂ in [0, 1):
  its beat β = lo + (hi − lo) · u₁ (Hz, from ``beat_hz``) and its twin's depth
  d = lo + (hi − lo) · u₂ (dB, from ``doublet_db``); then for each of the K = ``clang_modes``
  clang modes k = 0..K−1 three uniforms: ratio CLANG_FROM · (CLANG_TO / CLANG_FROM)^((k + u₁)/K),
  level clang_db − 10 log10 K + CLANG_SPREAD_DB · (2u₂ − 1) dB against the nominal,
  T60 = clang_t60_s · (f_s / 200 Hz)^(−CLANG_B) · 2^(u₃ − 1/2), clipped to t60_max_s. Computed
  here and sent to the browser with the voices: the worklet does not draw.
- Modes: a partial without ``beat_hz`` is one mode at f_p; a doublet is two sharing the
  partial's level, with r = 10^(−d/20): f_p − β/2 at 1/(1 + r) of it and f_p + β/2 (its twin,
  named with a trailing "+") at r/(1 + r), d dB lower, both at α_p; in phase at the strike they
  sum to the partial's level, and beat at β, (1 + r)/(1 − r) deep. The clang modes ("clang1"...)
  follow the partials: the dense upper series above the double octave, fading in about a second.
- Brightness (the contact): a Hertzian impact pushes on the bell with a half-sine of length τ,
  whose spectrum is |cos(π x) / (1 − 4x²)|, x = f τ: flat, −3 dB at x = 0.6, a first notch at
  x = 1.5, then lobes under 1/(4x² − 1). The notches move with every strike (a real contact
  is not an exact half-sine), so the model takes the spectrum up to x = 1 and the lobes'
  envelope above, which meet there with the same slope: E(x) = cos(π x)/(1 − 4x²) (written
  (π/2) · sinc(1/2 − x) / (1 + 2x), sinc(y) = sin(π y)/(π y)) for x ≤ 1, 1/(4x² − 1) above.
  The level table holds the reference strike, at 1 m/s with the bell's own Hertzian contact
  τ_ref (``reference_contact_s``: 2.9432 · (m_ball² / k²)^(1/5), m_ball the crank and clapper
  seen at the ball, k the bell contact stiffness). A strike multiplies each mode by
  G(f) = E(f τ) / E(f τ_ref), so at 1 m/s with τ = τ_ref the table holds exactly. When τ is not
  a real impact (τ ≤ 0, or a resting strike, whose ``contact_s`` is the time until it was
  declared resting) the Hertzian τ = τ_ref · v^(−1/5) is used. Where f τ ≫ 1, E ∝ (f τ)^−2 ∝
  v^(2/5): a mode far above the contact's band grows as v^1.4, 2.4 dB more per doubling of
  speed than the modes under it (docs/sound.md, "Brightness").
- Amplitude (full scale 1): a = ``NOMINAL_AMPLITUDE`` (0.1) · (v / 1 m/s) · 10^(L/20) · G(f).
- Phase φ = 0 (a velocity impulse: each mode starts at zero displacement).
- Dropped: modes at or above 0.45 × the sample rate, then modes more than 60 dB below the
  strike's loudest remaining mode.

Sound of the strike, from its onset t_k: y(t) = Σ a · exp(−α (t − t_k)) · sin(2π f (t − t_k) + φ).

The strike transient ("splash"), added from the first sample at or after t_k
-------------------------------------------------------------------------------
The metallic hit: the contact's own burst, shorter and brighter for a harder, shorter contact.
- Length N = round(D · sample rate) samples, D = ``splash_s`` · τ / τ_ref clipped to
  [SPLASH_MIN_S, SPLASH_MAX_S] = [0.005, 0.05] s (τ as the strike's modes use it).
- Noise: seed = (65536 · bell + seq) mod 2³²; for n = 0..N−1, x = (seed · 0x9E3779B1 +
  n · 0x85EBCA77) mod 2³², hashed by lowbias32 (x ^= x >> 16; x *= 0x7feb352d; x ^= x >> 15;
  x *= 0x846ca68b; x ^= x >> 16, all mod 2³²); u_n = x / 2³¹ − 1 in [−1, 1).
- Band-pass: the RBJ cookbook band-pass biquad (0 dB peak) at f_c = min(1/τ, 0.45 · rate)
  (the top of the contact's band, where E has fallen to a third), Q = ``SPLASH_Q`` (0.7):
  w = 2π f_c / rate, α = sin(w) / (2Q), b = (α, 0, −α) / (1 + α),
  a = (1, −2 cos w, 1 − α) / (1 + α), from rest: z = biquad(u).
- Level: g = (a_nom / √2) · 10^(splash_db/20) / rms(z), a_nom the nominal partial's amplitude
  for this strike (its lower mode; the partial of highest level_db if none is "nominal").
  Splash s_n = g · (1 − n/N)² · z_n: the RMS of the burst before its envelope sits splash_db
  under the nominal's.

Resting clapper: while a clapper lies on its bell, every mode of that bell (this strike's and
the earlier strikes' still ringing) decays at α × ``resting_damping_factor``. A strike with
``resting`` true damps its bell from t_k + contact_s (the moment it was declared resting) until
the next strike of that bell (the clapper has left to strike again) or the end; ``render`` also
takes explicit (bell, from, to) intervals. Modes are linear: a later strike of a bell adds to
its ringing. A mode is culled once it is 80 dB below its level just after its last strike.

Rendering: a bell's modes share frequency and decay across strikes, so each is one complex
resonator X (value a · e^(iφ) at onset; output Im X; X ← X · e^((−α + 2πif)/rate) per sample).
Between events the output of all ringing resonators over a block of ``BLOCK`` samples is one
real matrix product (block states × a per-resonator table of e^(λk), k < BLOCK), so the cost is
a float32 GEMM, not a Python loop.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
import wave
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import profiles
from profiles.params import clapper_inertia
from profiles.schema import Partial

NOMINAL_AMPLITUDE = 0.1
"""Amplitude (full scale 1) of the nominal of a 1 m/s reference strike."""
SPLASH_Q = 0.7
SPLASH_MIN_S = 0.005
SPLASH_MAX_S = 0.05
CLANG_FROM = 8.6
"""The clang's lowest ratio to the strike note (just above the double octave, 8.02)."""
CLANG_TO = 20.0
CLANG_SPREAD_DB = 4.0
CLANG_B = 0.5
DROP_BELOW_DB = 60.0
CULL_DB = 80.0
NYQUIST_SHARE = 0.45
TOP_OCTAVE_SEMITONES = 12
BLOCK = 256
"""Samples per rendered block (columns of the per-resonator table)."""
CHUNK_BLOCKS = 32
"""Blocks per matrix product at most: culling runs at least every BLOCK·CHUNK_BLOCKS samples."""
_LN1000 = math.log(1000.0)

Damping = tuple[int, float, float]
"""A resting-clapper interval: (bell number, from s, to s), in the strikes' time base."""


@dataclass(frozen=True)
class Modes:
    """The modes of one strike: frequency (Hz), starting amplitude (full scale 1), amplitude decay
    rate (1/s, = ln(1000)/T60), starting phase (rad), and the partial each belongs to (a doublet's
    upper mode is named with a trailing "+")."""

    freq_hz: np.ndarray
    amp: np.ndarray
    decay_per_s: np.ndarray
    phase: np.ndarray
    names: tuple[str, ...]


@dataclass(frozen=True)
class BellDraws:
    """A bell's own draws from its seed: per doublet partial (beat Hz, twin's depth dB), and the
    clang's modes as (ratio to the strike note, level dB against the nominal, T60 s)."""

    doublets: dict[str, tuple[float, float]]
    clang: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class _BellTable:
    """Every candidate mode of one bell (before the per-strike amplitude drop)."""

    bell: int
    freq_hz: np.ndarray
    decay_per_s: np.ndarray
    level: np.ndarray  # linear, against the nominal, reference strike
    names: tuple[str, ...]
    nominal_level: float  # linear, the nominal partial's (lower) mode
    nominal_hz: float
    contact_ref_s: float


def strike_hz(instrument: profiles.Instrument, bell_number: int) -> float:
    """Strike note (Hz) of a bell, with its tuning in cents."""
    b = instrument.bells[instrument.bell_index(bell_number)]
    return float(440.0 * 2.0 ** ((b.midi - 69) / 12.0 + b.sound.cents / 1200.0))


def in_top_octave(instrument: profiles.Instrument, bell_number: int) -> bool:
    """Whether a bell is within the twelve highest semitones of the instrument (by note)."""
    b = instrument.bells[instrument.bell_index(bell_number)]
    top = max(x.midi for x in instrument.bells)
    return top - b.midi < TOP_OCTAVE_SEMITONES


def reference_contact_s(instrument: profiles.Instrument, bell_number: int) -> float:
    """The bell's Hertzian contact time (s) at 1 m/s: 2.9432 · (m_ball² / k²)^(1/5), with m_ball
    (kg) the crank and clapper inertia seen at the ball and k the bell contact stiffness."""
    b = instrument.bells[instrument.bell_index(bell_number)]
    c, k = b.clapper, b.crank
    inertia, _ = clapper_inertia(c.ball_kg, c.rod_kg, c.flight_kg, c.ball_arm_m, c.cable_arm_m)
    rho = k.clapper_arm_m / c.cable_arm_m
    m_ball = (k.inertia_kg_m2 + rho**2 * inertia) / (rho * c.ball_arm_m) ** 2
    stiffness = b.contacts.bell.stiffness
    return float(2.9432 * float(m_ball**2 / stiffness**2) ** 0.2)


def _partial_t60(p: Partial, bell: profiles.Bell, f_s: float, t60_max: float) -> float:
    t60 = bell.sound.t60_s.get(p.name, p.t0_s * (f_s / 200.0) ** (-p.b))
    return float(min(max(t60, p.t60_min_s), t60_max))


def t60_s(instrument: profiles.Instrument, bell_number: int, partial: str = "nominal") -> float:
    """T60 (s) of one partial of a bell: the bell's override or t0·(f_s/200)^-b, clipped to
    [t60_min_s, t60_max_s]."""
    bell = instrument.bells[instrument.bell_index(bell_number)]
    ac = instrument.acoustics
    p = next((p for p in ac.partials if p.name == partial), None)
    if p is None:
        raise KeyError(f"{instrument.id}: no partial {partial!r}")
    return _partial_t60(p, bell, strike_hz(instrument, bell_number), ac.t60_max_s)


def bell_seed(instrument: profiles.Instrument, bell_number: int) -> int:
    """The seed of a bell's draws: its ``sound.seed``, else 1000 · MIDI note + bell number."""
    b = instrument.bells[instrument.bell_index(bell_number)]
    return b.sound.seed if b.sound.seed is not None else 1000 * b.midi + b.bell


def bell_draws(instrument: profiles.Instrument, bell_number: int) -> BellDraws:
    """The bell's doublets and clang, drawn from its seed within the profile's ranges (the
    module docstring gives the order of the draws)."""
    ac = instrument.acoustics
    rng = np.random.default_rng(bell_seed(instrument, bell_number))
    doublets: dict[str, tuple[float, float]] = {}
    for p in ac.partials:
        if p.beat_hz is not None and p.doublet_db is not None:
            u1, u2 = rng.random(2)
            (b_lo, b_hi), (d_lo, d_hi) = p.beat_hz, p.doublet_db
            doublets[p.name] = (float(b_lo + (b_hi - b_lo) * u1), float(d_lo + (d_hi - d_lo) * u2))
    k_total = ac.clang_modes
    f_s = strike_hz(instrument, bell_number)
    clang = []
    for k in range(k_total):
        u1, u2, u3 = rng.random(3)
        ratio = CLANG_FROM * (CLANG_TO / CLANG_FROM) ** ((k + u1) / k_total)
        level = ac.clang_db - 10.0 * math.log10(k_total) + CLANG_SPREAD_DB * (2.0 * u2 - 1.0)
        t60 = ac.clang_t60_s * (f_s / 200.0) ** (-CLANG_B) * 2.0 ** (u3 - 0.5)
        clang.append((float(ratio), float(level), float(min(t60, ac.t60_max_s))))
    return BellDraws(doublets, tuple(clang))


VOICES_VERSION = 2
"""Version of the ``voices`` document's shape (the browser checks it)."""


def voices(instrument: profiles.Instrument) -> dict[str, Any]:
    """What the browser needs to compute every strike's modes itself (``web/js/bell_model.js``
    follows ``_bell_table``, ``_strike_amps`` and ``splash`` formula for formula): the
    instrument's acoustics, this module's constants, and per bell what is computed here rather
    than in JavaScript (the strike note with its cents, the top-octave rule, the Hertzian
    reference contact from the mechanics) and its T60 overrides. JSON-ready (plain numbers)."""
    ac = instrument.acoustics
    return {
        "version": VOICES_VERSION,
        "instrument": instrument.id,
        "name": instrument.name,
        "model": {
            "NOMINAL_AMPLITUDE": NOMINAL_AMPLITUDE,
            "SPLASH_Q": SPLASH_Q,
            "SPLASH_MIN_S": SPLASH_MIN_S,
            "SPLASH_MAX_S": SPLASH_MAX_S,
            "DROP_BELOW_DB": DROP_BELOW_DB,
            "CULL_DB": CULL_DB,
            "NYQUIST_SHARE": NYQUIST_SHARE,
            "TOP_OCTAVE_SEMITONES": TOP_OCTAVE_SEMITONES,
        },
        "acoustics": {
            "partials": [
                {
                    "name": p.name,
                    "ratio": p.ratio,
                    "top_octave_ratio": p.top_octave_ratio,
                    "ratio_cents_per_octave": p.ratio_cents_per_octave,
                    "level_db": p.level_db,
                    "slope_db_per_octave": p.slope_db_per_octave,
                    "t0_s": p.t0_s,
                    "b": p.b,
                    "t60_min_s": p.t60_min_s,
                }
                for p in ac.partials
            ],
            "t60_max_s": ac.t60_max_s,
            "splash_db": ac.splash_db,
            "splash_s": ac.splash_s,
            "resting_damping_factor": ac.resting_damping_factor,
        },
        "bells": [_voice(instrument, b) for b in instrument.bells],
    }


def _voice(instrument: profiles.Instrument, b: profiles.Bell) -> dict[str, Any]:
    draws = bell_draws(instrument, b.bell)
    return {
        "bell": b.bell,
        "note": b.note,
        "midi": b.midi,
        "strike_hz": strike_hz(instrument, b.bell),
        "top_octave": in_top_octave(instrument, b.bell),
        "reference_contact_s": reference_contact_s(instrument, b.bell),
        "t60_s": dict(b.sound.t60_s),
        "doublets": {name: list(d) for name, d in draws.doublets.items()},
        "clang": [list(c) for c in draws.clang],
    }


def _bell_table(
    instrument: profiles.Instrument, bell_number: int, sample_rate: float
) -> _BellTable:
    bell = instrument.bells[instrument.bell_index(bell_number)]
    ac = instrument.acoustics
    f_s = strike_hz(instrument, bell_number)
    top = in_top_octave(instrument, bell_number)
    octaves = math.log2(f_s / 440.0)
    draws = bell_draws(instrument, bell_number)
    freq: list[float] = []
    decay: list[float] = []
    level: list[float] = []
    names: list[str] = []
    nominal = max(ac.partials, key=lambda p: p.level_db)
    for p in ac.partials:
        if p.name == "nominal":
            nominal = p
    nominal_level, nominal_hz = 0.0, 0.0
    for p in ac.partials:
        if top and p.top_octave_ratio is not None:
            ratio = p.top_octave_ratio
        else:
            ratio = p.ratio * 2.0 ** (p.ratio_cents_per_octave * octaves / 1200.0)
        f = ratio * f_s
        lin = 10.0 ** ((p.level_db + p.slope_db_per_octave * octaves) / 20.0)
        alpha = _LN1000 / _partial_t60(p, bell, f_s, ac.t60_max_s)
        if p is nominal:
            nominal_level, nominal_hz = lin, f
        if p.name in draws.doublets:
            beat, depth = draws.doublets[p.name]
            freq += [f - beat / 2.0, f + beat / 2.0]
            twin = 10.0 ** (-depth / 20.0)
            level += [lin / (1.0 + twin), lin * twin / (1.0 + twin)]
            decay += [alpha, alpha]
            names += [p.name, p.name + "+"]
        else:
            freq.append(f)
            level.append(lin)
            decay.append(alpha)
            names.append(p.name)
    for k, (ratio, level_db, t60) in enumerate(draws.clang):
        freq.append(ratio * f_s)
        level.append(10.0 ** (level_db / 20.0))
        decay.append(_LN1000 / t60)
        names.append(f"clang{k + 1}")
    f_arr = np.array(freq)
    keep = f_arr < NYQUIST_SHARE * sample_rate
    return _BellTable(
        bell_number,
        f_arr[keep],
        np.array(decay)[keep],
        np.array(level)[keep],
        tuple(n for n, k in zip(names, keep, strict=True) if k),
        nominal_level,
        nominal_hz,
        reference_contact_s(instrument, bell_number),
    )


def contact_spectrum(f: np.ndarray | float, contact_s: float) -> np.ndarray:
    """E(f τ): the Hertzian half-sine's spectrum up to f τ = 1, its lobes' envelope above (the
    module docstring); 1 at f = 0."""
    x = np.asarray(f, dtype=np.float64) * contact_s
    d = 0.5 - x
    main = 0.5 * math.pi * np.sinc(d) / (1.0 + 2.0 * x)
    with np.errstate(divide="ignore"):
        lobes = 1.0 / np.maximum(4.0 * x * x - 1.0, 3.0)
    return np.asarray(np.where(x <= 1.0, main, lobes))


def strike_contact_s(
    table_contact_ref_s: float, velocity_m_s: float, contact_s: float, resting: bool
) -> float:
    """The contact time a strike's modes use: its own when it is a real impact, else the
    Hertzian τ_ref · v^(−1/5)."""
    v = max(float(velocity_m_s), 0.0)
    if contact_s > 0.0 and not resting:
        return float(contact_s)
    return float(table_contact_ref_s * max(v, 1e-6) ** -0.2)


def _strike_amps(
    table: _BellTable, velocity_m_s: float, contact_s: float, resting: bool
) -> tuple[np.ndarray, float, float]:
    """Amplitudes of every candidate mode (0 where dropped), the nominal's amplitude and the
    contact time used."""
    v = max(float(velocity_m_s), 0.0)
    tau_ref = table.contact_ref_s
    tau = strike_contact_s(tau_ref, v, contact_s, resting)
    gain = NOMINAL_AMPLITUDE * v
    amps = (
        gain
        * table.level
        * (contact_spectrum(table.freq_hz, tau) / contact_spectrum(table.freq_hz, tau_ref))
    )
    a_nom = float(
        gain
        * table.nominal_level
        * contact_spectrum(table.nominal_hz, tau)
        / contact_spectrum(table.nominal_hz, tau_ref)
    )
    if amps.size:
        amps = np.where(amps >= amps.max() * 10.0 ** (-DROP_BELOW_DB / 20.0), amps, 0.0)
    return amps, a_nom, tau


def modes_for(
    instrument: profiles.Instrument,
    bell_number: int,
    velocity_m_s: float,
    contact_s: float,
    sample_rate: float = 48000.0,
    resting: bool = False,
) -> Modes:
    """The modes of one strike of ``bell_number`` at ``velocity_m_s`` (m/s) with contact
    ``contact_s`` (s); see the module docstring for every formula."""
    table = _bell_table(instrument, bell_number, sample_rate)
    amps, _, _ = _strike_amps(table, velocity_m_s, contact_s, resting)
    on = amps > 0.0
    return Modes(
        table.freq_hz[on],
        amps[on],
        table.decay_per_s[on],
        np.zeros(int(on.sum())),
        tuple(n for n, k in zip(table.names, on, strict=True) if k),
    )


def _lowbias32(x: np.ndarray) -> np.ndarray:
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return np.asarray(x ^ (x >> np.uint32(16)), dtype=np.uint32)


def splash(
    instrument: profiles.Instrument,
    bell_number: int,
    seq: int,
    nominal_amp: float,
    contact_s: float,
    sample_rate: float = 48000.0,
) -> np.ndarray:
    """The strike transient of one strike (float64, full scale 1) whose contact lasted
    ``contact_s``: deterministic in bell and ``seq``; its RMS before the envelope is
    ``splash_db`` under a sine of ``nominal_amp``."""
    # (imported here: scipy.signal takes about a second to import, and the server imports this
    # module at start for ``voices``)
    from scipy.signal import lfilter  # type: ignore[import-untyped]

    ac = instrument.acoustics
    ratio = contact_s / reference_contact_s(instrument, bell_number)
    n = max(1, round(min(max(ac.splash_s * ratio, SPLASH_MIN_S), SPLASH_MAX_S) * sample_rate))
    seed = np.array([(65536 * bell_number + seq) % 2**32], dtype=np.uint32)
    idx = np.arange(n, dtype=np.uint32)
    x = _lowbias32(seed * np.uint32(0x9E3779B1) + idx * np.uint32(0x85EBCA77))
    u = x.astype(np.float64) / 2.0**31 - 1.0
    w = 2.0 * math.pi * min(1.0 / contact_s, NYQUIST_SHARE * sample_rate) / sample_rate
    alpha = math.sin(w) / (2.0 * SPLASH_Q)
    a0 = 1.0 + alpha
    z = np.asarray(
        lfilter(
            [alpha / a0, 0.0, -alpha / a0], [1.0, -2.0 * math.cos(w) / a0, (1.0 - alpha) / a0], u
        )
    )
    rms = float(np.sqrt(np.mean(z * z)))
    if rms == 0.0:
        return np.zeros(n)
    g = nominal_amp / math.sqrt(2.0) * 10.0 ** (ac.splash_db / 20.0) / rms
    env = (1.0 - np.arange(n) / n) ** 2
    return np.asarray(g * env * z)


@dataclass
class _Strike:
    bell: int
    seq: int
    t: float
    velocity_m_s: float
    contact_s: float
    resting: bool


def _parse(strikes: Iterable[Mapping[str, Any]]) -> list[_Strike]:
    out = [
        _Strike(
            int(s["bell"]),
            int(s.get("seq", i + 1)),
            float(s["t"]),
            float(s["velocity_m_s"]),
            float(s.get("contact_s") or 0.0),
            bool(s.get("resting", False)),
        )
        for i, s in enumerate(strikes)
    ]
    out.sort(key=lambda s: s.t)
    return out


def _intervals(
    strikes: list[_Strike], extra: Sequence[Damping], end_s: float
) -> dict[int, list[tuple[float, float]]]:
    """Merged resting-clapper intervals per bell (times relative to t0)."""
    raw: dict[int, list[tuple[float, float]]] = {}
    by_bell: dict[int, list[_Strike]] = {}
    for s in strikes:
        by_bell.setdefault(s.bell, []).append(s)
    for bell, seq in by_bell.items():
        for i, s in enumerate(seq):
            if s.resting:
                stop = seq[i + 1].t if i + 1 < len(seq) else end_s
                raw.setdefault(bell, []).append((s.t + max(s.contact_s, 0.0), stop))
    for bell, lo, hi in extra:
        raw.setdefault(int(bell), []).append((float(lo), float(hi)))
    merged: dict[int, list[tuple[float, float]]] = {}
    for bell, spans in raw.items():
        out: list[tuple[float, float]] = []
        for lo, hi in sorted(s for s in spans if s[1] > s[0]):
            if out and lo <= out[-1][1]:
                out[-1] = (out[-1][0], max(out[-1][1], hi))
            else:
                out.append((lo, hi))
        merged[bell] = out
    return merged


@functools.cache
def _blas_controller() -> Any:
    try:
        from threadpoolctl import ThreadpoolController  # type: ignore[import-untyped]
    except ImportError:
        return None
    return ThreadpoolController()


def _one_blas_thread() -> contextlib.AbstractContextManager[Any]:
    """Render on one core: small products gain little from BLAS threads, and threads that
    spin against a busy core (the engine's, another render's) run several times slower.
    Without the optional ``threadpoolctl`` BLAS keeps its own thread count."""
    controller = _blas_controller()
    if controller is None:
        return contextlib.nullcontext()
    limiter: contextlib.AbstractContextManager[Any] = controller.limit(limits=1, user_api="blas")
    return limiter


class _Bank:
    """Every struck bell's resonators, their block tables for both damping states, and state."""

    def __init__(self, tables: list[_BellTable], factor: float, sample_rate: float) -> None:
        self.offset: dict[int, int] = {}
        n = 0
        for t in tables:
            self.offset[t.bell] = n
            n += t.freq_hz.size
        freq = np.concatenate([t.freq_hz for t in tables]) if tables else np.zeros(0)
        alpha = np.concatenate([t.decay_per_s for t in tables]) if tables else np.zeros(0)
        self.lam = [
            (-alpha + 2j * math.pi * freq) / sample_rate,
            (-alpha * factor + 2j * math.pi * freq) / sample_rate,
        ]
        k = np.arange(BLOCK)
        j = np.arange(CHUNK_BLOCKS) * BLOCK
        self.p_im: list[np.ndarray] = []
        self.p_re: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        for lam in self.lam:
            p = np.exp(lam[:, None] * k[None, :])
            self.p_im.append(p.imag.astype(np.float32))
            self.p_re.append(p.real.astype(np.float32))
            self.q.append(np.exp(lam[:, None] * j[None, :]))
        self.state = np.zeros(n, dtype=np.int8)  # 0 ringing freely, 1 damped
        self.x = np.zeros(n, dtype=np.complex128)
        self.peak = np.zeros(n)
        self.active = np.zeros(n, dtype=bool)
        self._matrix: np.ndarray | None = None
        self._index = np.zeros(0, dtype=np.int64)

    def lam_now(self, idx: np.ndarray) -> np.ndarray:
        return np.asarray(np.where(self.state[idx] == 1, self.lam[1][idx], self.lam[0][idx]))

    def changed(self) -> None:
        self._matrix = None

    def render(self, out: np.ndarray, start: int, stop: int) -> None:
        """Add the ringing resonators into ``out[start:stop]`` and advance their state."""
        while start < stop:
            if self._matrix is None:
                self._index = np.flatnonzero(self.active)
                idx, st = self._index, self.state[self._index][:, None]
                p_im = np.where(st == 1, self.p_im[1][idx], self.p_im[0][idx])
                p_re = np.where(st == 1, self.p_re[1][idx], self.p_re[0][idx])
                self._matrix = np.ascontiguousarray(np.concatenate([p_im, p_re]))
            idx = self._index
            if idx.size == 0:
                return
            length = min(stop - start, BLOCK * CHUNK_BLOCKS)
            blocks = -(-length // BLOCK)
            st = self.state[idx][:, None]
            q = np.where(st == 1, self.q[1][idx, :blocks], self.q[0][idx, :blocks])
            s = (self.x[idx][:, None] * q).T
            states = np.concatenate([s.real, s.imag], axis=1).astype(np.float32)
            out[start : start + length] += (states @ self._matrix).ravel()[:length]
            self.x[idx] *= np.exp(self.lam_now(idx) * length)
            start += length
            faded = np.abs(self.x[idx]) < self.peak[idx] * 10.0 ** (-CULL_DB / 20.0)
            if faded.any():
                gone = idx[faded]
                self.active[gone] = False
                self.x[gone] = 0.0
                self.changed()


def render(
    strikes: Iterable[Mapping[str, Any]],
    instrument: profiles.Instrument,
    sample_rate: int = 48000,
    duration_s: float | None = None,
    dampings: Sequence[Damping] | None = None,
    t0: float | None = None,
) -> np.ndarray:
    """Mono float32 samples of ``strikes`` (strike messages: bell, t, velocity_m_s, contact_s,
    resting, seq) on ``instrument``. Time 0 is ``t0`` (engine s; default the first strike);
    strikes before it are not rendered. ``duration_s`` defaults to the last strike's ring-out:
    until every mode of every strike is 60 dB below that strike's loudest mode. ``dampings``
    adds (bell, from, to) resting-clapper intervals in engine time. Unknown bells raise
    ``profiles.ProfileError``."""
    sr = float(sample_rate)
    parsed = _parse(strikes)
    origin = t0 if t0 is not None else (parsed[0].t if parsed else 0.0)
    for s in parsed:
        s.t -= origin
    parsed = [s for s in parsed if s.t >= 0.0]
    tables = {b: _bell_table(instrument, b, sr) for b in sorted({s.bell for s in parsed})}
    amps = [_strike_amps(tables[s.bell], s.velocity_m_s, s.contact_s, s.resting) for s in parsed]
    if duration_s is None:
        end = 0.0
        for s, (a, _, _) in zip(parsed, amps, strict=True):
            live = a > 0.0
            tail = np.log(a[live] * 1000.0 / a.max()) / tables[s.bell].decay_per_s[live]
            end = max(end, s.t + max(float(np.max(tail, initial=0.0)), 0.05))
        duration_s = end
    n_total = max(0, math.ceil(duration_s * sr))
    out = np.zeros(n_total, dtype=np.float32)
    shifted = [(b, lo - origin, hi - origin) for b, lo, hi in (dampings or [])]
    spans = _intervals(parsed, shifted, duration_s)
    bank = _Bank(list(tables.values()), instrument.acoustics.resting_damping_factor, sr)
    # events: (sample, order, payload): damping changes (order 0) before strikes (order 1)
    events: list[tuple[int, int, int, int]] = []
    for bell, ranges in spans.items():
        if bell not in tables:
            continue
        for lo, hi in ranges:
            on, off = max(0, math.ceil(lo * sr)), max(0, math.ceil(hi * sr))
            if on < off:  # (one within a sample would sort as "off, on": damped for good)
                events.append((on, 0, bell, 1))
                events.append((off, 0, bell, 0))
    for k, s in enumerate(parsed):
        events.append((math.ceil(s.t * sr), 1, k, 0))
    events.sort()
    with _one_blas_thread():
        _play(events, parsed, amps, tables, bank, out, instrument, sr)
    return out


def _play(
    events: list[tuple[int, int, int, int]],
    parsed: list[_Strike],
    amps: list[tuple[np.ndarray, float, float]],
    tables: dict[int, _BellTable],
    bank: _Bank,
    out: np.ndarray,
    instrument: profiles.Instrument,
    sr: float,
) -> None:
    n_total = out.size
    now = 0
    for n, order, what, damped in events:
        if n >= n_total:
            break
        bank.render(out, now, n)
        now = n
        if order == 0:
            lo = bank.offset[what]
            hi = lo + tables[what].freq_hz.size
            bank.state[lo:hi] = damped
            bank.changed()
            continue
        s = parsed[what]
        a, a_nom, tau = amps[what]
        lo = bank.offset[s.bell]
        ringing = np.flatnonzero(a > 0.0)
        idx = lo + ringing
        bank.x[idx] += a[ringing] * np.exp(bank.lam_now(idx) * (n - s.t * sr))
        bank.peak[idx] = np.abs(bank.x[idx])
        if not bank.active[idx].all():
            bank.active[idx] = True
            bank.changed()
        burst = splash(instrument, s.bell, s.seq, a_nom, tau, sr)
        m = min(burst.size, n_total - n)
        out[n : n + m] += burst[:m].astype(np.float32)
    bank.render(out, now, n_total)


def write_wav(
    path: str | Path, samples: np.ndarray, sample_rate: int, peak_dbfs: float = -1.0
) -> float:
    """Write mono 16-bit PCM, peak-normalised to ``peak_dbfs`` (so nothing clips; a silent
    render is written as is). Returns the gain applied."""
    x = np.asarray(samples, dtype=np.float64).ravel()
    peak = float(np.max(np.abs(x), initial=0.0))
    gain = 10.0 ** (peak_dbfs / 20.0) / peak if peak > 0.0 else 1.0
    pcm = np.round(np.clip(x * gain, -1.0, 1.0) * 32767.0).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(int(sample_rate))
        w.writeframes(pcm.tobytes())
    return gain


def synthetic_playing(
    instrument: profiles.Instrument,
    seconds: float = 60.0,
    strikes_per_s: float = 2.0,
    seed: int = 1,
) -> list[dict[str, Any]]:
    """Strike messages of a made-up performance: random bells at ``strikes_per_s``, speeds
    0.1–1 m/s with Hertzian contacts, one strike in ten resting."""
    rng = np.random.default_rng(seed)
    n = max(1, round(seconds * strikes_per_s))
    times = np.sort(rng.uniform(0.0, seconds, n))
    bells = rng.choice([b.bell for b in instrument.bells], n)
    speeds = rng.uniform(0.1, 1.0, n)
    refs = {b.bell: reference_contact_s(instrument, b.bell) for b in instrument.bells}
    return [
        {
            "type": "strike",
            "seq": i + 1,
            "bell": int(b),
            "t": float(t),
            "velocity_m_s": float(v),
            "contact_s": refs[int(b)] * float(v) ** -0.2,
            "still_moving": False,
            "resting": bool(rng.random() < 0.1),
        }
        for i, (t, b, v) in enumerate(zip(times, bells, speeds, strict=True))
    ]


def realtime_factor(
    instrument: profiles.Instrument,
    seconds: float = 60.0,
    clock: Callable[[], float] = time.perf_counter,
) -> float:
    """Audio seconds rendered per second of ``clock`` (wall time; ``time.process_time`` for
    CPU time, which other tenants of a busy machine do not inflate) for ``seconds`` of
    synthetic playing (2 strikes/s over every bell), at 48 kHz."""
    strikes = synthetic_playing(instrument, seconds)
    start = clock()
    render(strikes, instrument, 48000, duration_s=seconds, t0=0.0)
    return seconds / (clock() - start)
