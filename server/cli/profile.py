"""``carillon profile ...``: list, show, validate, generate and calibrate instrument profiles.

Reading, checking, writing and fitting are the ``profiles`` package's; this module only asks and
reports. ``validate`` and ``calibrate`` exit 1 when the profile is invalid or a bell's fit (or a
dynamic target) did not converge, so scripts can tell that apart from a usage error (2).
``calibrate --measured FILE.csv`` takes its targets from a technician's measurements
(``profiles.measured``) and prints each target's error before and after.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import profiles
from server.cli.common import bell_column, open_profile
from server.tools.report import CommandError, print_json, table

if TYPE_CHECKING:
    from dynamics.calibrate import BellFit
    from profiles import Instrument
    from profiles.calibrate import TargetFigure


def _bell_summary(bell: Any) -> dict[str, Any]:
    return {
        "bell": bell.bell,
        "note": bell.note,
        "weight_kg": bell.weight_kg,
        "spring": bell.spring.kind,
    }


def run_list(args: argparse.Namespace) -> int:
    rows = []
    for name in profiles.shipped():
        instrument = profiles.load(name)
        rows.append((name, instrument.name, instrument.place, len(instrument.bells)))
    print(table(["profile", "name", "place", "bells"], rows))
    return 0


def run_show(args: argparse.Namespace) -> int:
    instrument = open_profile(args.name)
    if args.bell is not None:
        return _show_bell(args, instrument, bell_column(instrument, args.bell))
    bells = [_bell_summary(b) for b in instrument.bells]
    if args.json:
        print_json(
            {
                "profile": args.name,
                "name": instrument.name,
                "place": instrument.place,
                "bells": bells,
            }
        )
        return 0
    springs = [b["spring"] for b in bells]
    print(
        f"{instrument.name}, {instrument.place}: {len(bells)} bells, "
        f"{bells[0]['note']}..{bells[-1]['note']}; springs: "
        + ", ".join(f"{springs.count(k)} {k}" for k in ("forward", "return", "none"))
    )
    print(
        table(
            ["bell", "note", "weight kg", "spring"],
            [(b["bell"], b["note"], f"{b['weight_kg']:.0f}", b["spring"]) for b in bells],
        )
    )
    return 0


def _show_bell(args: argparse.Namespace, instrument: Instrument, index: int) -> int:
    from dynamics import layout as L

    bell = instrument.bells[index]
    resolved = bell.model_dump(mode="json")
    column = profiles.to_params(instrument)[:, index]
    params = {name: float(v) for name, v in zip(L.PARAM_NAMES, column, strict=True)}
    if args.json:
        print_json({"profile": args.name, "bell": resolved, "params": params})
        return 0
    print(f"{instrument.name}: bell {bell.bell} ({bell.note}), resolved (SI units)")
    print(table(["field", "value"], _flatten(resolved)))
    print()
    print("as the dynamics sees it (dynamics.layout params)")
    print(table(["param", "value"], [(k, f"{v:.6g}") for k, v in params.items()]))
    return 0


def _flatten(value: Any, prefix: str = "") -> list[tuple[str, object]]:
    if isinstance(value, dict):
        out: list[tuple[str, object]] = []
        for k, v in value.items():
            out += _flatten(v, f"{prefix}{k}.")
        return out
    shown = f"{value:.6g}" if isinstance(value, float) else value
    return [(prefix.rstrip("."), shown)]


def run_validate(args: argparse.Namespace) -> int:
    try:
        instrument = open_profile(args.name)
    except profiles.ProfileError as exc:
        print(f"invalid: {exc}", file=sys.stderr)
        return 1
    print(f"ok: {instrument.id} ({len(instrument.bells)} bells)")
    return 0


def _check_out(out: Path) -> None:
    # Before any fitting: finding out afterwards would waste the whole calibration.
    if not out.resolve().parent.is_dir():
        raise CommandError(f"--out {out}: there is no folder {out.resolve().parent}")


def run_generate(args: argparse.Namespace) -> int:
    _check_out(args.out)
    if not args.bell_list.is_file():
        raise FileNotFoundError(f"no bell list at {args.bell_list}")
    try:
        rows = profiles.read_bell_list(args.bell_list)
    except ValueError as exc:  # names the line and column
        raise CommandError(str(exc)) from None
    id_ = args.id or _slug(args.out.stem)
    instrument = profiles.generate(
        rows, id=id_, name=args.name, place=args.place, transposition_semitones=args.transposition
    )
    status = 0
    if args.calibrate:
        instrument, status = _calibrate(instrument)
    _write(instrument, args.out)
    return status


def _slug(text: str) -> str:
    slug = re.sub(r"[^a-z0-9_-]+", "-", text.lower()).strip("-_")
    if not slug:
        raise CommandError(f"cannot make a profile id from {text!r}: give --id")
    return slug


def run_calibrate(args: argparse.Namespace) -> int:
    _check_out(args.out)
    instrument = open_profile(args.name)
    bells = None
    if args.measured is not None:
        if not args.measured.is_file():
            raise CommandError(f"--measured {args.measured}: no such file")
        try:
            measured = profiles.read_measured(args.measured, instrument)
            bells = sorted(measured.break_force_n)
            instrument = profiles.with_targets(instrument, measured)
        except ValueError as exc:  # names the line and column
            raise CommandError(str(exc)) from None
    before = profiles.target_figures(instrument, bells)
    calibrated, status = _calibrate(instrument)
    after = profiles.target_figures(calibrated, bells)
    _print_targets(before, after)
    _write(calibrated, args.out)
    return status


def _print_targets(before: list[TargetFigure], after: list[TargetFigure]) -> None:
    print("targets (before: the profile as it was; after: as calibrated)")
    print(
        table(
            ["target", "wanted", "before", "after", "error before", "error after"],
            [
                (
                    b.name + f" {b.unit}",
                    f"{b.wanted:.2f}",
                    f"{b.got:.2f}",
                    f"{a.got:.2f}",
                    f"{b.error:+.2f}",
                    f"{a.error:+.2f}",
                )
                for b, a in zip(before, after, strict=True)
            ],
        )
    )


def _write(instrument: Instrument, out: Path) -> None:
    profiles.save(instrument, out)
    print(f"wrote: {out.resolve()} ({len(instrument.bells)} bells)")


def _calibrate(instrument: Instrument) -> tuple[Instrument, int]:
    """Fit every bell with a progress bar on stderr, and the instrument's laws to its dynamic
    targets (each step named on stderr); print the fits; status 1 if any failed."""
    from tqdm import tqdm  # type: ignore[import-untyped]  # no stubs in the venv

    targets = profiles.targets_n(instrument)
    with tqdm(
        total=len(instrument.bells), unit="bell", desc="calibrate", file=sys.stderr, leave=True
    ) as bar:

        def tick(fit: BellFit) -> None:
            bar.set_postfix_str(f"bell {instrument.bells[fit.index].bell}")
            bar.update(1)

        def stage(text: str) -> None:
            bar.write(f"calibrate: {_bell_numbers(instrument, text)}", file=sys.stderr)

        calibrated, fit = profiles.calibrate(instrument, progress=tick, stage=stage)
    rows = []
    for bell_fit in fit.bells:
        bell = calibrated.bells[bell_fit.index]
        rows.append(
            (
                bell.bell,
                bell.note,
                bell.spring.kind,
                f"{targets[bell_fit.index]:.2f}",
                f"{bell_fit.break_force_n:.2f}",
                f"{100.0 * bell_fit.spring_share:.0f}",
                f"{bell_fit.clapper_hold_n:.1f}",
                bell_fit.iterations,
                "yes" if bell_fit.converged else "NO",
            )
        )
    print(
        table(
            [
                "bell",
                "note",
                "spring",
                "target N",
                "break N",
                "spring %",
                "clapper hold N",
                "iterations",
                "converged",
            ],
            rows,
        )
    )
    laws = fit.laws
    print(
        f"laws: forward springs' exponent {laws.forward_exponent:.3f}, pivot friction "
        f"{laws.friction_pivot * 1e3:.4f} N per kN of clapper load, cable damping "
        f"{laws.cable_damping_ratio:.4f} of critical"
    )
    failed = [calibrated.bells[f.index].bell for f in fit.bells if not f.converged]
    if failed:
        print(
            f"carillon: {len(failed)} bell(s) did not converge: "
            + ", ".join(str(b) for b in failed),
            file=sys.stderr,
        )
        return calibrated, 1
    if not fit.converged:
        print(
            "carillon: a dynamic target is out of the laws' reach (see the targets table)",
            file=sys.stderr,
        )
        return calibrated, 1
    return calibrated, 0


def _bell_numbers(instrument: Instrument, text: str) -> str:
    """'bell column 8' (the fit's words) as 'bell 9' (the carillon's)."""
    return re.sub(
        r"bell column (\d+)", lambda m: f"bell {instrument.bells[int(m.group(1))].bell}", text
    )
