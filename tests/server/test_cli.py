"""The ``carillon`` command line, run in-process through ``server.cli.command.main`` (plus one
run of the installed console script): every JSON shape, one plot, the error paths, profile
generation."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dynamics import layout as L
from server.cli import main

ROOT = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
BELLS_IN_CANBERRA = 55


def _strict_json(text: str) -> Any:
    # json.loads accepts Infinity and NaN; the CLI promises standard JSON.
    def refuse(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    assert main(list(argv)) == 0
    out = capsys.readouterr().out
    return _strict_json(out)


def run_error(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    assert main(list(argv)) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("carillon: error: "), captured.err
    return lines[0]


def _floats(values: Any) -> bool:
    return isinstance(values, list) and all(isinstance(v, float) for v in values)


# --- simulate -------------------------------------------------------------------------------


def test_static_json_every_bell(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "simulate", "static", "--profile", "canberra", "--json")
    assert doc["profile"] == "canberra"
    bells = doc["bells"]
    assert [b["bell"] for b in bells] == list(range(1, BELLS_IN_CANBERRA + 1))
    for b in bells:
        for key in ("break_force_n", "hold_force_n", "baton_deg", "crank_deg", "clapper_deg"):
            assert isinstance(b[key], float) and math.isfinite(b[key]), (b["bell"], key)
        assert b["hold_force_n"] >= b["break_force_n"] > 0.0
    assert 20.0 <= bells[0]["break_force_n"] <= 30.0  # MODEL.md §4, the bourdon


def test_static_json_one_bell(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "simulate", "static", "--profile", "canberra", "--bell", "4", "--json")
    assert [b["bell"] for b in doc["bells"]] == [4]


def test_static_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "static", "--profile", "canberra", "--bell", "1"]) == 0
    out = capsys.readouterr().out
    assert "break N" in out and "baton°" in out and "F#3" in out


def test_sweep_json(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(
        capsys,
        "simulate",
        "sweep",
        "--profile",
        "canberra",
        "--bell",
        "1",
        "--speed",
        "0.1",
        "--json",
    )
    assert set(doc) == {"down", "up"}
    for way in ("down", "up"):
        assert set(doc[way]) == {"tip_m", "force_n"}
        assert _floats(doc[way]["tip_m"]) and _floats(doc[way]["force_n"])
        assert len(doc[way]["tip_m"]) == len(doc[way]["force_n"]) > 10
    # the mechanism's friction and damping make pressing down harder than letting up
    assert np.mean(doc["down"]["force_n"]) >= np.mean(doc["up"]["force_n"])


def test_free_json(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "simulate", "free", "--profile", "canberra", "--bell", "1", "--json")
    assert set(doc) == {"t_s", "tip_m", "settle_s"}
    assert _floats(doc["t_s"]) and len(doc["t_s"]) == len(doc["tip_m"])
    assert isinstance(doc["settle_s"], float) and 0.0 < doc["settle_s"] < doc["t_s"][-1]
    assert abs(doc["tip_m"][-1]) < L.SETTLE_BAND_M
    assert max(doc["tip_m"]) > 10 * L.SETTLE_BAND_M  # released from full stroke


def test_free_json_never_settled_is_null(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(
        capsys,
        "simulate",
        "free",
        "--profile",
        "canberra",
        "--bell",
        "1",
        "--duration",
        "0.2",
        "--json",
    )
    assert doc["settle_s"] is None
    assert len(doc["t_s"]) == 200


def test_strike_json_given_grid(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(
        capsys,
        "simulate",
        "strike",
        "--profile",
        "canberra",
        "--bell",
        "28",
        "--forces",
        "2,5,10",
        "--press",
        "0.1,0.2",
        "--json",
    )
    assert set(doc) == {"threshold_force_n", "points"}
    assert isinstance(doc["threshold_force_n"], float) and doc["threshold_force_n"] > 0.0
    points = doc["points"]
    assert len(points) == 6
    assert {(p["peak_force_n"], p["press_s"]) for p in points} == {
        (f, t) for f in (2.0, 5.0, 10.0) for t in (0.1, 0.2)
    }
    for p in points:
        assert set(p) == {"peak_force_n", "press_s", "impact_velocity_m_s"}
        assert p["impact_velocity_m_s"] >= 0.0


def test_strike_json_default_grid(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "simulate", "strike", "--profile", "canberra", "--bell", "1", "--json")
    points = doc["points"]
    assert len(points) == 8 * 4
    assert any(p["impact_velocity_m_s"] > 0.0 for p in points)  # the hardest presses sound
    assert any(p["impact_velocity_m_s"] == 0.0 for p in points)  # the lightest do not


def test_free_plot_as_make_run_does(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert (
        main(
            [
                "simulate",
                "free",
                "--profile",
                "canberra",
                "--bell",
                "1",
                "--plot",
                "build/demo-free.png",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    target = (tmp_path / "build" / "demo-free.png").resolve()
    assert f"plot: {target}" in out.splitlines()
    assert target.read_bytes()[:8] == PNG_MAGIC


# --- errors ---------------------------------------------------------------------------------


def test_unknown_profile(capsys: pytest.CaptureFixture[str]) -> None:
    line = run_error(capsys, "simulate", "static", "--profile", "atlantis")
    assert "atlantis" in line


def test_absent_bell(capsys: pytest.CaptureFixture[str]) -> None:
    line = run_error(capsys, "simulate", "free", "--profile", "canberra", "--bell", "99")
    assert "bell 99" in line


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "sweep", "--profile", "canberra", "--bell", "1", "--speed", "-1"],
        ["simulate", "strike", "--profile", "canberra", "--bell", "1", "--forces", "5,x"],
        ["simulate", "sweep", "--profile", "canberra", "--bell", "1"],
        ["simulate", "teleport"],
        [],
    ],
)
def test_bad_arguments(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    run_error(capsys, *argv)


def test_help_returns_zero(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    assert "simulate" in capsys.readouterr().out


# --- profile --------------------------------------------------------------------------------


def test_profile_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["profile", "list"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[2:]}
    assert rows["canberra"].split()[-1] == str(BELLS_IN_CANBERRA)


def test_profile_show_json(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "profile", "show", "canberra", "--json")
    assert doc["profile"] == "canberra" and len(doc["bells"]) == BELLS_IN_CANBERRA
    assert {"bell", "note", "weight_kg", "spring"} <= set(doc["bells"][0])
    one = run_json(capsys, "profile", "show", "canberra", "--bell", "4", "--json")
    assert one["bell"]["bell"] == 4
    assert set(one["params"]) == set(L.PARAM_NAMES)


def test_profile_validate(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["profile", "validate", "canberra"]) == 0
    assert capsys.readouterr().out.strip() == f"ok: canberra ({BELLS_IN_CANBERRA} bells)"
    bad = tmp_path / "bad.json"
    bad.write_text('{"id": "bad"}', encoding="utf-8")
    assert main(["profile", "validate", str(bad)]) == 1
    assert "invalid:" in capsys.readouterr().err


def test_profile_generate_calibrated(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    bell_list = tmp_path / "tiny.csv"
    bell_list.write_text("bell,note,weight_kg\n1,C4,2000\n2,D4,1500\n3,E4,1100\n", encoding="utf-8")
    out = tmp_path / "tiny.json"
    assert (
        main(
            [
                "profile",
                "generate",
                str(bell_list),
                "--name",
                "Tiny Carillon",
                "--place",
                "Nowhere",
                "--transposition",
                "0",
                "--out",
                str(out),
                "--calibrate",
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "converged" in captured.out and f"wrote: {out.resolve()}" in captured.out
    assert "3/3" in captured.err  # the progress bar, one tick per bell
    assert main(["profile", "validate", str(out)]) == 0
    assert capsys.readouterr().out.strip() == "ok: tiny (3 bells)"


# --- bench ----------------------------------------------------------------------------------


def test_bench_json(capsys: pytest.CaptureFixture[str]) -> None:
    doc = run_json(capsys, "bench", "dynamics", "--seconds", "0.005", "--repeats", "1", "--json")
    assert isinstance(doc, dict) and doc


# --- the installed command ------------------------------------------------------------------


def test_console_script(tmp_path: Path) -> None:
    script = Path(sys.executable).with_name("carillon")
    argv = ["simulate", "static", "--profile", "canberra", "--json"]
    cmd = [str(script), *argv] if script.exists() else [sys.executable, "-m", "server.cli", *argv]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    done = subprocess.run(
        cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    doc = _strict_json(done.stdout)
    assert doc["profile"] == "canberra" and len(doc["bells"]) == BELLS_IN_CANBERRA
