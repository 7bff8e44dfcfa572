"""``carillon bench sound``: a short run's shape (the table, then one JSON line), its figures
positive, and the Python factor computed from the strikes of a real recording."""

from __future__ import annotations

import json

import pytest

import profiles
from server.bench import sound as bench_sound
from server.cli import main
from server.sound import model as sound


def test_a_short_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            [
                "bench",
                "sound",
                "--strikes",
                "3,6",
                "--render-seconds",
                "0.5",
                "--seconds",
                "3",
                "--repeats",
                "2",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("bench sound (a): 0.5 s rendered offline at 48000 Hz")
    assert any(line.startswith("largest N at ratio >= 1.5: worklet ") for line in out)
    doc = json.loads(out[-1])  # the final line: every figure
    b, py = doc["browser"], doc["python"]
    assert (b["render_s"], b["sample_rate"], b["headroom"]) == (0.5, 48000, 1.5)
    assert [r["strikes"] for r in b["rows"]] == [3, 6]
    canberra = profiles.load("canberra")
    per_bell = [len(sound.modes_for(canberra, k, 1.0, 0.0).names) for k in range(1, 7)]
    assert min(per_bell) >= 28  # partials, doublets and the clang
    for r in b["rows"]:
        assert r["modes"] == sum(per_bell[: r["strikes"]])  # copies of Canberra's low bells
        assert r["modes_at_end"] == r["modes"]  # all still ringing after 0.5 s
        assert r["worklet_wall_s"] > 0 and r["worklet_ratio"] == pytest.approx(
            0.5 / r["worklet_wall_s"]
        )
        assert r["peer_wall_s"] > 0 and r["peer_ratio"] > 0
        assert r["worklet_cpu_s"] >= 0 and r["peer_cpu_s"] >= 0  # (10 ms ticks: may read 0)
    assert b["max_strikes_realtime"] in (0, 3, 6)
    m = b["merged"]
    every = sum(len(sound.modes_for(canberra, k, 1.0, 0.0).names) for k in range(1, 56))
    assert (m["strikes"], m["bells"]) == (240, 55) and 0 < m["modes_at_end"] <= every
    assert m["worklet_ratio"] > 0
    # (b): a recording of real strikes, rendered
    assert py["notes"] == 9 and py["strikes"] >= 9 and py["strikes_heard"] >= py["strikes"]
    assert py["profile"] == "canberra" and py["repeats"] == 2
    assert 2.5 < py["duration_s"] < 15.0
    assert py["samples"] == pytest.approx(py["duration_s"] * 48000, abs=1)
    assert len(py["render_walls_s"]) == 2 and min(py["render_walls_s"]) > 0
    assert py["factor"] == pytest.approx(py["duration_s"] / py["render_wall_s"])
    assert py["cpu_factor"] == pytest.approx(py["duration_s"] / py["render_cpu_s"])
    assert doc["targets"] == {"strikes_realtime": 200, "python_factor": 50}
    assert doc["machine"].split()[1] == "cpu,"


def test_bad_arguments_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sound", "--strikes", "15,x"]) == 2
    assert "--strikes: expected whole numbers such as 15,30,60, got '15,x'" in (
        capsys.readouterr().err
    )
    assert main(["bench", "sound", "--strikes", "0,15"]) == 2
    assert "--strikes: each within 1..2000" in capsys.readouterr().err
    assert main(["bench", "sound", "--seconds", "601"]) == 2
    assert "--seconds at most 600" in capsys.readouterr().err
    assert main(["bench", "sound", "--repeats", "0"]) == 2
    assert "--repeats must be within 1..20" in capsys.readouterr().err


def test_the_schedule_and_the_synthetic_instrument() -> None:
    base = {
        "instrument": "canberra",
        "bells": [{"bell": k, "reference_contact_s": 0.001 * k} for k in range(1, 20)],
    }
    voices = bench_sound.synthetic_voices(base, 30)
    assert [b["bell"] for b in voices["bells"]] == list(range(1, 31))
    assert voices["bells"][12]["reference_contact_s"] == 0.001  # a copy of bell 1
    schedule = bench_sound.schedule_for(voices, 30)
    assert [s["strike"]["bell"] for s in schedule] == list(range(1, 31))
    assert all(0 <= s["when"] < 0.25 for s in schedule)
    cycled = bench_sound.schedule_for(base, 40, [1, 2, 3])
    assert [s["strike"]["bell"] for s in cycled[:4]] == [1, 2, 3, 1]
