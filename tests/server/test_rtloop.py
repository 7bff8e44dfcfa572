"""The fixed-rate loop: counts, catch-up, percentiles, the scheduler it got."""

from __future__ import annotations

import gc
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from server.engine.rtloop import FixedRateLoop, TickStats, _hist_percentiles


def test_runs_for_its_duration_and_catches_up_missed_ticks() -> None:
    calls: list[int] = []
    slow = threading.Event()

    def tick(due: int) -> None:
        calls.append(due)
        if len(calls) == 50 and not slow.is_set():
            slow.set()
            time.sleep(0.02)  # the fault under test: one tick overruns by 20 periods

    loop = FixedRateLoop(1e-3, realtime=False)
    summary = loop.run(tick, threading.Event(), duration_s=0.3)
    assert summary.sched == "other"
    assert summary.missed_ticks >= 18
    assert max(calls) >= 19  # the overrun's periods were handed on, not lost
    assert sum(calls) == pytest.approx(300, abs=3)  # simulated time kept to the wall clock
    assert summary.ticks == len(calls)
    assert set(summary.lateness_us) == {"p50", "p99", "p999", "max"}
    assert summary.lateness_us["max"] >= 15000


def test_a_tick_that_overruns_the_end_hands_on_no_period_past_it() -> None:
    """Engine time ends with the run: a last tick woken late (a busy machine) is handed the
    periods up to the end, not those after it."""
    calls: list[int] = []

    def tick(due: int) -> None:
        calls.append(due)
        if len(calls) == 1:
            time.sleep(0.05)  # past the end of a 0.02 s run, by 30 periods

    summary = FixedRateLoop(1e-3, realtime=False).run(tick, threading.Event(), duration_s=0.02)
    # the first tick (on time, or late on a busy machine: then handed the periods passed), then
    # at most one more with the rest of the run's 20 periods, and none after
    assert sum(calls) == 20 and len(calls) <= 2, calls
    assert summary.ticks == len(calls)


def test_the_scheduler_is_unknown_until_the_loop_has_asked_for_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``sched`` is None before ``run`` (not a guess of "other"), then what the request got,
    from the first tick on."""
    from server.engine import rtloop

    monkeypatch.setattr(rtloop, "request_fifo", lambda: "fifo")  # as granted, without RT
    monkeypatch.setattr(rtloop, "drop_fifo", lambda: None)
    loop = FixedRateLoop(1e-3, realtime=True)
    assert loop.sched is None
    seen: list[str | None] = []
    stop = threading.Event()

    def tick(due: int) -> None:
        seen.append(loop.sched)
        stop.set()

    summary = loop.run(tick, stop)
    assert seen == ["fifo"] and summary.sched == "fifo" and loop.sched == "fifo"
    assert (
        FixedRateLoop(1e-3, realtime=False)
        .run(lambda due: None, threading.Event(), duration_s=0.01)
        .sched
        == "other"
    )


def test_stop_ends_the_loop() -> None:
    stop = threading.Event()
    n = 0

    def tick(due: int) -> None:
        nonlocal n
        n += due
        if n >= 20:
            stop.set()

    FixedRateLoop(1e-3, realtime=False).run(tick, stop)
    assert 20 <= n < 25


def test_overlapping_loops_leave_the_interpreter_as_they_found_it() -> None:
    """Two loops in one process (an engine per thread), the first started ending first: the
    collector is off and the switch interval short while either runs, and both come back after
    the last, whatever the order."""
    before = (sys.getswitchinterval(), gc.isenabled(), gc.get_freeze_count())
    stops = [threading.Event(), threading.Event()]
    running = [threading.Event(), threading.Event()]
    seen: list[tuple[float, bool]] = []

    def ticker(k: int) -> Callable[[int], None]:
        def tick(due: int) -> None:
            running[k].set()

        return tick

    threads = [
        threading.Thread(target=FixedRateLoop(1e-3, realtime=False).run, args=(ticker(k), stops[k]))
        for k in (0, 1)
    ]
    threads[0].start()
    assert running[0].wait(10.0)
    threads[1].start()
    assert running[1].wait(10.0)
    stops[0].set()
    threads[0].join(10.0)
    seen.append((sys.getswitchinterval(), gc.isenabled()))  # the second still runs
    stops[1].set()
    threads[1].join(10.0)
    assert len(seen) == 1 and seen[0][0] == pytest.approx(1e-4) and seen[0][1] is False
    assert (sys.getswitchinterval(), gc.isenabled(), gc.get_freeze_count()) == before


def test_live_percentiles_agree_with_exact_ones() -> None:
    stats = TickStats(ring=4096)
    rng = np.random.default_rng(1)
    late = rng.lognormal(3.0, 1.0, 4000)
    for x in late:
        stats.record(float(x), 100.0)
    live = stats.live("other").lateness_us
    exact = stats.summary("other").lateness_us
    for key in ("p50", "p99", "p999"):
        assert live[key] == pytest.approx(exact[key], rel=0.08), key
    assert live["max"] == exact["max"]
    assert _hist_percentiles(np.zeros(10, dtype=np.int64), 0.0)["p99"] == 0.0


def test_refuses_a_silly_period() -> None:
    with pytest.raises(ValueError, match="period_s"):
        FixedRateLoop(1.0)


def _slack_ns() -> int:
    import ctypes

    return int(ctypes.CDLL(None).prctl(30, 0, 0, 0, 0))  # PR_GET_TIMERSLACK, this thread


def test_the_loop_thread_sleeps_with_a_fine_timer_slack_and_restores_it() -> None:
    """A normal thread's sleeps wake up to 50 µs late (its timer slack): the loop sets its
    own to 1 ns while it runs (so it need spin less before each deadline), then puts it back."""
    seen: list[int] = []
    before = _slack_ns()
    loop = FixedRateLoop(1e-3, realtime=False)
    loop.run(lambda n: seen.append(_slack_ns()), threading.Event(), duration_s=0.01)
    assert seen and set(seen) == {1}
    assert _slack_ns() == before
