"""Measure rendered strikes the way ``../shared/SOUND.md`` measured the real bells: the table of
docs/sound.md ("Against the real bells"), and its spectrograms.

::

    python -m server.sound.survey [--profile canberra] [--json] [--spectrograms DIR]

Every figure comes from audio, not from the model's parameters: each strike is rendered by
``render`` (``server.sound.model.render`` of one strike at t = 0 with its Hertzian contact, 48 kHz:
what ``carillon sound render`` writes), and measured with numpy FFTs. The same functions measure
what the tests over ``carillon sound render`` assert. Only ``server.sound.model.render``,
``strike_hz``, ``modes_for`` and ``profiles.load`` are used, so this file also measures an
earlier version of the model (copied into that version's tree): the "before" column.

Measures (f_s the strike note, the nominal at 2 f_s; a partial's band is ±max(3 Hz, 0.6 %) of
its frequency on a long FFT, ±max(25 Hz, 3 %) on short windows):
- ``nominal_beat_db``: peak-to-peak (dB) of the nominal's band envelope about its exponential
  (log-linear) fit over 0.3–3 s (a band of a few hertz takes ~0.2 s to settle after the
  onset); ``partial_beats``: the same for each other partial over 0.2–5 s, with the strongest
  slow (< 3 Hz) component of the residual as the rate.
- ``peaks_40db``: local maxima of the first second's spectrum (Hann, 1 Hz bins) within 40 dB of
  the strongest, at least 3 Hz apart and standing 6 dB over the spectrum within ±10 Hz.
- ``clang_db``: energy above 8.6 f_s against the nominal's, 0.05–0.25 s; ``clang_fall_s``: how
  long the energy above 8.6 f_s (50 ms frames) takes to fall 20 dB from its 0.05–0.1 s level.
- ``outside_db``: energy of the first 40 ms outside every partial's band, against the nominal's.
- ``early_centroid``: power-weighted spectral centroid over 0–0.1 s (Hann) / the nominal
  (``late_centroid``: over 0.5–1.5 s).
- levels (dB against the nominal, band energies over 0.05–0.25 s) and T60 (s, log-linear fit of
  the band envelope from 0.2 s over up to 30 dB of decay, a 6 s render; the G#3 hum's from a
  40 s one) of each partial; measured ratios (peak of the long FFT / f_s).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import profiles
from server.sound import model as sound

SR = 48000
CLANG_ABOVE = 8.6
# Canberra's bells nearest the measured ones (G3 is missing at Canberra: G#3)
MEASURED = {"G3": 2, "C4": 6, "C5": 18, "C6": 30, "C7": 42, "C8": 54}
LOW_TO_A5 = tuple(range(2, 28))


def render(
    instrument: profiles.Instrument, bell: int, velocity_m_s: float = 1.0, seconds: float = 4.0
) -> np.ndarray:
    """One strike at t = 0, Hertzian contact (``contact_s`` 0), 48 kHz, float64."""
    s = {
        "type": "strike",
        "seq": 1,
        "bell": bell,
        "t": 0.0,
        "velocity_m_s": velocity_m_s,
        "contact_s": 0.0,
        "still_moving": False,
        "resting": False,
    }
    return sound.render([s], instrument, SR, duration_s=seconds, t0=0.0).astype(np.float64)


def partial_hz(instrument: profiles.Instrument, bell: int) -> dict[str, float]:
    """Each partial's frequency (Hz: a doublet's mean) from the model's own modes at 1 m/s."""
    m = sound.modes_for(instrument, bell, 1.0, 0.0, SR)
    out: dict[str, list[float]] = {}
    for name, f in zip(m.names, m.freq_hz, strict=True):
        if name.startswith("clang"):
            continue
        out.setdefault(name.rstrip("+"), []).append(float(f))
    return {k: float(np.mean(v)) for k, v in out.items()}


def envelope(y: np.ndarray, f_hz: float, half_hz: float) -> np.ndarray:
    """|analytic signal| of ``y`` in a Hann-shaped band of ±``half_hz`` around ``f_hz``."""
    spec = np.fft.fft(y)
    f = np.fft.fftfreq(y.size, 1.0 / SR)
    x = np.clip(np.abs(f - f_hz) / half_hz, 0.0, 1.0)
    mask = np.where(f > 0, 0.5 + 0.5 * np.cos(np.pi * x), 0.0)
    return np.asarray(np.abs(np.fft.ifft(2.0 * spec * mask)))


def _band_half(f_hz: float) -> float:
    return max(3.0, 0.006 * f_hz)


def _short_half(f_hz: float) -> float:  # a band on a 0.2 s window
    return max(25.0, 0.03 * f_hz)


def _early_half(f_hz: float) -> float:  # a band on the first 40 ms
    return max(50.0, 0.03 * f_hz)


def beat_about_fit(
    y: np.ndarray, f_hz: float, t_from: float = 0.1, t_to: float = 1.5, within_db: float = 50.0
) -> tuple[float, float]:
    """(peak-to-peak dB of the band envelope about its exponential fit, the residual's strongest
    component under 3 Hz in Hz) over [t_from, t_to), cut where the envelope has first fallen
    ``within_db`` under its level at ``t_from``."""
    env = envelope(y, f_hz, max(2.0, _band_half(f_hz)))
    t = np.arange(env.size) / SR
    start = int(t_from * SR)
    gone = np.flatnonzero(env[start:] < env[start] * 10.0 ** (-within_db / 20.0))
    if gone.size:
        t_to = min(t_to, t_from + gone[0] / SR)
    sel = (t >= t_from) & (t < t_to)
    db = 20.0 * np.log10(env[sel] + 1e-30)
    resid = db - np.polyval(np.polyfit(t[sel], db, 1), t[sel])
    spec = np.abs(np.fft.rfft((resid - resid.mean()) * np.hanning(resid.size), 8 * resid.size))
    freq = np.fft.rfftfreq(8 * resid.size, 1.0 / SR)
    slow = (freq > 0.05) & (freq < 3.0)
    rate = float(freq[slow][np.argmax(spec[slow])]) if slow.any() else 0.0
    return float(resid.max() - resid.min()), rate


def _spectrum(
    y: np.ndarray, t_from: float, t_to: float, pad: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    seg = y[int(t_from * SR) : int(t_to * SR)]
    n = pad * seg.size
    mag = np.abs(np.fft.rfft(seg * np.hanning(seg.size), n))
    return np.fft.rfftfreq(n, 1.0 / SR), mag


def band_energy(freq: np.ndarray, mag: np.ndarray, lo: float, hi: float) -> float:
    sel = (freq >= lo) & (freq < hi)
    return float(np.sum(mag[sel] ** 2))


def level_db(
    y: np.ndarray, f_hz: float, nominal_hz: float, t_from: float = 0.05, t_to: float = 0.25
) -> float:
    """A partial's band energy against the nominal's (dB) over [t_from, t_to)."""
    freq, mag = _spectrum(y, t_from, t_to, 4)
    e = band_energy(freq, mag, f_hz - _short_half(f_hz), f_hz + _short_half(f_hz))
    e_nom = band_energy(
        freq, mag, nominal_hz - _short_half(nominal_hz), nominal_hz + _short_half(nominal_hz)
    )
    return 10.0 * math.log10(max(e, 1e-300) / e_nom)


def t60_of(y: np.ndarray, f_hz: float, t_from: float = 0.2) -> float | None:
    """T60 (s) from a log-linear fit of the band envelope from ``t_from`` over up to 30 dB of
    decay (or the end); None when it decays by less than 3 dB."""
    env = envelope(y, f_hz, max(2.0, _band_half(f_hz)))
    t = np.arange(env.size) / SR
    db = 20.0 * np.log10(env + 1e-30)
    start = int(t_from * SR)
    top = float(np.max(db[start : start + SR // 10]))
    below = np.flatnonzero(db[start:] < top - 30.0)
    stop = start + (int(below[0]) if below.size else env.size - start - SR // 20)
    if stop - start < SR // 5:
        return None
    slope = float(np.polyfit(t[start:stop], db[start:stop], 1)[0])
    if slope >= 0.0 or -slope * (t[stop] - t[start]) < 3.0:
        return None
    return -60.0 / slope


def peak_ratio(y: np.ndarray, f_hz: float, f_s: float) -> float:
    """The strongest peak within ±1.5 % of ``f_hz`` on the whole render's FFT, over f_s."""
    freq, mag = _spectrum(y, 0.0, y.size / SR, 2)
    sel = np.abs(freq - f_hz) <= 0.015 * f_hz
    return float(freq[sel][np.argmax(mag[sel])] / f_s)


def clang(y: np.ndarray, f_s: float, nominal_hz: float) -> tuple[float, float | None]:
    """(energy above 8.6 f_s against the nominal's over 0.05–0.25 s in dB, seconds for the
    energy above 8.6 f_s to fall 20 dB from its 0.05–0.1 s level, None if it never does)."""
    freq, mag = _spectrum(y, 0.05, 0.25, 4)
    half = max(25.0, 0.03 * nominal_hz)
    e_nom = band_energy(freq, mag, nominal_hz - half, nominal_hz + half)
    e_up = band_energy(freq, mag, CLANG_ABOVE * f_s, SR / 2)
    frame = int(0.05 * SR)
    energies = []
    for k in range(1, y.size // frame):
        seg = y[k * frame : (k + 1) * frame]
        f, m = np.fft.rfftfreq(seg.size, 1.0 / SR), np.abs(np.fft.rfft(seg * np.hanning(seg.size)))
        energies.append(band_energy(f, m, CLANG_ABOVE * f_s, SR / 2))
    fall = None
    if energies and energies[0] > 0.0:
        under = [i for i, e in enumerate(energies) if e < energies[0] * 0.01]
        fall = (under[0] * frame) / SR if under else None
    return 10.0 * math.log10(max(e_up, 1e-300) / e_nom), fall


def clang_early_db(y: np.ndarray, f_s: float, nominal_hz: float, seconds: float = 0.04) -> float:
    """Energy above 8.6 f_s against the nominal's band over the first ``seconds`` (dB)."""
    freq, mag = _spectrum(y, 0.0, seconds, 8)
    half = max(50.0, 0.03 * nominal_hz)
    e_nom = band_energy(freq, mag, nominal_hz - half, nominal_hz + half)
    return 10.0 * math.log10(max(band_energy(freq, mag, CLANG_ABOVE * f_s, SR / 2), 1e-300) / e_nom)


def outside_db(
    y: np.ndarray, partials: Sequence[float], nominal_hz: float, seconds: float = 0.04
) -> float:
    """Energy of the first ``seconds`` outside every partial's band (±max(50 Hz, 3 %)), against
    the nominal band's (dB)."""
    freq, mag = _spectrum(y, 0.0, seconds, 8)
    inside = np.zeros(freq.size, dtype=bool)
    for f in partials:
        inside |= np.abs(freq - f) < _early_half(f)
    e_nom = band_energy(
        freq, mag, nominal_hz - _early_half(nominal_hz), nominal_hz + _early_half(nominal_hz)
    )
    return 10.0 * math.log10(max(float(np.sum(mag[~inside] ** 2)), 1e-300) / e_nom)


def centroid_ratio(
    y: np.ndarray, nominal_hz: float, t_from: float = 0.0, t_to: float = 0.1
) -> float:
    """Power-weighted spectral centroid over [t_from, t_to) (Hann) over the nominal."""
    freq, mag = _spectrum(y, t_from, t_to, 4)
    return float(np.sum(freq * mag**2) / np.sum(mag**2) / nominal_hz)


def peaks_40db(y: np.ndarray) -> int:
    """Spectral peaks of the first second within 40 dB of the strongest (module docstring)."""
    from scipy.signal import find_peaks  # type: ignore[import-untyped]

    freq, mag = _spectrum(y, 0.0, 1.0, 1)
    db = 20.0 * np.log10(mag + 1e-30)
    found, _ = find_peaks(db, height=db.max() - 40.0, distance=3, prominence=6.0, wlen=21)
    return int(found.size)


def survey(instrument: profiles.Instrument) -> dict[str, Any]:
    """Every figure of docs/sound.md's table for ``instrument`` (1 m/s unless said)."""
    out: dict[str, Any] = {"instrument": instrument.id, "bells": {}}
    for label, bell in MEASURED.items():
        if bell > len(instrument.bells):
            continue
        y = render(instrument, bell, 1.0, 6.0)
        f_s = sound.strike_hz(instrument, bell)
        hz = partial_hz(instrument, bell)
        nominal = hz["nominal"]
        row: dict[str, Any] = {"bell": bell, "note": label, "strike_hz": f_s}
        row["nominal_beat_db"], _ = beat_about_fit(y, nominal, 0.3, 3.0)
        beats = {}
        for name, f in hz.items():
            if name in ("nominal",) or f >= 0.45 * SR:
                continue
            depth, rate = beat_about_fit(y, f, 0.2, 5.0)
            beats[name] = (depth, rate)
        row["partial_beats"] = beats
        row["clang_db"], row["clang_fall_s"] = clang(y, f_s, nominal)
        row["clang_early_db"] = clang_early_db(y, f_s, nominal)
        row["outside_db"] = outside_db(y, list(hz.values()), nominal)
        row["early_centroid"] = centroid_ratio(y, nominal)
        row["late_centroid"] = centroid_ratio(y, nominal, 0.5, 1.5)
        row["levels_db"] = {n: level_db(y, f, nominal) for n, f in hz.items() if f < 0.45 * SR}
        row["t60_s"] = {n: t60_of(y, f) for n, f in hz.items() if f < 0.45 * SR}
        row["ratios"] = {n: peak_ratio(y, f, f_s) for n, f in hz.items() if f < 0.45 * SR}
        out["bells"][label] = row
    g3 = MEASURED["G3"]  # the hum rings for a minute and more: a longer render
    out["hum_t60_g3_s"] = t60_of(
        render(instrument, g3, 1.0, 40.0), partial_hz(instrument, g3)["hum"], 0.5
    )
    out["peaks_40db"] = {
        b: peaks_40db(render(instrument, b, 1.0, 1.0))
        for b in LOW_TO_A5
        if b <= len(instrument.bells)
    }
    b6 = MEASURED["C4"]
    hz6 = partial_hz(instrument, b6)
    soft, hard = render(instrument, b6, 0.3, 2.0), render(instrument, b6, 2.0, 2.0)
    out["octave_nominal_soft_db"] = level_db(soft, hz6["octave_nominal"], hz6["nominal"])
    out["octave_nominal_hard_db"] = level_db(hard, hz6["octave_nominal"], hz6["nominal"])
    return out


def spectrograms(
    instrument: profiles.Instrument,
    folder: Path,
    bells: Sequence[int] = (1, 28, 50),
    velocities: Sequence[float] = (0.3, 2.0),
    seconds: float = 1.5,
) -> list[Path]:
    """One PNG per bell: its spectrogram at each velocity, side by side (dB against the
    loudest of the pair)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.signal import spectrogram

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for bell in bells:
        b = instrument.bells[instrument.bell_index(bell)]
        fig, axes = plt.subplots(1, len(velocities), figsize=(10, 4), sharey=True)
        images = []
        top = -np.inf
        for v in velocities:
            y = render(instrument, bell, v, seconds)
            f, t, sxx = spectrogram(y, SR, window="hann", nperseg=1024, noverlap=896)
            db = 10.0 * np.log10(sxx + 1e-20)
            top = max(top, float(db.max()))
            images.append((v, f, t, db))
        for ax, (v, f, t, db) in zip(np.atleast_1d(axes), images, strict=True):
            mesh = ax.pcolormesh(
                t, f / 1000.0, db, shading="auto", cmap="magma", vmin=top - 80.0, vmax=top
            )
            ax.set_ylim(0, min(16.0, 24.0 * sound.strike_hz(instrument, bell) / 1000.0))
            ax.set_xlabel("s")
            ax.set_title(f"bell {bell} ({b.note}) at {v:g} m/s")
        np.atleast_1d(axes)[0].set_ylabel("kHz")
        fig.colorbar(mesh, ax=axes, label="dB")
        path = folder / f"spectrogram_bell{bell}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


# ../shared/SOUND.md, "Measured on a real carillon": ratios to the strike note
REAL_RATIOS = {
    "C6": {"superquint": 2.978, "octave_nominal": 4.080, "upper_sixth": 6.516},
    "C7": {"superquint": 2.942, "octave_nominal": 3.954},
}


def _span(values: Sequence[float], fmt: str = ".0f") -> str:
    lo, hi = min(values), max(values)
    return format(lo, fmt) if format(lo, fmt) == format(hi, fmt) else f"{lo:{fmt}} to {hi:{fmt}}"


def compare(before: dict[str, Any], after: dict[str, Any]) -> str:
    """The "before (measured here)" and "after" cells of docs/sound.md's table, as markdown
    rows: what, before, after."""
    b, a = before["bells"], after["bells"]
    rows = []

    def beats(d: dict[str, Any]) -> str:
        nominal = _span([r["nominal_beat_db"] for r in d.values()], ".1f")
        depths = [
            v[0]
            for r in d.values()
            for n, v in r["partial_beats"].items()
            if n in ("hum", "prime", "tierce", "superquint", "octave_nominal") and 1.0 < v[0] < 60.0
        ]
        rates = [
            v[1]
            for r in d.values()
            for n, v in r["partial_beats"].items()
            if n in ("hum", "prime", "tierce", "superquint", "octave_nominal") and 1.0 < v[0] < 60.0
        ]
        return (
            f"nominal {nominal} dB p-p about its fit (0.3–3 s); doublet partials "
            f"{_span(depths)} dB deep at {_span(rates, '.2f')} Hz"
        )

    rows.append(("beating of the nominal", beats(b), beats(a)))
    rows.append(
        (
            "spectral peaks within 40 dB, first second, G#3–A5",
            _span(list(before["peaks_40db"].values())),
            _span(list(after["peaks_40db"].values())),
        )
    )

    def clang(d: dict[str, Any]) -> str:
        ok = [r for r in d.values() if r["clang_db"] > -100.0]
        if not ok:
            return "nothing"
        falls = [r["clang_fall_s"] for r in ok if r["clang_fall_s"] is not None]
        return (
            f"{_span([r['clang_db'] for r in ok])} dB re nominal "
            f"({', '.join(r['note'] for r in ok)}), falling 20 dB in {_span(falls, '.2f')} s"
        )

    rows.append(
        (
            "energy above 8.6× the strike note (clang)",
            "under −100 dB" if not [r for r in b.values() if r["clang_db"] > -100.0] else clang(b),
            clang(a),
        )
    )
    gain = [a[k]["outside_db"] - b[k]["outside_db"] for k in a]
    rows.append(
        (
            "energy outside the partials in the first 40 ms",
            f"{_span([r['outside_db'] for r in b.values()])} dB re nominal",
            f"{_span([r['outside_db'] for r in a.values()])} dB: {_span(gain)} dB more "
            f"(median {float(np.median(gain)):.0f})",
        )
    )
    rows.append(
        (
            "early brightness: centroid 0–0.1 s / nominal, C5",
            f"{b['C5']['early_centroid']:.2f} (0.5–1.5 s: {b['C5']['late_centroid']:.2f})",
            f"{a['C5']['early_centroid']:.2f} (0.5–1.5 s: {a['C5']['late_centroid']:.2f})",
        )
    )

    def c5(d: dict[str, Any]) -> str:
        r = d["C5"]
        cells = []
        for n, label in (("upper_sixth", "upper 6th"), ("upper_fourth", "upper 4th")):
            cells.append(f"{label} {r['levels_db'][n]:.0f} / {r['t60_s'][n]:.1f}")
        cells += [f"tierce {r['levels_db']['tierce']:.0f}", f"prime {r['levels_db']['prime']:.0f}"]
        return ", ".join(cells)

    rows.append(("C5 partial levels re nominal (dB) and T60 (s)", c5(b), c5(a)))
    low = [k for k in ("G3", "C4", "C5", "C6") if k in a]
    rows.append(
        (
            "quint level, low and middle bells (G#3, C4, C5, C6)",
            ", ".join(f"{b[k]['levels_db']['quint']:.0f}" for k in low),
            ", ".join(f"{a[k]['levels_db']['quint']:.0f}" for k in low)
            + " dB: "
            + _span([a[k]["levels_db"]["quint"] - b[k]["levels_db"]["quint"] for k in low])
            + " dB more",
        )
    )

    def t60(d: dict[str, Any], bell: str, partial: str) -> str:
        v = d[bell]["t60_s"].get(partial)
        return "–" if v is None else f"{v:.1f} s"

    rows.append(("treble tierce T60, C8", t60(b, "C8", "tierce"), t60(a, "C8", "tierce")))

    def sharp(d: dict[str, Any]) -> str:
        cents = [
            1200.0 * math.log2(d[k]["ratios"][n] / real)
            for k, ratios in REAL_RATIOS.items()
            for n, real in ratios.items()
        ]
        return (
            f"{_span(cents)} cents against the real; top-octave superquint "
            f"{d['C8']['ratios']['superquint']:.3f}"
        )

    rows.append(("upper partials at C6–C7", sharp(b), sharp(a)))
    rows.append(
        (
            "hum T60, G#3 (40 s render)",
            f"{before['hum_t60_g3_s']:.0f} s",
            f"{after['hum_t60_g3_s']:.0f} s",
        )
    )
    rows.append(
        (
            "octave nominal re nominal, C4, 0.3 → 2 m/s",
            f"{before['octave_nominal_soft_db']:.1f} → {before['octave_nominal_hard_db']:.1f} dB",
            f"{after['octave_nominal_soft_db']:.1f} → {after['octave_nominal_hard_db']:.1f} dB",
        )
    )
    return "\n".join(f"| {w} | {x} | {y} |" for w, x, y in rows)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float):
        return round(value, 3) if math.isfinite(value) else None
    return value


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m server.sound.survey", description=__doc__)
    parser.add_argument("--profile", default="canberra")
    parser.add_argument("--spectrograms", type=Path, metavar="DIR")
    parser.add_argument(
        "--before",
        type=Path,
        metavar="FILE.json",
        help="an earlier run's JSON: print the table's rows, before and after",
    )
    args = parser.parse_args(argv)
    instrument = profiles.load(args.profile)
    figures = _jsonable(survey(instrument))
    if args.before:
        print(compare(json.loads(args.before.read_text(encoding="utf-8")), figures))
    else:
        print(json.dumps(figures, indent=1))
    if args.spectrograms:
        for path in spectrograms(instrument, args.spectrograms):
            print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
