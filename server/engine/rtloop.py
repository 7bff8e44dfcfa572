"""The fixed-rate control loop: absolute deadlines, real-time priority where allowed, counters.

Like a sound card's callback contract: the loop calls ``tick()`` once per period, at deadlines
``t0 + k·period`` on the monotonic clock. It sleeps until a little before each deadline and spins
only that last fraction: a sleep alone wakes late, by the kernel's timer slack (50 µs for a
normal thread, which the loop sets to 1 ns for its own) and by the scheduler. The spin follows
how late the sleeps actually wake (1.5 × the latest overshoot, decaying towards it over a few
hundred ticks, between 20 µs and ``spin_s``): on a quiet host it is some 40 µs of each
millisecond, not a fixed fifth of it. Without SCHED_FIFO (a laptop's user, ``--no-realtime``)
the scheduler may take the core at any moment whatever the loop does, so it spins only the
20 µs. A tick that starts more
than a period late is a missed tick: the loop counts it and calls ``tick(n_due)`` with the number
of periods that have elapsed, so simulated time stays locked to the wall clock. Lateness (wake-up
minus deadline) and step time go into preallocated rings; ``summary()`` gives p50/p99/p99.9/max.

A loop given ``rest`` may rest when nothing can move: after a tick, ``rest()`` says how long the
ticks to come would change nothing (all bells asleep, no input); the loop then waits that long on
``wake`` instead of ticking, and an input sets ``wake``. The ticks it rested through are neither
late nor missed: they are counted (``rested_ticks``) and handed to the next ``tick(n_due)``, which
fast-forwards them, so engine time still follows the wall clock. The tick after a rest is late
only by how far it woke past the rest's end (and misses the ticks past it); woken by an input,
it is not late at all.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("carillon.engine")

RING = 65536  # ticks of history for percentiles (about a minute at 1 kHz)
MIN_SPIN_S = 20e-6  # the least the loop spins before a deadline


def request_fifo(priority: int = 50) -> str:
    """Ask for SCHED_FIFO for the calling thread. Returns ``"fifo"`` or ``"other"``; says once,
    in the log, why it was refused."""
    if not hasattr(os, "sched_setscheduler"):
        log.warning("SCHED_FIFO unavailable on this OS: running under the normal scheduler")
        return "other"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as e:
        log.warning("SCHED_FIFO refused (%s): running under the normal scheduler", e)
        return "other"
    return "fifo"


_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


def fine_timer_slack() -> int | None:
    """Set the calling thread's timer slack to 1 ns (Linux; a SCHED_FIFO thread has none
    anyway): its sleeps then wake within tens of µs, not the default 50 µs later. Returns the
    previous slack (ns) for ``restore_timer_slack``, or None where it cannot be set."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        before = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
        if before < 0 or libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
            return None
    except (OSError, AttributeError):
        return None
    return before


def restore_timer_slack(before: int | None) -> None:
    if before is not None:
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).prctl(_PR_SET_TIMERSLACK, before, 0, 0, 0)


def drop_fifo() -> None:
    """Back to the normal scheduler (the thread is leaving real-time work)."""
    if hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@dataclass
class Summary:
    """Loop figures: lateness in µs, counts, step time in µs."""

    ticks: int
    missed_ticks: int
    lateness_us: dict[str, float]
    step_us: dict[str, float]
    sched: str | None  # "fifo" or "other"; None: the loop has not asked yet (not run)
    recent: dict[str, object] | None = None  # ``live``: the ticks since the previous ``live``
    rested_ticks: int = 0  # ticks the loop rested through, nothing being able to move

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "lateness_us": self.lateness_us,
            "step_us": self.step_us,
            "sched": self.sched,
            "rested_ticks": self.rested_ticks,
        }
        if self.recent is not None:
            out["recent"] = self.recent
        return out


def _hist_percentiles(hist: np.ndarray, top: float) -> dict[str, float]:
    total = int(hist.sum())
    if total == 0:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    cum = np.cumsum(hist)
    out = {}
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        out[name] = min(_bin_value(int(np.searchsorted(cum, q * total))), top)
    out["max"] = top
    return out


def _percentiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    p50, p99, p999 = np.percentile(values, [50.0, 99.0, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p999": float(p999), "max": float(values.max())}


_BINS_PER_DECADE = 40
_BINS = 7 * _BINS_PER_DECADE  # 0.1 µs .. 1 s


def _bin(us: float) -> int:
    if us <= 0.1:
        return 0
    return min(_BINS - 1, int(math.log10(us * 10.0) * _BINS_PER_DECADE))


def _bin_value(k: int) -> float:
    """The upper edge (µs) of histogram bin ``k``."""
    return float(10.0 ** ((k + 1) / _BINS_PER_DECADE) / 10.0)


class TickStats:
    """Preallocated rings of lateness and step time (µs), log-spaced histograms of every tick
    since the start (cheap percentiles while running: ``live``), and counters."""

    def __init__(self, ring: int = RING) -> None:
        self.lateness_us = np.zeros(ring)
        self.step_us = np.zeros(ring)
        self.late_hist = np.zeros(_BINS, dtype=np.int64)
        self.step_hist = np.zeros(_BINS, dtype=np.int64)
        self.ticks = 0
        self.missed = 0
        self.rested = 0
        self.max_lateness_us = 0.0
        self.max_step_us = 0.0
        self.recent_hist = np.zeros(_BINS, dtype=np.int64)  # since the previous ``live``
        self.recent_max_us = 0.0
        self.recent_missed = 0

    def record(self, lateness_us: float, step_us: float) -> None:
        k = self.ticks % self.lateness_us.size
        self.lateness_us[k] = lateness_us
        self.step_us[k] = step_us
        b = _bin(lateness_us)
        self.late_hist[b] += 1
        self.recent_hist[b] += 1
        self.step_hist[_bin(step_us)] += 1
        self.ticks += 1
        if lateness_us > self.max_lateness_us:
            self.max_lateness_us = lateness_us
        if lateness_us > self.recent_max_us:
            self.recent_max_us = lateness_us
        if step_us > self.max_step_us:
            self.max_step_us = step_us

    def live(self, sched: str | None) -> Summary:
        """The summary from the histograms (percentiles to the bin: about 6 %), cheap enough to
        compute on the loop's own thread. Its ``recent``: the ticks since the previous call
        (their count, the missed ones, their lateness), so a change shows however long the run."""
        recent = {
            "ticks": int(self.recent_hist.sum()),
            "missed_ticks": self.missed - self.recent_missed,
            "lateness_us": _hist_percentiles(self.recent_hist, self.recent_max_us),
        }
        self.recent_hist[:] = 0
        self.recent_max_us = 0.0
        self.recent_missed = self.missed
        return Summary(
            self.ticks,
            self.missed,
            _hist_percentiles(self.late_hist, self.max_lateness_us),
            _hist_percentiles(self.step_hist, self.max_step_us),
            sched,
            recent,
            self.rested,
        )

    def summary(self, sched: str | None) -> Summary:
        n = min(self.ticks, self.lateness_us.size)
        late = _percentiles(self.lateness_us[:n])
        late["max"] = max(late["max"], self.max_lateness_us)
        return Summary(
            self.ticks, self.missed, late, _percentiles(self.step_us[:n]), sched, None, self.rested
        )


class _ProcessSettings:
    """What a running loop sets for the whole interpreter (a short switch interval, the cyclic
    collector off, the heap frozen out of it), held while any loop of the process runs: the
    first to start saves and sets them, the last to end restores them. (Two loops restoring
    each its own saved copy, in the wrong order, would leave the collector off for good.)"""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running = 0
        self._saved: tuple[float, bool] = (0.005, True)

    def enter(self) -> None:
        with self._lock:
            self._running += 1
            if self._running == 1:
                self._saved = (sys.getswitchinterval(), gc.isenabled())
                sys.setswitchinterval(1e-4)  # a loop gets the GIL back within 0.1 ms of waking
                gc.freeze()  # (the caller's warm-up did the full collection, outside real time)
                gc.disable()

    def leave(self) -> None:
        with self._lock:
            self._running -= 1
            if self._running == 0:
                switch, enabled = self._saved
                sys.setswitchinterval(switch)
                gc.unfreeze()
                if enabled:
                    gc.enable()


_settings = _ProcessSettings()


class FixedRateLoop:
    """Calls ``tick(n_due)`` every ``period_s`` until ``stop`` is set (or ``duration_s``).

    ``realtime`` asks for SCHED_FIFO for the loop's thread (and drops it at the end): ``sched``
    says what it got (``"fifo"`` or ``"other"``) from the moment ``run`` has asked, and is None
    before (nothing is known yet: a hello built then must not guess). While it runs, the cyclic
    garbage collector is off (reference counting still frees everything else); a
    young-generation collection runs every ``gc_every`` ticks right after a tick's work, where
    the slack is largest, and its cost shows in the step time.
    """

    def __init__(
        self,
        period_s: float = 1e-3,
        spin_s: float = 2e-4,
        realtime: bool = True,
        gc_every: int = 2000,
    ) -> None:
        if not 1e-4 <= period_s <= 0.1:
            raise ValueError(f"period_s must be within [1e-4, 0.1] s, got {period_s}")
        self.period_s = period_s
        self.spin_s = min(spin_s, period_s / 2)
        self.realtime = realtime
        self.gc_every = gc_every
        self.stats = TickStats()
        self.sched: str | None = None  # until run() has asked for it
        self.started_monotonic = 0.0  # time.monotonic() when run() started counting periods

    def run(
        self,
        tick: Callable[[int], None],
        stop: threading.Event,
        duration_s: float | None = None,
        rest: Callable[[], float] | None = None,
        wake: threading.Event | None = None,
    ) -> Summary:
        """Run on the calling thread; returns the loop's summary. With ``rest`` and ``wake``: after
        each tick ``wake`` is cleared and ``rest()`` asked for how long (s, whole periods) the
        ticks to come can change nothing; the loop waits that long, or until ``wake`` is set,
        and then ticks at once with every period passed (``tick(n_due)``)."""
        sched = self.sched = request_fifo() if self.realtime else "other"
        slack = fine_timer_slack()
        _settings.enter()
        period = self.period_s
        clock = time.perf_counter
        start = clock()
        self.started_monotonic = time.monotonic()  # the first deadline's origin, as the engine's
        deadline = start + period
        end = start + duration_s if duration_s is not None else float("inf")
        k = 0
        # Without SCHED_FIFO the scheduler may preempt the loop at any moment, and a spin buys
        # no precision worth its CPU (a fifth of a core at 200 µs): it spins the least.
        max_spin = self.spin_s if sched == "fifo" else min(self.spin_s, MIN_SPIN_S)
        min_spin = min(MIN_SPIN_S, max_spin)
        spin = max_spin  # until the sleeps have shown how late they wake
        decay = 1.0 - 1.0 / 256
        rested = False
        rest_end = 0.0  # when a rest that runs its course ends (its wake-up is late after it)
        woken = False  # the rest was ended by ``wake``: an input, not a deadline
        try:
            while not stop.is_set() and deadline <= end:
                if not rested:  # (after a rest, the tick is at once: nothing was waiting on it)
                    wake_at = deadline - spin
                    ahead = wake_at - clock()
                    if ahead > 0:
                        time.sleep(ahead)
                        overshoot = clock() - wake_at  # how late this sleep woke
                        spin = min(max_spin, max(min_spin, 1.5 * overshoot, spin * decay))
                    while clock() < deadline:
                        pass
                woke = clock()
                late = max(0.0, woke - deadline)
                due = 1 + int(late // period)
                if duration_s is not None:  # none past the run's end (a tick woken late by a
                    # busy machine would count them), to within rounding of the periods
                    due = min(due, 1 + int((end - deadline) / period + 1e-6))
                if rested:  # late only past the rest's own end; woken early, not late at all
                    late = 0.0 if woken else max(0.0, woke - rest_end)
                    overran = min(due - 1, int(late // period))
                    self.stats.missed += overran
                    self.stats.rested += due - 1 - overran
                elif due > 1:
                    self.stats.missed += due - 1
                tick(due)
                done = clock()
                self.stats.record(late * 1e6, (done - woke) * 1e6)
                deadline += due * period
                k += 1
                if self.gc_every and k % self.gc_every == 0:
                    gc.collect(0)
                rested = False
                if rest is not None and wake is not None:
                    wake.clear()  # before asking: an input from now on ends the rest at once
                    horizon = rest()
                    if horizon >= period:
                        rest_end = min(deadline + horizon, end)
                        woken = wake.wait(max(0.0, rest_end - clock()))
                        rested = True
        finally:
            _settings.leave()
            restore_timer_slack(slack)
            if sched == "fifo":
                drop_fifo()
        return self.stats.summary(sched)
