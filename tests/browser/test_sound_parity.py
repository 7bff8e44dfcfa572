"""The bells' sound in headless Chromium against ``server.sound.model``: one model, realised twice.

The sound lab page (``/static/sound_lab.html``) renders strikes through ``web/js/bell_sound.js``
and ``bell_worklet.js`` in an OfflineAudioContext; Python renders the same strikes with
``server.sound.model.render``. Compared: the modes themselves (``bell_model.js`` against
``modes_for``, every bell), the splash, and from the audio the partial frequencies (peak
picking on a long FFT), their levels, their decay rates (log-linear fits over windows), a
doublet's beating, a resting clapper's damping, and the sample-level waveforms. The two differ
by rounding (float64 phasors in the worklet, a float32 matrix product in numpy) and by where
a resonator 80 dB down is culled (each quantum of 128 samples in the worklet, each block of up to
8192 in numpy): at most 10^-4 of that mode's peak.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import Browser, Page

import profiles
from server.sound import model as sound
from server.sound.survey import envelope  # (at this file's SR, 48 kHz)
from server.tools.serve_process import ServeProcess
from tests.browser.conftest import OpenPage, PageErrors, new_context

SR = 48000
LAB = "/static/sound_lab.html"
CULL_SHARE = 10.0 ** (-sound.CULL_DB / 20.0)


@pytest.fixture(scope="module")
def inst() -> profiles.Instrument:
    return profiles.load("canberra")


def lab(open_page: OpenPage) -> Page:
    page = open_page("listener", LAB)
    page.wait_for_function("window.carillon && window.carillon.ready")
    return page


@pytest.fixture(scope="module")
def lab_page(chromium: Browser, served: ServeProcess) -> Iterator[Page]:
    """One sound lab page for the tests that only compute on it (its modes, offline renders,
    each in an OfflineAudioContext of its own); fails at the end on any console error."""
    context = new_context(chromium)
    errors = PageErrors()
    try:
        page = context.new_page()
        errors.watch(page)
        page.goto(f"{served.base_url}{LAB}?token={served.token('listener')}")
        page.wait_for_function("window.carillon && window.carillon.ready")
        yield page
    finally:
        context.close()
    assert not errors, "\n".join(errors)


def strike(
    bell: int, when: float, v: float, contact: float = 0.0, resting: bool = False, seq: int = 1
) -> dict[str, Any]:
    return {
        "strike": {
            "bell": bell,
            "seq": seq,
            "velocity_m_s": v,
            "contact_s": contact,
            "resting": resting,
        },
        "when": when,
    }


def render_js(page: Page, schedule: list[dict[str, Any]], seconds: float) -> np.ndarray:
    r = page.evaluate(
        "(a) => window.carillon.renderOffline(a)",
        {"schedule": schedule, "seconds": seconds, "sampleRate": SR},
    )
    y = np.frombuffer(base64.b64decode(r["samples"]), dtype="<f4").astype(np.float64)
    assert y.size == math.ceil(seconds * SR)
    return y


def render_py(
    inst: profiles.Instrument, schedule: list[dict[str, Any]], seconds: float
) -> np.ndarray:
    strikes = [{**s["strike"], "t": s["when"]} for s in schedule]
    return sound.render(strikes, inst, SR, duration_s=seconds, t0=0.0).astype(np.float64)


def first_cull_s(inst: profiles.Instrument, schedule: list[dict[str, Any]]) -> float:
    """The earliest time any mode of ``schedule`` could be culled (80 dB down from its strike,
    at its fastest decay: damped if the strike rests)."""
    factor = inst.acoustics.resting_damping_factor
    first = math.inf
    for item in schedule:
        s = item["strike"]
        m = sound.modes_for(inst, s["bell"], s["velocity_m_s"], s["contact_s"], SR, s["resting"])
        fastest = m.decay_per_s.max() * (factor if s["resting"] else 1.0)
        first = min(first, item["when"] + math.log(1.0 / CULL_SHARE) / fastest)
    return first


def assert_same_waveform(js: np.ndarray, py: np.ndarray, cull_free_s: float) -> None:
    """Sample by sample: as float32 rounding allows until a mode can be culled, then within
    the culling step (10^-4 of a mode's peak, and a mode's peak is under the signal's)."""
    peak = np.abs(py).max()
    diff = np.abs(js - py)
    n = int(cull_free_s * SR)
    assert n > SR // 10
    assert diff[:n].max() <= 2e-6 * peak, (diff[:n].max(), peak, diff[:n].argmax() / SR)
    assert diff.max() <= 2.0 * CULL_SHARE * peak, (diff.max(), peak, diff.argmax() / SR)


def spectrum(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A long FFT (Hann window, zero-padded 4×): frequencies (Hz) and magnitudes (dB)."""
    n = 4 * y.size
    mag = np.abs(np.fft.rfft(y * np.hanning(y.size), n))
    return np.fft.rfftfreq(n, 1.0 / SR), 20.0 * np.log10(mag + 1e-30)


def peak_near(freq: np.ndarray, db: np.ndarray, f_hz: float, half_hz: float) -> tuple[float, float]:
    """The highest bin within ``half_hz`` of ``f_hz``, refined by a parabola: (Hz, dB)."""
    near = np.flatnonzero(np.abs(freq - f_hz) <= half_hz)
    k = near[np.argmax(db[near])]
    a, b, c = db[k - 1], db[k], db[k + 1]
    shift = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c != 0 else 0.0
    step = freq[1] - freq[0]
    return float(freq[k] + shift * step), float(b - 0.25 * (a - c) * shift)


def decay_rate(env: np.ndarray, t_from: float, t_to: float) -> float:
    """Amplitude decay rate (1/s) of an envelope by a log-linear fit over [t_from, t_to)."""
    t = np.arange(env.size) / SR
    sel = (t >= t_from) & (t < t_to)
    return float(-np.polyfit(t[sel], np.log(env[sel]), 1)[0])


SPLASHES = [(1, 1, 1.0, 48000), (30, 77, 0.3, 48000), (55, 123456, 2.0, 44100)]


def test_bell_model_recomputes_modes_for_every_bell(
    lab_page: Page, inst: profiles.Instrument
) -> None:
    page = lab_page
    cases = []
    for b in inst.bells:
        tau = sound.reference_contact_s(inst, b.bell)
        cases += [
            (b.bell, 0.05, 0.0, False),
            (b.bell, 1.0, tau, False),
            (b.bell, 2.5, 0.7 * tau, False),
            (b.bell, 0.4, 0.35, True),
        ]
    got = page.evaluate(
        """([cases, rates]) => rates.map((rate) => cases.map(
        ([b, v, c, r]) => window.carillon.modes(b, v, c, r, rate)))""",
        [cases, [48000, 44100]],
    )
    for rate, results in zip((48000, 44100), got, strict=True):
        for (bell, v, c, r), m in zip(cases, results, strict=True):
            ref_modes = sound.modes_for(inst, bell, v, c, rate, r)
            assert tuple(m["names"]) == ref_modes.names, (bell, v, c, r, rate)
            for key, want in (
                ("freq", ref_modes.freq_hz),
                ("amp", ref_modes.amp),
                ("decay", ref_modes.decay_per_s),
            ):
                np.testing.assert_allclose(m[key], want, rtol=1e-12, err_msg=f"{key} {bell}")
    # the splash: the same hash noise, filter and level, sample for sample
    splashes = page.evaluate(
        """(cases) => import('/static/js/bell_model.js').then((M) =>
        cases.map(([bell, seq, v, rate]) => {
          const v_ = window.carillon.voices;
          const t = M.bellTable(v_, bell, rate);
          const { nominalAmp, contact } = M.strikeAmps(t, v, 0, false, v_.model);
          return [...M.splash(v_, bell, seq, nominalAmp, contact, rate)];
        }))""",
        SPLASHES,
    )
    for (bell, seq, v, rate), got_splash in zip(SPLASHES, splashes, strict=True):
        table = sound._bell_table(inst, bell, float(rate))
        _, a_nom, tau = sound._strike_amps(table, v, 0.0, False)
        burst = sound.splash(inst, bell, seq, a_nom, tau, float(rate))
        assert len(got_splash) == burst.size
        np.testing.assert_allclose(got_splash, burst, rtol=0, atol=1e-12 * np.abs(burst).max())
    # a bell the instrument lacks is named, not guessed
    message = page.evaluate("""() => { try { window.carillon.modes(56, 1.0); return null; }
                                       catch (e) { return e.message; } }""")
    assert message == "bell 56: canberra has no such bell"


STRIKES = [(1, 0.5), (12, 2.0), (28, 0.25), (28, 1.0), (28, 2.0), (40, 1.2), (55, 0.8)]


def test_partial_frequencies_levels_and_decays_agree(
    lab_page: Page, inst: profiles.Instrument
) -> None:
    page = lab_page
    seconds = 3.0
    checked = {"freq": 0, "decay": 0, "model_decay": 0}
    for k, (bell, v) in enumerate(STRIKES):
        contact = sound.reference_contact_s(inst, bell) * v**-0.2  # Hertzian, as the engine's
        schedule = [strike(bell, 0.0103 + 0.0001 * k, v, contact, seq=k + 1)]
        js, py = render_js(page, schedule, seconds), render_py(inst, schedule, seconds)
        assert np.abs(py).max() > 1e-3
        assert_same_waveform(js, py, first_cull_s(inst, schedule))
        modes = sound.modes_for(inst, bell, v, contact, SR)
        fj, dbj = spectrum(js)
        fp, dbp = spectrum(py)
        bin_hz = fj[1] - fj[0]
        loudest = 20 * math.log10(modes.amp.max())
        for i, name in enumerate(modes.names):
            if name.endswith("+"):
                continue  # a doublet's upper mode: searched with its partial
            f = modes.freq_hz[i]
            split = name + "+" in modes.names
            beat = modes.freq_hz[modes.names.index(name + "+")] - f if split else 0.0
            half = max(3.0, 2.5 * beat)
            (pj, lj), (pp, lp) = peak_near(fj, dbj, f, half), peak_near(fp, dbp, f, half)
            assert abs(pj - pp) <= 0.25 * bin_hz, (bell, v, name, pj, pp)
            assert abs(lj - lp) <= 0.5, (bell, v, name, lj, lp)
            if not split:  # a single mode: its peak is the model's frequency
                assert abs(pj - f) <= 0.1, (bell, v, name, pj, f)
            checked["freq"] += 1
            # decay: over three windows while the mode is well above where it is culled
            life = math.log(1e-3 / CULL_SHARE) / modes.decay_per_s[i]  # to 20 dB over culling
            t_end = min(seconds - 0.1, 0.0103 + life)
            if t_end < 0.4:
                continue
            env_j, env_p = envelope(js, f, 20.0), envelope(py, f, 20.0)
            edges = np.linspace(0.12, t_end, 4)
            for lo, hi in zip(edges[:-1], edges[1:], strict=True):
                rj, rp = decay_rate(env_j, lo, hi), decay_rate(env_p, lo, hi)
                assert rj == pytest.approx(rp, rel=0.01), (bell, v, name, lo, hi)
                checked["decay"] += 1
                if not split and 20 * math.log10(modes.amp[i]) > loudest - 30:
                    assert rj == pytest.approx(modes.decay_per_s[i], rel=0.05), (bell, name)
                    checked["model_decay"] += 1
    assert checked["freq"] >= 70 and checked["decay"] >= 150 and checked["model_decay"] >= 20


def test_a_doublet_beats_alike(lab_page: Page, inst: profiles.Instrument) -> None:
    page = lab_page
    bell, seconds = 30, 3.5  # C6: its tierce's doublet beats at about 1.2 Hz, deep
    schedule = [strike(bell, 0.02, 1.0)]
    js, py = render_js(page, schedule, seconds), render_py(inst, schedule, seconds)
    assert_same_waveform(js, py, first_cull_s(inst, schedule))
    modes = sound.modes_for(inst, bell, 1.0, 0.0, SR)
    low, high = modes.names.index("tierce"), modes.names.index("tierce+")
    f_nom = 0.5 * (modes.freq_hz[low] + modes.freq_hz[high])
    beat_hz = modes.freq_hz[high] - modes.freq_hz[low]
    alpha = modes.decay_per_s[low]
    t = np.arange(js.size) / SR
    sel = (t > 0.2) & (t < 0.02 + math.log(1e-2 / CULL_SHARE) / alpha)  # to 40 dB over culling
    ratio = modes.amp[high] / modes.amp[low]
    assert 0.5 < ratio < 0.95 and beat_hz > 0.8  # a deep, quick beat: the test can see it
    for y in (js, py):
        flat = envelope(y, f_nom, 15.0)[sel] * np.exp(alpha * (t[sel] - 0.02))
        # the beat: the envelope's strongest slow component
        spec = np.abs(np.fft.rfft(flat - flat.mean(), 16 * flat.size))
        f = np.fft.rfftfreq(16 * flat.size, 1.0 / SR)
        found = f[np.argmax(np.where(f < 10.0, spec, 0.0))]
        assert found == pytest.approx(beat_hz, rel=0.03)
        depth = flat.max() / flat.min()  # (a1 + a2) / (a1 − a2)
        assert depth == pytest.approx((1 + ratio) / (1 - ratio), rel=0.1)
    env_j, env_p = envelope(js, f_nom, 15.0)[sel], envelope(py, f_nom, 15.0)[sel]
    assert np.abs(env_j - env_p).max() <= 1e-4 * env_p.max()


def test_a_live_strike_and_its_resting_end_sound_as_the_whole_strike(
    lab_page: Page, inst: profiles.Instrument
) -> None:
    """A live strike comes at its impact, its contact unknown, and its strike_end says later
    that the clapper rests: the page sounds the one and damps at the other, exactly as the
    exports render the whole strike (a resting strike's modes take the Hertzian contact time
    either way). An end that names an older strike of the bell damps nothing."""
    page, seconds = lab_page, 2.0
    live = [
        {
            "strike": {**strike(40, 0.2, 0.6, seq=2)["strike"], "contact_s": None, "resting": None},
            "when": 0.2,
        },
        {"end": {"bell": 40, "seq": 2, "resting": True, "contact_s": 0.3}, "when": 0.5},
        strike(40, 1.2, 0.9, seq=3),
        {"end": {"bell": 40, "seq": 2, "resting": True, "contact_s": 0.3}, "when": 1.4},
    ]
    whole = [strike(40, 0.2, 0.6, contact=0.3, resting=True, seq=2), strike(40, 1.2, 0.9, seq=3)]
    js, py = render_js(page, live, seconds), render_py(inst, whole, seconds)
    assert_same_waveform(js, py, first_cull_s(inst, whole))


def test_a_resting_clapper_damps_alike(lab_page: Page, inst: profiles.Instrument) -> None:
    page = lab_page
    seconds = 3.0
    schedule = [
        strike(12, 0.05, 0.8, seq=1),
        strike(40, 0.2, 0.6, contact=0.3, resting=True, seq=2),  # damps from 0.5 s
        strike(55, 1.0, 1.5, seq=3),
        strike(40, 1.6, 0.9, seq=4),
    ]  # the clapper left: rings freely again
    js, py = render_js(page, schedule, seconds), render_py(inst, schedule, seconds)
    assert_same_waveform(js, py, first_cull_s(inst, schedule))
    modes = sound.modes_for(inst, 40, 0.6, 0.3, SR, resting=True)
    i = modes.names.index("upper_fourth")  # a single mode, clear of every other bell's
    f, alpha = modes.freq_hz[i], modes.decay_per_s[i]
    factor = inst.acoustics.resting_damping_factor
    # the fits span 20 dB (damped: it is culled 80 dB under its strike's level, soon) to 40 dB
    damped_s = 2.3 / (alpha * factor)
    free_s = min(1.1, 4.6 / alpha)
    for y in (js, py):
        env = envelope(y, f, 160.0)
        assert decay_rate(env, 0.26, 0.46) == pytest.approx(alpha, rel=0.05)
        assert decay_rate(env, 0.53, 0.53 + damped_s) == pytest.approx(alpha * factor, rel=0.05)
        assert decay_rate(env, 1.7, 1.7 + free_s) == pytest.approx(alpha, rel=0.05)
        # while damped the bell loses 60 dB in a tenth of its T60
        assert env[int(0.85 * SR)] < 1e-3 * env[int(0.45 * SR)]


def test_the_lab_plays_counts_and_refuses_bad_strikes(
    open_page: OpenPage, inst: profiles.Instrument
) -> None:
    page = lab(open_page)
    page.select_option("#bell", "28")
    page.click("#strike")
    page.wait_for_function("window.carillon.sound && window.carillon.sound.last.strikes >= 1")
    counts = page.evaluate("window.carillon.sound.counts()")
    rate = page.evaluate("window.carillon.sound.context.sampleRate")
    n_modes = len(sound.modes_for(inst, 28, 0.8, 0.0, rate).names)  # the lab's 0.8 m/s
    assert n_modes > 20  # partials, doublets and the clang
    # every mode begun once; by the time the count is answered (later, on a busy machine) the
    # quietest may already be culled
    assert counts["strikes"] == 1 and counts["opened"] == n_modes and counts["lost"] == 0
    assert 0 < counts["modes"] <= n_modes
    assert page.locator("#modes tbody tr").count() == n_modes
    page.evaluate("window.carillon.sound.strike({bell: 1, velocity_m_s: 1.0, contact_s: null})")
    page.wait_for_function("window.carillon.sound.last.strikes >= 2")
    assert page.evaluate("window.carillon.sound.ringing()") == 2
    errors = page.evaluate("""() => [
        {bell: 99, velocity_m_s: 1}, {bell: 3, velocity_m_s: -1}, {bell: 3},
        {bell: "3", velocity_m_s: 1}, {bell: 3, velocity_m_s: 1, contact_s: "soon"}]
      .map((m) => { try { window.carillon.sound.strike(m); return null; }
                    catch (e) { return e.message; } })""")
    assert errors == [
        "bell 99: canberra has no such bell",
        "strike of bell 3: velocity_m_s -1 is negative",
        "strike of bell 3: velocity_m_s must be a finite number, not undefined",
        'strike: bell must be an integer, not "3"',
        'strike of bell 3: contact_s must be a finite number, not "soon"',
    ]
    voices = page.evaluate("window.carillon.sound.reload().then((v) => v.bells.length)")
    assert voices == 55
    page.click("#silence")
    page.wait_for_function("window.carillon.sound.last.strikes === 0")
    assert page.evaluate("window.carillon.sound.ringing()") == 0
