"""``carillon bench loop --json`` keeps its shape (a short run: a shape test, not a timing)."""

from __future__ import annotations

import json

import pytest

from server.cli import main


def test_bench_loop_json_shape(capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["bench", "loop", "--seconds", "2", "--clients", "3", "--json"])
    doc = json.loads(capsys.readouterr().out)
    # it fails (1) exactly when some stroke did not sound once in some run
    assert status == (0 if doc["every_stroke_once"] else 1)
    assert doc["every_stroke_once"] == all(
        r["strokes_sounded_once"] == r["strokes"] for r in doc["runs"]
    )
    assert set(doc["lateness_us"]) == {"p50", "p99", "p999", "max"}
    assert isinstance(doc["missed_ticks"], int)
    assert set(doc["strike_latency_ms"]) == {"p50", "p99"}
    assert doc["sched"] in ("fifo", "other")
    assert len(doc["runs"]) == 4
    assert {(r["load_clients"] > 0) for r in doc["runs"]} == {True, False}
    for run in doc["runs"]:
        assert run["strokes"] >= 3 and run["strikes"] >= 0
        assert set(run["strike_latency_ms"]) >= {"p50", "p99"}
        # from the impact (the engine's time of it) to the client: after it, and not long
        assert run["impact_latency_ms"]["n"] == run["strikes"]
        assert run["strikes"] == 0 or 0.0 < run["impact_latency_ms"]["p50"] < 1000.0
        assert (
            run["strokes_sounded_once"] + run["strokes_silent"] + run["strokes_doubled"]
            == (run["strokes"])
        )
    idle = doc["idle"]
    assert 0.0 <= idle["engine_cpu_percent"] < idle["engine_with_device_cpu_percent"]
    assert idle["device_hz"] == 1000.0
    # the chain works end to end, in the run with the ordinary scheduler and no load: that every
    # stroke sounds exactly once in every run is the bench's own figure (under SCHED_FIFO, and
    # on a machine overloaded by two test runs, a real-time loop still loses strokes: issue 16),
    # and the lockstep test of tests/server/test_haptic_loop.py asserts it exactly
    plain = next(r for r in doc["runs"] if r["sched"] == "other" and not r["load_clients"])
    assert plain["strikes"] >= 1 and plain["strike_latency_ms"]["p50"] > 0
    assert doc["peers"]["bare_loop"]["lateness_us"]["p99"] >= 0
