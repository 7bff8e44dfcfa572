"""``carillon sound render``: one strike to a WAV file, and what a listener hears in it (issue 15):
no audible beat on a treble nominal, the clang in the first 40 ms, the early brightness, and a
loud stroke brighter than a soft one. Measured from the files the command writes."""

from __future__ import annotations

import math
import subprocess
import sys
import wave
from pathlib import Path

import numpy as np
import pytest

import profiles
from server.cli import main
from server.sound import model as sound
from server.sound import survey as sound_survey

SR = 48000


@pytest.fixture(scope="module")
def canberra() -> profiles.Instrument:
    return profiles.load("canberra")


def render(tmp_path: Path, bell: int, velocity: float, seconds: float = 2.0) -> np.ndarray:
    out = tmp_path / f"bell{bell}_{velocity:g}.wav"
    assert (
        main(
            [
                "sound",
                "render",
                "--profile",
                "canberra",
                "--bell",
                str(bell),
                "--velocity",
                str(velocity),
                "--seconds",
                str(seconds),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    with wave.open(str(out), "rb") as w:
        assert (w.getnchannels(), w.getsampwidth(), w.getframerate()) == (1, 2, SR)
        pcm = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
    assert pcm.size == round(seconds * SR)
    assert np.abs(pcm).max() == round(32767 * 10 ** (-1 / 20))  # the export's −1 dBFS peak
    return pcm.astype(np.float64) / 32767.0


def nominal_hz(inst: profiles.Instrument, bell: int) -> float:
    return 2.0 * sound.strike_hz(inst, bell)


def test_a_treble_nominal_does_not_beat(tmp_path: Path, canberra: profiles.Instrument) -> None:
    y = render(tmp_path, 54, 1.0)
    f = nominal_hz(canberra, 54)
    env = sound_survey.envelope(y, f, 50.0)
    t = np.arange(y.size) / SR
    sel = (t >= 0.1) & (t < 1.5)
    db = 20 * np.log10(env[sel])
    fit = np.polyval(np.polyfit(t[sel], db, 1), t[sel])
    assert np.abs(db - fit).max() <= 2.0
    assert fit[0] - fit[-1] > 10.0  # it does decay (C8: T60 about 1.8 s)


def test_the_clang_sounds_in_the_first_40_ms(tmp_path: Path, canberra: profiles.Instrument) -> None:
    y = render(tmp_path, 6, 1.0)
    f_s = sound.strike_hz(canberra, 6)
    first = y[: int(0.04 * SR)] * np.hanning(int(0.04 * SR))
    spec = np.abs(np.fft.rfft(first, 16 * first.size)) ** 2
    freq = np.fft.rfftfreq(16 * first.size, 1 / SR)
    f = nominal_hz(canberra, 6)
    nominal = spec[np.abs(freq - f) <= 50.0].sum()
    clang = spec[freq > 8.6 * f_s].sum()
    assert 10 * math.log10(clang / nominal) >= -30.0


def test_a_middle_bell_starts_bright(tmp_path: Path, canberra: profiles.Instrument) -> None:
    y = render(tmp_path, 18, 1.0)
    f = nominal_hz(canberra, 18)
    assert sound_survey.centroid_ratio(y, f, 0.0, 0.1) >= 1.2
    assert sound_survey.centroid_ratio(y, f, 0.5, 1.5) < 1.0  # the brightness is at the start


def test_a_loud_stroke_is_brighter(tmp_path: Path, canberra: profiles.Instrument) -> None:
    f = nominal_hz(canberra, 6)
    modes = sound.modes_for(canberra, 6, 1.0, 0.0)
    octave = float(
        np.mean(
            [modes.freq_hz[modes.names.index(n)] for n in ("octave_nominal", "octave_nominal+")]
        )
    )

    def octave_against_nominal(v: float) -> float:
        y = render(tmp_path, 6, v)
        return sound_survey.level_db(y, octave, f)

    soft, loud = octave_against_nominal(0.3), octave_against_nominal(2.0)
    assert loud - soft >= 3.0


def test_without_seconds_it_rings_out(tmp_path: Path) -> None:
    out = tmp_path / "a.wav"
    assert (
        main(
            [
                "sound",
                "render",
                "--profile",
                "canberra",
                "--bell",
                "40",
                "--velocity",
                "0.5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    with wave.open(str(out), "rb") as w:
        seconds = w.getnframes() / w.getframerate()
    assert 2.0 < seconds < 60.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--bell", "56", "--velocity", "1"],
            "profile 'canberra' has no bell 56 (its bells are 1..55)",
        ),
        (["--bell", "0", "--velocity", "1"], "profile 'canberra' has no bell 0"),
        (["--bell", "3", "--velocity", "5.5"], "--velocity 5.5 m/s is outside 0–5 m/s"),
        (["--bell", "3", "--velocity", "-1"], "--velocity -1 m/s is outside 0–5 m/s"),
        (["--bell", "3", "--velocity", "nan"], "--velocity nan m/s is outside 0–5 m/s"),
        (["--bell", "3", "--velocity", "1", "--seconds", "0"], "--seconds 0 must be above 0"),
    ],
)
def test_refusals_name_what_is_wrong(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "never.wav"
    assert main(["sound", "render", "--profile", "canberra", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("carillon: error: ") and message in err
    assert not out.exists()


def test_the_command_in_its_own_process(tmp_path: Path) -> None:
    out = tmp_path / "bell28.wav"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "sound",
            "render",
            "--profile",
            "loughborough",
            "--bell",
            "28",
            "--velocity",
            "0.8",
            "--seconds",
            "1.5",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    note = profiles.load("loughborough").bells[27].note
    assert done.stdout == f"{out}: bell 28 ({note}) at 0.8 m/s, 1.500 s, 48000 Hz\n"
    with wave.open(str(out), "rb") as w:
        assert w.getnframes() == round(1.5 * SR)
    refused = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "sound",
            "render",
            "--profile",
            "loughborough",
            "--bell",
            "48",
            "--velocity",
            "1",
            "--out",
            str(tmp_path / "no.wav"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert refused.returncode == 2
    assert refused.stderr == (
        "carillon: error: profile 'loughborough' has no bell 48 (its bells are 1..47)\n"
    )
    assert not (tmp_path / "no.wav").exists()
