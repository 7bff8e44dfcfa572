"""The bell sound model: measured from rendered audio, against the profile's partial table."""

from __future__ import annotations

import math
import time
import wave
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import profiles
from server.sound import model as sound

SR = 48000


@pytest.fixture(scope="module")
def inst() -> profiles.Instrument:
    return profiles.load("canberra")


def strike(
    bell: int,
    t: float = 0.0,
    v: float = 0.5,
    contact: float = 0.0,
    seq: int = 1,
    resting: bool = False,
) -> dict[str, Any]:
    return {
        "type": "strike",
        "seq": seq,
        "bell": bell,
        "t": t,
        "velocity_m_s": v,
        "contact_s": contact,
        "still_moving": False,
        "resting": resting,
    }


def direct(modes: sound.Modes, n: int, start_s: float = 0.0) -> np.ndarray:
    """The modes' sum written out sample by sample: the renderer's reference."""
    t = np.arange(n) / SR - start_s
    on = t >= 0.0
    y = (
        modes.amp[:, None]
        * np.exp(-modes.decay_per_s[:, None] * t)
        * np.sin(2 * np.pi * modes.freq_hz[:, None] * t + modes.phase[:, None])
    )
    return np.asarray((y * on).sum(axis=0))


def band(y: np.ndarray, f_hz: float, half_width_hz: float) -> np.ndarray:
    """The analytic signal of ``y`` around ``f_hz`` (FFT mask): its modulus is the envelope."""
    spec = np.fft.fft(y)
    f = np.fft.fftfreq(y.size, 1.0 / SR)
    spec[np.abs(f - f_hz) > half_width_hz] = 0.0
    return np.asarray(np.fft.ifft(2 * spec))


def decay_rate(env: np.ndarray, t_from: float, t_to: float) -> float:
    """Amplitude decay rate (1/s) from a log-linear fit of an envelope."""
    t = np.arange(env.size) / SR
    sel = (t >= t_from) & (t < t_to)
    slope = np.polyfit(t[sel], np.log(env[sel]), 1)[0]
    return float(-slope)


def test_render_is_the_sum_of_the_modes(inst: profiles.Instrument) -> None:
    s = strike(28, v=0.4, contact=0.0006)
    y = sound.render([s], inst, SR, duration_s=3.0)
    modes = sound.modes_for(inst, 28, 0.4, 0.0006)
    ref = direct(modes, y.size)
    after_splash = int(0.05 * SR)
    first_cull = int(math.log(10 ** (sound.CULL_DB / 20)) / modes.decay_per_s.max() * SR)
    assert y.dtype == np.float32
    assert np.abs(y - ref)[after_splash:first_cull].max() < 1e-5 * np.abs(ref).max()
    # then a mode 80 dB under its start may be dropped: within the culling step
    culled = 10 ** (-sound.CULL_DB / 20) * modes.amp.sum()
    assert np.abs(y - ref)[first_cull:].max() < 1e-5 * np.abs(ref).max() + culled
    assert np.abs(y - ref)[:after_splash].max() > 1e-4  # the splash is there, at the start


def test_partial_frequencies_match_the_ratios(inst: profiles.Instrument) -> None:
    bell = 28
    f_s = sound.strike_hz(inst, bell)
    y = sound.render([strike(bell, v=1.0)], inst, SR, duration_s=8.0).astype(np.float64)
    spec = np.abs(np.fft.rfft(y * np.hanning(y.size), 4 * y.size))
    freq = np.fft.rfftfreq(4 * y.size, 1.0 / SR)
    modes = sound.modes_for(inst, bell, 1.0, 0.0)
    found = 0
    octaves = math.log2(f_s / 440.0)
    for p in inst.acoustics.partials:
        if p.name not in modes.names:
            continue
        expect = p.ratio * 2 ** (p.ratio_cents_per_octave * octaves / 1200) * f_s
        width = 2.0  # a doublet's two modes are under 2 Hz apart
        near = np.abs(freq - expect) <= 20.0
        peak = freq[near][np.argmax(spec[near])]
        assert abs(peak - expect) <= width, (p.name, peak, expect)
        found += 1
    assert found >= 10


def test_top_octave_uses_its_ratios(inst: profiles.Instrument) -> None:
    top = inst.bells[-1].bell
    assert sound.in_top_octave(inst, top) and not sound.in_top_octave(inst, top - 12)
    assert sound.in_top_octave(inst, top - 11)
    m = sound.modes_for(inst, top - 3, 1.0, 0.0)
    low, high = m.freq_hz[m.names.index("superquint")], m.freq_hz[m.names.index("superquint+")]
    f_s = sound.strike_hz(inst, top - 3)
    assert (low + high) / 2 / f_s == pytest.approx(2.85)  # the top octave's own, measured ratio
    below = sound.modes_for(inst, top - 12, 1.0, 0.0)  # elsewhere: 2.975, drifting flat
    f_below = sound.strike_hz(inst, top - 12)
    mean = below.freq_hz[[below.names.index("superquint"), below.names.index("superquint+")]]
    assert mean.mean() / f_below == pytest.approx(
        2.975 * 2 ** (-6.0 * math.log2(f_below / 440) / 1200)
    )


def test_level_is_linear_in_velocity(inst: profiles.Instrument) -> None:
    # the same contact: the whole sound scales exactly
    a = sound.render([strike(10, v=0.2, contact=0.001)], inst, SR, duration_s=1.0)
    b = sound.render([strike(10, v=0.4, contact=0.001)], inst, SR, duration_s=1.0)
    assert np.sqrt(np.mean(b**2)) / np.sqrt(np.mean(a**2)) == pytest.approx(2.0, rel=1e-4)
    # Hertzian contacts: the hum, far below the contact's low-pass, still doubles
    hum = [sound.modes_for(inst, 10, v, 0.0).amp[0] for v in (0.2, 0.4, 0.8)]
    assert hum[1] / hum[0] == pytest.approx(2.0, rel=0.02)
    assert hum[2] / hum[1] == pytest.approx(2.0, rel=0.02)


def test_harder_strikes_are_brighter(inst: profiles.Instrument) -> None:
    bell = 10
    f_s = sound.strike_hz(inst, bell)
    ratios = []
    for v in (0.1, 0.5, 2.0):
        tau = sound.reference_contact_s(inst, bell) * v**-0.2  # Hertz: shorter when harder
        y = sound.render([strike(bell, v=v, contact=tau)], inst, SR, duration_s=2.0)
        spec = np.abs(np.fft.rfft(y.astype(np.float64))) ** 2
        freq = np.fft.rfftfreq(y.size, 1.0 / SR)
        upper = spec[freq > 3.0 * f_s].sum()
        lower = spec[(freq > 0.3 * f_s) & (freq < 1.5 * f_s)].sum()
        ratios.append(upper / lower)
    assert ratios[0] < ratios[1] < ratios[2]
    assert ratios[2] / ratios[0] > 1.5


def test_reference_strike_has_the_table_levels(inst: profiles.Instrument) -> None:
    bell = 20
    m = sound.modes_for(inst, bell, 1.0, sound.reference_contact_s(inst, bell))
    f_s = sound.strike_hz(inst, bell)
    # a doublet's two modes share its level: in phase at the strike they sum to it
    nominal = m.amp[m.names.index("nominal")] + m.amp[m.names.index("nominal+")]
    assert nominal == pytest.approx(sound.NOMINAL_AMPLITUDE)
    p = next(p for p in inst.acoustics.partials if p.name == "tierce")
    level = p.level_db + p.slope_db_per_octave * math.log2(f_s / 440.0)
    tierce, twin = m.amp[m.names.index("tierce")], m.amp[m.names.index("tierce+")]
    assert 20 * math.log10((tierce + twin) / nominal) == pytest.approx(level)
    _, depth = sound.bell_draws(inst, bell).doublets["tierce"]
    assert 20 * math.log10(tierce / twin) == pytest.approx(depth)
    lo, hi = p.doublet_db or (0.0, 0.0)
    assert lo <= depth <= hi


def test_decay_matches_t60(inst: profiles.Instrument) -> None:
    bell = 10
    m = sound.modes_for(inst, bell, 1.0, 0.0)
    k = m.names.index("upper_fourth")
    y = sound.render([strike(bell, v=1.0)], inst, SR, duration_s=4.0).astype(np.float64)
    env = np.abs(band(y, m.freq_hz[k], 100.0))
    p = next(p for p in inst.acoustics.partials if p.name == "upper_fourth")
    t60 = p.t0_s * (sound.strike_hz(inst, bell) / 200.0) ** -p.b
    assert decay_rate(env, 0.3, 3.5) == pytest.approx(math.log(1000) / t60, rel=0.01)
    assert m.decay_per_s[k] == pytest.approx(math.log(1000) / t60)


def test_t60_override_and_clip(inst: profiles.Instrument) -> None:
    bell = inst.bells[0]
    m = sound.modes_for(inst, bell.bell, 1.0, 0.0)
    assert m.decay_per_s[m.names.index("hum")] == pytest.approx(
        math.log(1000) / min(bell.sound.t60_s["hum"], inst.acoustics.t60_max_s)
    )
    assert (math.log(1000) / m.decay_per_s <= inst.acoustics.t60_max_s + 1e-9).all()


def test_resting_clapper_shortens_the_decay(inst: profiles.Instrument) -> None:
    bell = 10
    m = sound.modes_for(inst, bell, 1.0, 0.0)
    k = m.names.index("upper_fourth")
    rates = []
    for resting in (False, True):
        s = strike(bell, v=1.0, contact=0.02, resting=resting)
        y = sound.render([s], inst, SR, duration_s=1.5).astype(np.float64)
        rates.append(decay_rate(np.abs(band(y, m.freq_hz[k], 100.0)), 0.1, 0.4))
    factor = inst.acoustics.resting_damping_factor
    assert rates[1] / rates[0] == pytest.approx(factor, rel=0.03)


def test_resting_strike_damps_the_earlier_ringing(inst: profiles.Instrument) -> None:
    first = strike(10, t=0.0, v=1.0, contact=0.0009)
    rest = strike(10, t=1.0, v=1e-6, contact=0.02, resting=True, seq=2)
    other = strike(30, t=0.0, v=1.0, contact=0.0004, seq=3)

    def play(*strikes: dict[str, Any]) -> np.ndarray:
        return sound.render(list(strikes), inst, SR, duration_s=2.0, t0=0.0).astype(np.float64)

    damped, free = play(first, rest), play(first)
    before, after = slice(int(0.9 * SR), SR), slice(int(1.52 * SR), 2 * SR)
    assert np.abs(damped[before] - free[before]).max() < 1e-7
    factor = inst.acoustics.resting_damping_factor
    m = sound.modes_for(inst, 10, 1.0, 0.0009)
    slowest = m.decay_per_s.min()  # the hum: after 0.5 s damped it has lost (factor-1)·α·0.5
    bound = math.exp(-(factor - 1) * slowest * 0.5)
    assert np.sqrt(np.mean(damped[after] ** 2)) < 1.1 * bound * np.sqrt(np.mean(free[after] ** 2))
    # another bell is not damped: bells add linearly (to within the culling step: a mode 80 dB
    # under its start may leave at another block's end when other bells' events cut the blocks)
    step = 10 ** (-sound.CULL_DB / 20) * sound.modes_for(inst, 30, 1.0, 0.0004).amp.sum()
    assert np.abs(play(first, rest, other) - damped - play(other)).max() < 1e-6 + step


def test_explicit_damping_interval(inst: profiles.Instrument) -> None:
    s = strike(10, t=5.0, v=1.0)
    free = sound.render([s], inst, SR, duration_s=1.0)
    held = sound.render([s], inst, SR, duration_s=1.0, dampings=[(10, 5.5, 5.7)])
    assert np.abs(free[: int(0.5 * SR)] - held[: int(0.5 * SR)]).max() < 1e-7
    assert np.sqrt(np.mean(held[int(0.7 * SR) :] ** 2)) < 0.5 * np.sqrt(
        np.mean(free[int(0.7 * SR) :] ** 2)
    )


def test_later_strikes_add_to_the_ringing(inst: profiles.Instrument) -> None:
    a = strike(12, t=0.0, v=0.7, seq=1)
    b = strike(12, t=0.4321, v=0.3, seq=2)
    both = sound.render([a, b], inst, SR, duration_s=2.0, t0=0.0)
    ya = sound.render([a], inst, SR, duration_s=2.0, t0=0.0)
    yb = sound.render([b], inst, SR, duration_s=2.0, t0=0.0)
    assert np.abs(both - (ya + yb)).max() < 1e-6
    assert np.abs(yb[: int(0.43 * SR)]).max() == 0.0


def test_doublet_beats_at_the_split(inst: profiles.Instrument) -> None:
    bell = 30  # its tierce's doublet beats at about 1.2 Hz, deep
    m = sound.modes_for(inst, bell, 1.0, 0.0)
    lo, hi = m.freq_hz[m.names.index("tierce")], m.freq_hz[m.names.index("tierce+")]
    beat, _ = sound.bell_draws(inst, bell).doublets["tierce"]
    assert hi - lo == pytest.approx(beat) and beat > 0.8
    y = sound.render([strike(bell, v=1.0)], inst, SR, duration_s=4.0).astype(np.float64)
    env = np.abs(band(y, (lo + hi) / 2, 20.0))
    t = np.arange(env.size) / SR
    sel = (t > 0.1) & (t < 3.9)
    log_env = np.log(env[sel])
    residual = log_env - np.polyval(np.polyfit(t[sel], log_env, 1), t[sel])
    spec = np.abs(np.fft.rfft(residual * np.hanning(residual.size), 16 * residual.size))
    freq = np.fft.rfftfreq(16 * residual.size, 1.0 / SR)
    beat = freq[1:][np.argmax(spec[1:])]
    assert beat == pytest.approx(hi - lo, rel=0.05)
    assert residual.max() - residual.min() > 1.0  # deep modulation


def test_drops_modes_above_nyquist_share_and_quiet_ones(inst: profiles.Instrument) -> None:
    top = inst.bells[-1].bell
    m = sound.modes_for(inst, top, 1.0, 0.0)
    assert (m.freq_hz < 0.45 * SR).all()
    assert "double_octave" not in m.names
    assert 20 * np.log10(m.amp.min() / m.amp.max()) >= -60.0
    low = sound.modes_for(inst, top, 1.0, 0.0, sample_rate=22050)
    assert (low.freq_hz < 0.45 * 22050).all() and len(low.names) < len(m.names)


def test_splash_is_deterministic_and_at_its_level(inst: profiles.Instrument) -> None:
    tau = sound.reference_contact_s(inst, 10)
    a = sound.splash(inst, 10, 7, 0.1, tau)
    b = sound.splash(inst, 10, 7, 0.1, tau)
    c = sound.splash(inst, 10, 8, 0.1, tau)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.size == round(inst.acoustics.splash_s * SR)  # at the reference contact
    env = (1 - np.arange(a.size) / a.size) ** 2
    rms = np.sqrt(np.mean((a / env)[:-1] ** 2))
    assert 20 * np.log10(rms / (0.1 / math.sqrt(2))) == pytest.approx(
        inst.acoustics.splash_db, abs=0.5
    )
    r1 = sound.render([strike(10, seq=3)], inst, SR, duration_s=0.5)
    r2 = sound.render([strike(10, seq=3)], inst, SR, duration_s=0.5)
    assert np.array_equal(r1, r2)


def test_a_shorter_contact_makes_a_shorter_brighter_strike(inst: profiles.Instrument) -> None:
    tau = sound.reference_contact_s(inst, 10)

    def centroid(y: np.ndarray) -> float:
        spec = np.abs(np.fft.rfft(y, 8192)) ** 2
        return float(np.sum(np.fft.rfftfreq(8192, 1 / SR) * spec) / spec.sum())

    soft = sound.splash(inst, 10, 7, 0.1, tau * 1.25)
    hard = sound.splash(inst, 10, 7, 0.1, tau / 1.25)
    assert soft.size == round(inst.acoustics.splash_s * 1.25 * SR)
    assert hard.size == round(inst.acoustics.splash_s / 1.25 * SR)
    assert centroid(hard) > 1.3 * centroid(soft)
    # bounded: never under 5 ms nor over 50 ms
    assert sound.splash(inst, 10, 7, 0.1, tau / 100).size == round(0.005 * SR)
    assert sound.splash(inst, 10, 7, 0.1, tau * 100).size == round(0.05 * SR)


def test_default_duration_rings_out(inst: profiles.Instrument) -> None:
    y = sound.render([strike(40, t=100.0, v=1.0), strike(41, t=101.0, v=1.0, seq=2)], inst, SR)
    assert 2.0 < y.size / SR < 60.0
    assert np.abs(y[-SR // 10 :]).max() < 1e-3 * np.abs(y).max()


def test_write_wav(tmp_path: Path, inst: profiles.Instrument) -> None:
    y = sound.render([strike(20, v=1.0)], inst, SR, duration_s=0.5)
    gain = sound.write_wav(tmp_path / "a.wav", y * 40.0, SR)
    with wave.open(str(tmp_path / "a.wav"), "rb") as w:
        assert (w.getnchannels(), w.getsampwidth(), w.getframerate()) == (1, 2, SR)
        pcm = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
    assert pcm.size == y.size
    assert np.abs(pcm).max() == round(32767 * 10 ** (-1 / 20))
    assert gain == pytest.approx(10 ** (-1 / 20) / np.abs(y * 40.0).max(), rel=1e-6)


def test_realtime_factor(inst: profiles.Instrument) -> None:
    # the full benchmark is a minute; a shorter run keeps the suite fast. CPU time: a busy
    # machine's other tenants inflate the wall clock (about 100x per CPU second here)
    sound.render([strike(1)], inst, SR, duration_s=0.1)  # imports scipy.signal: not timed
    assert sound.realtime_factor(inst, seconds=15.0, clock=time.process_time) > 20.0
