"""``carillon bench soak``, short: a real server, 50 listeners and a teacher for ~6 s; nothing
lost or twice at any of them, memory growth bounded, the loop's lateness reported window by window.
The ten-minute run is the command (docs/benchmarks.md, "Soak")."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from server.bench.soak import rss_mb, slope_per_min
from server.cli import main
from server.engine.rtloop import TickStats

LISTENERS = 50


def test_a_short_soak_loses_nothing_and_stays_flat(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "bench",
            "soak",
            "--minutes",
            "0.1",
            "--listeners",
            str(LISTENERS),
            "--sample-s",
            "1",
            "--warmup-s",
            "2",
            "--window-s",
            "2",
            "--json",
        ]
    )
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1  # --json: the JSON line only
    r = json.loads(out[0])
    assert code == 0 and r["ok"] is True
    assert r["notes"] == 36 and r["strikes"] >= r["notes"]  # 6 a second for 6 s; rebounds add
    assert r["room_strikes"] == r["strikes"]
    assert (r["lost"], r["duplicated"], r["closed_early"]) == (0, 0, 0)
    assert r["delivered"] == LISTENERS * r["strikes"]  # every listener: exactly the room's seqs
    t = r["teacher"]
    assert (t["delivered"], t["lost"], t["duplicated"]) == (r["strikes"], 0, 0)
    assert t["frames_hz"] > 10 and t["health"] >= 10  # state stream on; health every 0.5 s
    assert r["engine_restarted"] is False and r["engine_starts"] == 1
    for k in ("server", "engine"):
        m = r["memory_mb"][k]
        assert 20 < m["start"] <= m["peak"] < 2000 and m["end"] <= m["peak"]
        assert abs(m["growth"]) < 40.0, (k, m)  # generous: a leak per strike would show here
        assert math.isfinite(m["slope_mb_min"])
    ws = r["windows"]
    assert len(ws) == 3 and ws[0]["start_s"] == 0 and ws[-1]["end_s"] >= 6
    assert sum(w["strikes"] for w in ws) == r["strikes"]
    for w in ws:
        assert w["health"] >= 2  # ~4 a window of 2 s
        assert 0 < w["late_p99_us"] <= w["late_p99_worst_us"] <= w["late_max_us"]
        assert w["missed_ticks"] >= 0 and w["engine_cpu_pct"] > 0
    late = r["lateness_us"]
    assert late["first"]["p99"] == ws[0]["late_p99_us"]
    assert late["last"]["p99"] == ws[-1]["late_p99_us"]
    assert late["max"] == max(w["late_max_us"] for w in ws)
    assert r["cpu_pct"]["server"] > 0 and r["cpu_pct"]["engine"] > 0
    assert r["machine"].startswith(f"{os.cpu_count()} cpu") and r["date"].endswith("UTC")


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--minutes", "121"], "--minutes must be within (0, 120]"),
        (["--listeners", "0"], "--listeners must be within 1..2000"),
        (["--rate", "51"], "--rate at most 50"),
        (["--sample-s", "0.1"], "--sample-s must be within 0.2..60"),
        (["--window-s", "0.5"], "--window-s >= 1"),
    ],
)
def test_bad_arguments_are_refused(
    capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    assert main(["bench", "soak", *argv]) == 2  # refused before any server starts
    assert needle in capsys.readouterr().err


def test_the_loops_recent_window_is_since_the_previous_health() -> None:
    stats = TickStats(ring=4096)
    for _ in range(1000):
        stats.record(10.0, 5.0)
    first = stats.live("other")
    assert first.recent is not None and first.recent["ticks"] == 1000
    for _ in range(500):
        stats.record(5000.0, 5.0)  # a slow stretch, late in a long run
    stats.missed += 3
    second = stats.live("other")
    recent = second.recent
    assert recent is not None and recent["ticks"] == 500 and recent["missed_ticks"] == 3
    late = recent["lateness_us"]
    assert isinstance(late, dict) and late["p99"] == pytest.approx(5000.0, rel=0.07)
    assert late["max"] == 5000.0
    assert second.lateness_us["p50"] == pytest.approx(10.0, rel=0.07)  # since the start
    assert second.as_dict()["recent"] == recent
    third = stats.live("other").recent
    assert third is not None and third["ticks"] == 0 and third["missed_ticks"] == 0
    assert "recent" not in stats.summary("other").as_dict()  # the final summary: none


def test_memory_and_slope_helpers() -> None:
    assert 1.0 < rss_mb(os.getpid()) < 10_000.0
    t = [0.0, 60.0, 120.0, 180.0]
    assert slope_per_min(t, [100.0, 101.0, 102.0, 103.0]) == pytest.approx(1.0)
    noisy = list(100.0 + np.array([0.2, -0.2, 0.2, -0.2]))
    assert abs(slope_per_min(t, noisy)) < 0.2
    assert math.isnan(slope_per_min(t[:2], [1.0, 2.0]))
