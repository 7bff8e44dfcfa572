"""Figures for ``carillon simulate ... --plot FILE.png`` (matplotlib, Agg backend: no display).

Imported only when a plot is asked for. Each function takes ``dynamics.analysis`` results in SI
units, draws tip positions in mm (cm for a sweep, as the papers do), saves to ``path`` (creating
its folder) and returns the absolute path it wrote.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from dynamics.analysis import FreeMotion, StaticCurve, StrikeResponse, Sweep
    from dynamics.calibrate import SweepLine


def _figure(title: str) -> tuple[Figure, Axes]:
    fig, ax = plt.subplots(figsize=(8.0, 5.0), layout="constrained")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _save(fig: Figure, path: Path) -> Path:
    path = Path(path).expanduser().resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path


def static_forces(
    bells: Sequence[int], break_n: Sequence[float], hold_n: Sequence[float], path: Path, title: str
) -> Path:
    """Breakaway and holding force (N, log scale) against bell number."""
    fig, ax = _figure(title)
    ax.plot(bells, break_n, "o-", ms=3, label="break: to move the baton from détente")
    ax.plot(bells, hold_n, "s-", ms=3, label="hold: at full stroke")
    ax.set_yscale("log")
    ax.set_xlabel("bell (1 = bourdon)")
    ax.set_ylabel("force at the baton tip (N)")
    ax.legend()
    return _save(fig, path)


def _static_lines(ax: Axes, curve: StaticCurve, style: str) -> None:
    mm = 1e3 * curve.tip_m
    ax.plot(mm, curve.down_n, style, color="C3", label="static, pressing down")
    ax.plot(mm, curve.up_n, style, color="C0", label="static, letting up")


def static_curve(curve: StaticCurve, path: Path, title: str) -> Path:
    """Force (N) to hold the baton still against tip position, going down and coming up."""
    fig, ax = _figure(f"{title}: static force")
    _static_lines(ax, curve, "-")
    ax.set_xlabel("tip travel from détente (mm)")
    ax.set_ylabel("force at the baton tip (N)")
    ax.legend()
    return _save(fig, path)


def sweep(result: Sweep, curve: StaticCurve, line: SweepLine, path: Path, title: str) -> Path:
    """Finger force (N) against tip position both ways as points, with each way's regression
    line (as the papers draw bell 9), the static curves dashed."""
    fig, ax = _figure(f"{title}: sweep")
    for tips, forces, slope, intercept, color, name in (
        (
            result.down_tip_m,
            result.down_force_n,
            line.down_slope_n_per_m,
            line.down_intercept_n,
            "C3",
            "down",
        ),
        (
            result.up_tip_m,
            result.up_force_n,
            line.up_slope_n_per_m,
            line.up_intercept_n,
            "C0",
            "up",
        ),
    ):
        cm = 1e2 * tips
        ax.plot(cm, forces, "o", ms=3, color=color, alpha=0.6, label=f"{name} stroke")
        x = np.array([0.0, float(cm.max())])
        ax.plot(
            x,
            intercept + slope * x / 1e2,
            "-",
            color=color,
            label=f"{name}: F = {slope / 1e2:.2f} x + {intercept:.2f} (N, x in cm)",
        )
    ax.plot(1e2 * curve.tip_m, curve.down_n, "--", color="C3", lw=0.8, label="static, down")
    ax.plot(1e2 * curve.tip_m, curve.up_n, "--", color="C0", lw=0.8, label="static, up")
    ax.set_xlabel("tip travel from détente (cm)")
    ax.set_ylabel("force at the baton tip (N)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def free_motion(motion: FreeMotion, band_m: float, path: Path, title: str) -> Path:
    """Tip position (mm) against time after release, with the settling band."""
    fig, ax = _figure(f"{title}: released from full stroke")
    ax.plot(motion.t_s, 1e3 * motion.tip_m, "-", lw=1.0, label="tip")
    band = 1e3 * band_m
    ax.axhspan(-band, band, color="C2", alpha=0.2, label=f"±{band:g} mm of détente")
    if np.isfinite(motion.settle_s):
        ax.axvline(
            motion.settle_s, color="C2", ls="--", label=f"settled after {motion.settle_s:.3f} s"
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tip travel from détente (mm)")
    ax.legend()
    return _save(fig, path)


def strike(response: StrikeResponse, path: Path, title: str) -> Path:
    """Impact velocity (m/s) against peak force (N), one line per press time, each press
    time's sounding threshold dotted and the least of them dashed."""
    fig, ax = _figure(f"{title}: first strike")
    for k, press in enumerate(response.press_times_s):
        on = response.press_s == press
        threshold = response.thresholds_n[k]
        label = f"press {press:g} s" + (
            f", sounds from {threshold:.1f} N" if np.isfinite(threshold) else ", silent"
        )
        ax.plot(
            response.peak_force_n[on],
            response.impact_velocity_m_s[on],
            "o-",
            ms=3,
            color=f"C{k}",
            label=label,
        )
        if np.isfinite(threshold):
            ax.axvline(threshold, color=f"C{k}", ls=":", lw=1.0)
    if np.isfinite(response.threshold_force_n):
        ax.axvline(
            response.threshold_force_n,
            color="k",
            ls="--",
            label=f"least sounding force: {response.threshold_force_n:.1f} N",
        )
    ax.set_xlabel("peak force of the press (N)")
    ax.set_ylabel("clapper impact velocity (m/s; 0 = silent)")
    ax.legend()
    return _save(fig, path)
