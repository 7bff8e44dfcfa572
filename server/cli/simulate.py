"""``carillon simulate ...``: one bell's static forces, sweeps, free motion and strike response.

The numbers come from ``dynamics.analysis`` in SI units; only the printed tables show degrees,
millimetres and note names. ``--json`` output keeps SI, with ``null`` for a non-finite value.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynamics import analysis as A
from dynamics import layout as L
from dynamics.calibrate import sweep_line
from profiles.figures import DEFAULT_PRESS_S, N_STRIKE_FORCES, STRIKE_FORCE_SPAN, static_row
from server.cli.common import bell_column, open_profile
from server.tools.report import CommandError, print_json, table

if TYPE_CHECKING:
    from profiles import Instrument


def _load(args: argparse.Namespace) -> tuple[Instrument, np.ndarray]:
    import profiles

    instrument = open_profile(args.profile)
    return instrument, profiles.to_params(instrument)


def _title(args: argparse.Namespace, instrument: Instrument, index: int) -> str:
    bell = instrument.bells[index]
    return f"{args.profile}, bell {bell.bell} ({bell.note})"


def _report_plot(args: argparse.Namespace, path: Path) -> None:
    # With --json, stdout holds the JSON and nothing else.
    print(f"plot: {path}", file=sys.stderr if args.json else sys.stdout)


# --- static ---------------------------------------------------------------------------------


def run_static(args: argparse.Namespace) -> int:
    instrument, params = _load(args)
    if args.bell is None:
        indices = list(range(len(instrument.bells)))
    else:
        indices = [bell_column(instrument, args.bell)]
    rows = [static_row(params, instrument, i) for i in indices]
    if args.json:
        print_json({"profile": args.profile, "bells": rows})
    else:
        print(f"static action of {args.profile} (force at the baton tip; travel at full stroke)")
        print(
            table(
                [
                    "bell",
                    "note",
                    "spring",
                    "break N",
                    "hold N",
                    "baton°",
                    "crank°",
                    "clapper°",
                    "clapper hold N",
                ],
                [
                    (
                        r["bell"],
                        r["note"],
                        r["spring"],
                        f"{r['break_force_n']:.2f}",
                        f"{r['hold_force_n']:.2f}",
                        f"{r['baton_deg']:.2f}",
                        f"{r['crank_deg']:.2f}",
                        f"{r['clapper_deg']:.2f}",
                        f"{r['clapper_hold_n']:.1f}",
                    )
                    for r in rows
                ],
            )
        )
    if args.plot is not None:
        from server.tools import plots

        if args.bell is None:
            path = plots.static_forces(
                [r["bell"] for r in rows],
                [r["break_force_n"] for r in rows],
                [r["hold_force_n"] for r in rows],
                args.plot,
                f"{args.profile}: static forces",
            )
        else:
            path = plots.static_curve(
                A.static_curve(params, indices[0]), args.plot, _title(args, instrument, indices[0])
            )
        _report_plot(args, path)
    return 0


# --- sweep ----------------------------------------------------------------------------------


def _samples(n: int, k: int = 8) -> list[int]:
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()))


def run_sweep(args: argparse.Namespace) -> int:
    instrument, params = _load(args)
    index = bell_column(instrument, args.bell)
    result = A.sweep(params, index, args.speed)
    line = sweep_line(result.down_tip_m, result.down_force_n, result.up_tip_m, result.up_force_n)
    if args.json:
        print_json(
            {
                "down": {"tip_m": result.down_tip_m, "force_n": result.down_force_n},
                "up": {"tip_m": result.up_tip_m, "force_n": result.up_force_n},
            }
        )
    curve = A.static_curve(params, index)
    if not args.json:
        print(
            f"sweep of {_title(args, instrument, index)} at {args.speed:g} m/s "
            "(finger force against tip position; static force alongside)"
        )
        rows = []
        for name, tips, forces, static in (
            ("down", result.down_tip_m, result.down_force_n, curve.down_n),
            ("up", result.up_tip_m, result.up_force_n, curve.up_n),
        ):
            for k in _samples(tips.size):
                rows.append(
                    (
                        name,
                        f"{1e3 * tips[k]:.2f}",
                        f"{forces[k]:.2f}",
                        f"{np.interp(tips[k], curve.tip_m, static):.2f}",
                    )
                )
        print(table(["pass", "tip mm", "force N", "static N"], rows))
        print(
            f"mean force: down {np.mean(result.down_force_n):.2f} N, "
            f"up {np.mean(result.up_force_n):.2f} N"
        )
        print(
            f"regression: down F = {line.down_slope_n_per_m / 100:.2f} N/cm · x + "
            f"{line.down_intercept_n:.2f} N, up F = {line.up_slope_n_per_m / 100:.2f} N/cm · x + "
            f"{line.up_intercept_n:.2f} N; down above up by {line.offset_n:.2f} N"
        )
    if args.plot is not None:
        from server.tools import plots

        _report_plot(
            args,
            plots.sweep(
                result,
                curve,
                line,
                args.plot,
                f"{_title(args, instrument, index)}, {args.speed:g} m/s",
            ),
        )
    return 0


# --- free motion ----------------------------------------------------------------------------


def run_free(args: argparse.Namespace) -> int:
    instrument, params = _load(args)
    index = bell_column(instrument, args.bell)
    motion = A.free_motion(params, index, duration_s=args.duration)
    if args.json:
        print_json({"t_s": motion.t_s, "tip_m": motion.tip_m, "settle_s": motion.settle_s})
    else:
        band_mm = 1e3 * L.SETTLE_BAND_M
        settle = (
            f"{motion.settle_s:.3f} s"
            if math.isfinite(motion.settle_s)
            else f"not within {args.duration:g} s"
        )
        print(f"free motion of {_title(args, instrument, index)}, released from full stroke")
        print(f"settles within ±{band_mm:g} mm of détente after: {settle}")
        times = [
            t
            for t in (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)
            if t <= motion.t_s[-1]
        ]
        rows = []
        for t in times:
            k = int(np.searchsorted(motion.t_s, t - 1e-9))
            rows.append((f"{motion.t_s[k]:.3f}", f"{1e3 * motion.tip_m[k]:.3f}"))
        print(table(["t s", "tip mm"], rows))
    if args.plot is not None:
        from server.tools import plots

        _report_plot(
            args,
            plots.free_motion(motion, L.SETTLE_BAND_M, args.plot, _title(args, instrument, index)),
        )
    return 0


# --- strike ---------------------------------------------------------------------------------


def run_strike(args: argparse.Namespace) -> int:
    instrument, params = _load(args)
    index = bell_column(instrument, args.bell)
    if args.forces is None:
        hold = A.static_curve(params, index, n_points=2).hold_force_n
        lo, hi = STRIKE_FORCE_SPAN
        forces = np.geomspace(lo * hold, hi * hold, N_STRIKE_FORCES)
    else:
        forces = np.asarray(args.forces)
    press = np.asarray(args.press if args.press is not None else DEFAULT_PRESS_S)
    response = A.strike_response(params, index, forces, press)
    points = [
        {"peak_force_n": f, "press_s": p, "impact_velocity_m_s": v}
        for f, p, v in zip(
            response.peak_force_n.tolist(),
            response.press_s.tolist(),
            response.impact_velocity_m_s.tolist(),
            strict=True,
        )
    ]
    note = _repeated(params, index, press, args.after) if args.after is not None else None
    if args.json:
        doc: dict[str, Any] = {"threshold_force_n": response.threshold_force_n, "points": points}
        if note is not None:
            doc["repeated"] = {
                "after_s": note.after_s,
                "press_s": note.press_times_s,
                "previous_n": note.previous_n,
                "from_rest_n": note.from_rest_n,
                "threshold_n": note.repeated_n,
            }
        print_json(doc)
    else:
        print(
            f"strike response of {_title(args, instrument, index)} "
            "(impact velocity m/s of the first strike; - = silent)"
        )
        print(
            "least force that sounds it: "
            + _newtons(response.threshold_force_n)
            + f" (a {response.threshold_press_s:g} s press)"
        )
        grid = response.impact_velocity_m_s.reshape(forces.size, press.size)
        rows: list[list[str | None]] = []
        for f, velocities in zip(forces, grid, strict=True):
            rows.append([f"{f:.1f}", *(f"{v:.3f}" if v > 0 else None for v in velocities)])
        rows.append(["threshold N", *(_newtons(t, "") for t in response.thresholds_n)])
        print(table(["peak N"] + [f"{p:g} s" for p in press], rows, [True] * (press.size + 1)))
        if note is not None:
            _print_repeated(note)
    if args.plot is not None:
        from server.tools import plots

        _report_plot(args, plots.strike(response, args.plot, _title(args, instrument, index)))
    return 0


def _repeated(params: np.ndarray, index: int, press: np.ndarray, after_s: float) -> A.RepeatedNote:
    try:
        return A.repeated_note(params, index, press, after_s)
    except ValueError as exc:
        raise CommandError(str(exc)) from None


def _print_repeated(note: A.RepeatedNote) -> None:
    print(
        f"repeated note: the press starts {note.after_s:g} s after a previous stroke "
        f"({A.PREVIOUS_STROKE:g} × the threshold from rest)"
    )
    print(
        table(
            ["press s", "previous N", "threshold from rest N", "threshold repeated N"],
            [
                (f"{p:g}", f"{prev:.1f}", _newtons(r, ""), _newtons(q, ""))
                for p, prev, r, q in zip(
                    note.press_times_s,
                    note.previous_n,
                    note.from_rest_n,
                    note.repeated_n,
                    strict=True,
                )
            ],
        )
    )


def _newtons(force_n: float, unit: str = " N") -> str:
    return f"{force_n:.1f}{unit}" if math.isfinite(force_n) else "none up to 5 kN"
