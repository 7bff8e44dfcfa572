"""``carillon sound render``: one strike of one bell to a WAV file.

::

    carillon sound render --profile NAME --bell N --velocity M_PER_S [--seconds S] --out FILE.wav

The strike is rendered by ``server.sound.export.to_wav`` (the recordings' WAV export:
``server.sound.model`` and a 16-bit file peaking at −1 dBFS, 48 kHz), with the bell's Hertzian
contact at that speed. Without ``--seconds`` the file lasts until every mode is 60 dB under the
strike's loudest. A bell the profile lacks, or a velocity outside 0–5 m/s, is refused by name;
nothing is written then. Prints one line: ``FILE.wav: bell N (NOTE) at V m/s, S s, 48000 Hz``."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from server.cli.common import open_profile
from server.tools.report import CommandError

MAX_VELOCITY_M_S = 5.0
MAX_SECONDS = 600.0
SAMPLE_RATE = 48000


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``sound`` (``render``) to ``carillon``'s subcommands."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "sound", help="the bells' sound: render one strike to a WAV file"
    )
    cmds = p.add_subparsers(dest="what", required=True, metavar="render")
    r: argparse.ArgumentParser = cmds.add_parser(
        "render",
        help="one strike of one bell to a WAV file (the exports' renderer)",
        description="Render one strike of one bell to a 16-bit mono WAV file at 48 kHz.",
    )
    r.add_argument("--profile", required=True, help="a shipped profile's name or a file")
    r.add_argument("--bell", type=int, required=True, metavar="N", help="bell number")
    r.add_argument(
        "--velocity",
        type=float,
        required=True,
        metavar="M_PER_S",
        help=f"clapper impact speed, 0–{MAX_VELOCITY_M_S:g} m/s",
    )
    r.add_argument(
        "--seconds",
        type=float,
        metavar="S",
        help="length of the file (default: until the strike has rung out)",
    )
    r.add_argument("--out", type=Path, required=True, metavar="FILE.wav")
    r.set_defaults(run=run_render)
    return r


def render_strike(
    profile: str, bell: int, velocity_m_s: float, out: Path, seconds: float | None = None
) -> dict[str, Any]:
    """Render one strike to ``out``; what was written (bell, note, velocity, seconds, rate,
    gain). ``CommandError`` names a bad bell, velocity or length before anything is written."""
    from server.sound import export

    if not (math.isfinite(velocity_m_s) and 0.0 <= velocity_m_s <= MAX_VELOCITY_M_S):
        raise CommandError(f"--velocity {velocity_m_s:g} m/s is outside 0–{MAX_VELOCITY_M_S:g} m/s")
    if seconds is not None and not (math.isfinite(seconds) and 0.0 < seconds <= MAX_SECONDS):
        raise CommandError(f"--seconds {seconds:g} must be above 0 and at most {MAX_SECONDS:g}")
    instrument = open_profile(profile)
    numbers = [b.bell for b in instrument.bells]
    if bell not in numbers:
        raise CommandError(
            f"profile {instrument.id!r} has no bell {bell} "
            f"(its bells are {min(numbers)}..{max(numbers)})"
        )
    strike = {
        "type": "strike",
        "seq": 1,
        "bell": bell,
        "t": 0.0,
        "velocity_m_s": velocity_m_s,
        "contact_s": 0.0,
        "still_moving": False,
        "resting": False,
    }
    report = export.to_wav(out, [strike], instrument, SAMPLE_RATE, t0=0.0, duration_s=seconds)
    note = instrument.bells[instrument.bell_index(bell)].note
    return {
        "out": str(out),
        "bell": bell,
        "note": note,
        "velocity_m_s": velocity_m_s,
        "seconds": report.duration_s,
        "sample_rate": SAMPLE_RATE,
        "gain": report.gain,
    }


def run_render(args: argparse.Namespace) -> int:
    done = render_strike(args.profile, args.bell, args.velocity, args.out, args.seconds)
    print(
        f"{done['out']}: bell {done['bell']} ({done['note']}) at {done['velocity_m_s']:g} m/s, "
        f"{done['seconds']:.3f} s, {done['sample_rate']} Hz"
    )
    return 0
