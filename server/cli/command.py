"""The ``carillon`` command line: argument wiring, and the helpers its commands share.

::

    carillon simulate static|sweep|free|strike --profile NAME ...
    carillon profile list|show|validate|generate|calibrate ...
    carillon bench dynamics|loop|fanout|sound ...
    carillon sound render --profile NAME --bell N --velocity M_PER_S --out FILE.wav
    carillon serve ...  /  carillon engine ...  /  carillon device-sim ...
    carillon screenshots [PAGE ...]

Each command prints an aligned table, or with ``--json`` only its JSON on stdout (``inf`` and
``nan`` become ``null``: JSON has neither). A user's mistake (unknown profile, absent bell, bad
argument, unwritable file) prints one line ``carillon: error: ...`` on stderr and exits 2.

The commands live in ``server.cli.simulate`` and ``server.cli.profile``, imported only when run, so
``carillon --help`` does not pay for numba, and matplotlib loads only for ``--plot``.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from server.cli.common import open_profile, positive_float, positive_floats
from server.tools.report import CommandError, print_json, table

PROG = "carillon"
Handler = Callable[[argparse.Namespace], int]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    # argparse prints the whole usage and exits; we want one line, and main() to return.
    def error(self, message: str) -> NoReturn:
        raise _UsageError(f"{message} (see '{self.prog} --help')")


# --- wiring ---------------------------------------------------------------------------------


def _lazy(module: str, function: str) -> Handler:
    def run(args: argparse.Namespace) -> int:
        handler: Handler = getattr(importlib.import_module(f"server.{module}"), function)
        return handler(args)

    return run


def _output_options(p: argparse.ArgumentParser, plot: bool = True) -> None:
    p.add_argument("--json", action="store_true", help="print only JSON on stdout")
    if plot:
        p.add_argument(
            "--plot",
            metavar="FILE.png",
            type=Path,
            help="save a figure there and print 'plot: <absolute path>'",
        )


def _simulate_parsers(sub: Any) -> None:
    sim = sub.add_parser("simulate", help="what one bell's action does (SI units)")
    cmds = sim.add_subparsers(dest="what", required=True, metavar="static|sweep|free|strike")

    def command(name: str, help_: str, bell_required: bool) -> argparse.ArgumentParser:
        p: argparse.ArgumentParser = cmds.add_parser(name, help=help_, description=help_)
        p.add_argument("--profile", required=True, metavar="NAME", help="profile name or path")
        p.add_argument(
            "--bell", type=int, required=bell_required, metavar="N", help="bell number, 1 = bourdon"
        )
        _output_options(p)
        p.set_defaults(run=_lazy("cli.simulate", f"run_{name}"))
        return p

    command("static", "breakaway and holding forces and full-stroke travel, per bell", False)
    p = command("sweep", "force felt while a finger moves the tip at constant speed", True)
    p.add_argument(
        "--speed", type=positive_float, required=True, metavar="M_PER_S", help="tip speed, m/s"
    )
    p = command(
        "free",
        "the tip after release from full stroke; settle_s null if it never settles within ±1 mm",
        True,
    )
    p.add_argument(
        "--duration",
        type=positive_float,
        default=8.0,
        metavar="S",
        help="seconds to simulate (default 8)",
    )
    p = command(
        "strike",
        "impact velocity over peak force × press time, and the least peak "
        "force that sounds the bell (threshold_force_n null if none up to 5 kN)",
        True,
    )
    p.add_argument(
        "--forces",
        type=positive_floats,
        metavar="N,N,...",
        help="peak forces, N (default: 0.5–4 × the bell's holding force)",
    )
    p.add_argument(
        "--press",
        type=positive_floats,
        metavar="S,S,...",
        help="press durations, s (default 0.05,0.1,0.2,0.4)",
    )
    p.add_argument(
        "--after",
        type=positive_float,
        metavar="S",
        help="a repeated note: the press starts S s after a previous stroke "
        "(1.5 × the threshold from rest)",
    )


def _profile_parsers(sub: Any) -> None:
    prof = sub.add_parser("profile", help="list, inspect, validate, generate, calibrate profiles")
    cmds = prof.add_subparsers(
        dest="what", required=True, metavar="list|show|validate|generate|calibrate"
    )

    p = cmds.add_parser("list", help="shipped profiles")
    p.set_defaults(run=_lazy("cli.profile", "run_list"))

    p = cmds.add_parser("show", help="an instrument's bells, or one bell's resolved parameters")
    p.add_argument("name", metavar="NAME", help="profile name or path")
    p.add_argument("--bell", type=int, metavar="N")
    _output_options(p, plot=False)
    p.set_defaults(run=_lazy("cli.profile", "run_show"))

    p = cmds.add_parser("validate", help="check a profile; exit 1 if it is invalid")
    p.add_argument("name", metavar="PATH_OR_NAME")
    p.set_defaults(run=_lazy("cli.profile", "run_validate"))

    p = cmds.add_parser("generate", help="a profile from a bell list (CSV)")
    p.add_argument("bell_list", metavar="BELL_LIST.csv", type=Path)
    p.add_argument("--name", required=True, help="the instrument's name")
    p.add_argument("--place", required=True)
    p.add_argument("--id", help="short name, e.g. 'canberra' (default: from --out's file name)")
    p.add_argument(
        "--transposition",
        type=int,
        required=True,
        metavar="SEMITONES",
        help="sounding minus written pitch",
    )
    p.add_argument("--out", required=True, type=Path, metavar="FILE.json")
    p.add_argument("--calibrate", action="store_true", help="also fit every bell's action")
    p.set_defaults(run=_lazy("cli.profile", "run_generate"))

    p = cmds.add_parser("calibrate", help="fit every bell's action; exit 1 if any fails")
    p.add_argument("name", metavar="NAME_OR_PATH")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.json")
    p.add_argument(
        "--measured",
        type=Path,
        metavar="FILE.csv",
        help="fit to these measurements (docs/model.md: bell,measure,x,value)",
    )
    p.set_defaults(run=_lazy("cli.profile", "run_calibrate"))


def _bench_parsers(sub: Any) -> None:
    bench = sub.add_parser("bench", help="timings")
    cmds = bench.add_subparsers(
        dest="what", required=True, metavar="dynamics|loop|fanout|soak|sound"
    )
    p = cmds.add_parser("dynamics", help="ns per bell-step: numba, numpy, solve_ivp")
    p.add_argument("--profile", default="canberra", metavar="NAME")
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=0.5,
        metavar="S",
        help="simulated seconds per run (default 0.5)",
    )
    p.add_argument("--repeats", type=int, default=3, metavar="K", help="runs, best kept")
    _output_options(p, plot=False)
    p.set_defaults(run=run_bench)
    p = cmds.add_parser("loop", help="engine tick lateness and strike latency, idle and loaded")
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=10.0,
        metavar="S",
        help="length of each of the four runs (default 10)",
    )
    p.add_argument(
        "--clients",
        type=int,
        default=200,
        metavar="N",
        help="WebSocket clients of the load (default 200)",
    )
    _output_options(p, plot=False)
    p.set_defaults(run=run_bench_loop)
    p = cmds.add_parser("fanout", help="strike delivery from one performer to many listeners")
    p.add_argument(
        "--listeners",
        type=int,
        default=1000,
        metavar="N",
        help="listener connections (default 1000, at most 2000)",
    )
    p.add_argument(
        "--viewers",
        type=int,
        default=10,
        metavar="V",
        help="state-stream viewers, teacher role (default 10, at most 100)",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=20.0,
        metavar="S",
        help="length of the performance (default 20, at most 120)",
    )
    p.add_argument(
        "--rate",
        type=positive_float,
        default=8.0,
        metavar="R",
        help="notes a second (default 8, at most 50)",
    )
    p.add_argument("--no-viser", action="store_true", help="serve without the 3D view")
    p.add_argument(
        "--redis",
        metavar="URL",
        help="serve with --workers processes sharing the room through this Redis (its keys "
        "for the room are written), after the same load on one process, the peer",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        metavar="N",
        help="server processes with --redis (default 2)",
    )
    p.add_argument(
        "--client",
        choices=("light", "asyncio"),
        default="light",
        help="load generator: frames read by hand under the websockets sans-I/O "
        "handshake (default), or the websockets asyncio client",
    )
    _output_options(p, plot=False)
    p.set_defaults(run=run_bench_fanout)
    p = cmds.add_parser(
        "soak",
        help="a long performance to 200 listeners and a teacher: "
        "nothing lost, memory flat, loop lateness steady",
    )
    p.add_argument(
        "--minutes",
        type=positive_float,
        default=10.0,
        metavar="M",
        help="length of the performance (default 10, at most 120)",
    )
    p.add_argument(
        "--listeners",
        type=int,
        default=200,
        metavar="N",
        help="listener connections (default 200, at most 2000)",
    )
    p.add_argument(
        "--rate",
        type=positive_float,
        default=6.0,
        metavar="R",
        help="notes a second across the clavier (default 6, at most 50)",
    )
    p.add_argument("--viser", action="store_true", help="serve with the 3D view (default off)")
    p.add_argument(
        "--client",
        choices=("light", "asyncio"),
        default="light",
        help="the listeners' load generator (as bench fanout's; default light)",
    )
    p.add_argument(
        "--sample-s",
        type=positive_float,
        default=5.0,
        metavar="S",
        help="memory and CPU sampled every S seconds (default 5)",
    )
    p.add_argument(
        "--warmup-s",
        type=float,
        default=None,
        metavar="S",
        help="memory slope fitted after this (default 60)",
    )
    p.add_argument(
        "--window-s",
        type=float,
        default=None,
        metavar="S",
        help="table rows: lateness, CPU, memory per window (default 60)",
    )
    p.add_argument("--json", action="store_true", help="print only the JSON line on stdout")
    p.set_defaults(run=_lazy("bench.soak", "run"))
    p = cmds.add_parser(
        "sound",
        help="ringing strikes the AudioWorklet renders in real time "
        "in Chromium; the Python renderer's real-time factor",
    )
    p.add_argument(
        "--strikes",
        default="15,30,60,90,120,180,240,360,480,720",
        metavar="N,N,...",
        help="strikes ringing at once, a browser run each "
        "(default 15,30,60,90,120,180,240,360,480,720; each at most 2000)",
    )
    p.add_argument(
        "--render-seconds",
        type=positive_float,
        default=3.0,
        metavar="S",
        help="audio rendered per browser run (default 3, at most 60)",
    )
    p.add_argument(
        "--seconds",
        type=positive_float,
        default=60.0,
        metavar="S",
        help="length of the recorded performance (default 60, at most 600)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        metavar="K",
        help="Python renders, the median kept (default 3)",
    )
    p.add_argument("--json", action="store_true", help="print only the JSON line on stdout")
    p.set_defaults(run=_lazy("bench.sound", "run"))


def run_bench_fanout(args: argparse.Namespace) -> int:
    """``carillon bench fanout``: ``server.bench.fanout.bench_fanout``."""
    from server.bench.fanout import MAX_LISTENERS, MAX_RATE, MAX_SECONDS, MAX_VIEWERS, bench_fanout

    if not 1 <= args.listeners <= MAX_LISTENERS:
        raise CommandError(f"--listeners must be within 1..{MAX_LISTENERS}, got {args.listeners}")
    if not 0 <= args.viewers <= MAX_VIEWERS:
        raise CommandError(f"--viewers must be within 0..{MAX_VIEWERS}, got {args.viewers}")
    if args.seconds > MAX_SECONDS or args.rate > MAX_RATE:
        raise CommandError(f"--seconds at most {MAX_SECONDS:g}, --rate at most {MAX_RATE:g}")
    if not 1 <= args.workers <= 16:
        raise CommandError(f"--workers must be within 1..16, got {args.workers}")
    r = bench_fanout(
        args.listeners,
        args.viewers,
        args.seconds,
        args.rate,
        viser=not args.no_viser,
        client=args.client,
        workers=args.workers if args.redis else 1,
        redis=args.redis,
    )
    if args.json:
        print_json(r)
        return 0

    def ms(d: dict[str, float]) -> list[str]:
        return [f"{d[k]:.1f}" if math.isfinite(d[k]) else "-" for k in ("p50", "p99", "max")]

    rows = [
        (
            "listeners",
            r["listeners"],
            r["delivered"],
            r["lost"],
            r["duplicated"],
            *ms(r["latency_ms"]),
        )
    ]
    if r["viewers"]:
        rows.append(
            (
                "viewers",
                r["viewers"],
                r["viewer_delivered"],
                r["viewer_lost"],
                r["viewer_duplicated"],
                *ms(r["viewer_latency_ms"]),
            )
        )
    print(
        f"bench fanout: {r['strikes']} strikes from {r['notes']} notes in {r['seconds']:g} s "
        f"({r['rate']:g} a second), viser {'on' if r['viser'] else 'off'}, "
        f"{r['client']} clients in {r['client_processes']} processes"
    )
    print(
        table(
            [
                "clients",
                "n",
                "strikes delivered",
                "lost",
                "duplicated",
                "latency ms p50",
                "p99",
                "max",
            ],
            rows,
        )
    )
    if r["viewers"]:
        print(
            f"state frames per viewer: {r['viewer_frames_hz']:.1f} Hz "
            f"(least {r['viewer_frames_hz_min']:.1f})"
        )
    each = " + ".join(f"{c:.0f}" for c in r["server_cpu_pct_each"])
    print(
        f"CPU, % of one core: server {r['server_cpu_pct']:.0f}"
        f"{f' ({each})' if r['workers'] > 1 else ''}, engine "
        f"{r['engine_cpu_pct']:.0f}, load generators {r['clients_cpu_pct']:.0f}"
    )
    peer = r.get("single_process")
    if peer is not None:
        print(
            f"one process, same load (the peer): p99 {peer['latency_ms']['p99']:.1f} ms, "
            f"lost {peer['lost']}, duplicated {peer['duplicated']}, server CPU "
            f"{peer['server_cpu_pct']:.0f} %; {r['workers']} workers' p99 / its: "
            f"{r['p99_ratio']:.2f}"
        )
    print(
        f"connect: {r['connect_s']:.2f} s for {r['listeners'] + r['viewers']} clients; "
        f"closed early: {r['closed_early']}"
    )
    print(f"machine: {r['machine']}")
    return 0


def run_bench_loop(args: argparse.Namespace) -> int:
    """``carillon bench loop``: ``server.bench.loop.bench_loop``. Exits 1 when a stroke of the
    finger did not sound exactly once in some run."""
    from server.bench.loop import bench_loop

    if not 1 <= args.clients <= 2000:
        raise CommandError(f"--clients must be within 1..2000, got {args.clients}")
    result = bench_loop(args.seconds, args.clients)
    failed = 0 if result["every_stroke_once"] else 1
    if args.json:
        print_json(result)
        return failed
    rows = []
    for r in result["runs"]:
        late, lat, step = r["lateness_us"], r["strike_latency_ms"], r["step_us"]
        impact = r["impact_latency_ms"]
        rows.append(
            (
                r["sched"],
                "yes" if r["load_clients"] else "no",
                f"{late['p50']:.1f}",
                f"{late['p99']:.1f}",
                f"{late['p999']:.1f}",
                f"{late['max']:.0f}",
                str(r["missed_ticks"]),
                f"{step['p50']:.0f}",
                f"{step['p99']:.0f}",
                f"{lat['p50']:.2f}",
                f"{lat['p99']:.2f}",
                f"{impact['p50']:.2f}",
                f"{impact['p99']:.2f}",
                f"{r['strikes']}/{r['strokes']}",
                f"{r['strokes_sounded_once']}/{r['strokes']}",
            )
        )
    bare = result["peers"]["bare_loop"]
    late = bare["lateness_us"]
    rows.append(
        (
            f"{bare['sched']} (bare loop)",
            "no",
            f"{late['p50']:.1f}",
            f"{late['p99']:.1f}",
            f"{late['p999']:.1f}",
            f"{late['max']:.0f}",
            str(bare["missed_ticks"]),
            *("-",) * 8,
        )
    )
    print(
        f"bench loop: 4 runs of {args.seconds:g} s, load {args.clients} WebSocket clients; "
        f"the bare loop (an empty tick) is the machine's own noise"
    )
    print(
        table(
            [
                "sched",
                "load",
                "late p50 µs",
                "p99",
                "p99.9",
                "max",
                "missed",
                "step p50 µs",
                "p99",
                "strike ms p50",
                "p99",
                "impact ms p50",
                "p99",
                "strikes",
                "once",
            ],
            rows,
        )
    )
    idle = result.get("idle")
    if idle:
        print(
            f"idle engine: {idle['engine_cpu_percent']:.1f} % of a core with no device, "
            f"{idle['engine_with_device_cpu_percent']:.1f} % with a device at "
            f"{idle['device_hz']:.0f} Hz (sampled over {idle['seconds']:g} s each)"
        )
    if failed:
        print(
            "bench loop: FAILED: a stroke of the finger did not sound exactly once "
            "(the column 'once': strokes that sounded once / strokes)"
        )
    return failed


def run_bench(args: argparse.Namespace) -> int:
    """``carillon bench dynamics``: ``bench_dynamics`` on a profile's params."""
    import profiles
    from server.bench.dynamics import bench_dynamics

    if args.repeats < 1:
        raise CommandError(f"--repeats must be >= 1, got {args.repeats}")
    params = profiles.to_params(open_profile(args.profile))
    result = bench_dynamics(params, seconds=args.seconds, repeats=args.repeats)
    if args.json:
        print_json(result)
        return 0
    print(
        f"bench dynamics: profile {args.profile}, {params.shape[1]} bells, "
        f"{args.seconds:g} s simulated, best of {args.repeats}"
    )
    peers = result.get("peers", {})
    rows: list[tuple[str, str | None, str | None]] = [
        ("numba", _ns(result.get("ns_per_bell_step")), "1")
    ]
    for name, key, ratio in (
        ("numpy", "numpy", "speedup_vs_numpy"),
        ("solve_ivp", "scipy_solve_ivp", "speedup_vs_solve_ivp"),
    ):
        if key in peers:
            speedup = result.get(ratio)
            rows.append(
                (
                    name,
                    _ns(peers[key].get("ns_per_bell_step")),
                    None if speedup is None else f"{speedup:.1f}",
                )
            )
    print(table(["engine", "ns/bell-step", "numba is × faster"], rows))
    budget = result.get("realtime_budget_ns_per_bell_step")
    if budget is not None:
        print(f"real-time budget: {budget:.0f} ns/bell-step")
    shown = {
        "ns_per_bell_step",
        "peers",
        "speedup_vs_numpy",
        "speedup_vs_solve_ivp",
        "realtime_budget_ns_per_bell_step",
        "bells",
        "repeats",
        "seconds",
    }
    for key, value in _flatten({k: v for k, v in result.items() if k not in shown}):
        print(f"{key}: {value}")
    return 0


def _ns(value: object) -> str | None:
    return None if not isinstance(value, (int, float)) else f"{value:.1f}"


def _flatten(value: Any, prefix: str = "") -> list[tuple[str, object]]:
    if isinstance(value, dict):
        out: list[tuple[str, object]] = []
        for k, v in value.items():
            out += _flatten(v, f"{prefix}{k}.")
        return out
    return [(prefix.rstrip("."), value)]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Haptic Carillon: simulate, inspect and calibrate the action of a carillon.",
    )
    sub = parser.add_subparsers(
        dest="command",
        required=True,
        metavar="simulate|profile|bench|sound|engine|device-sim|serve|screenshots",
    )
    _simulate_parsers(sub)
    _profile_parsers(sub)
    _bench_parsers(sub)
    from server.cli import device as cli_device  # parsers only; work on run
    from server.cli import engine as cli_engine
    from server.cli import serve as cli_serve
    from server.cli import sound as cli_sound

    cli_sound.add_parser(sub)
    cli_engine.add_parser(sub)
    cli_device.add_parser(sub)
    cli_serve.add_parser(sub)
    p = sub.add_parser("screenshots", help="remake the pages' screenshots (docs/screenshots)")
    p.add_argument("--out", type=Path, default=Path("docs/screenshots"))
    p.add_argument(
        "pages", nargs="*", help="player, listener, teacher, editor, view3d (default: all)"
    )
    p.set_defaults(run=run_screenshots)
    return parser


def run_screenshots(args: argparse.Namespace) -> int:
    """``carillon screenshots``: ``server.tools.screenshots.take``."""
    from server.tools.screenshots import take

    try:
        written = take(args.out, args.pages or None)
    except (ValueError, RuntimeError) as exc:
        raise CommandError(str(exc)) from None
    for path in written:
        print(path)
    return 0


def _is_user_error(exc: BaseException) -> bool:
    if isinstance(exc, (CommandError, OSError)):
        return True
    # A ProfileError can only have been raised if profiles was imported: no need to import it.
    profiles = sys.modules.get("profiles")
    error = getattr(profiles, "ProfileError", None)
    return isinstance(error, type) and isinstance(exc, error)


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``carillon`` command; return its exit status."""
    try:
        args = build_parser().parse_args(argv)
    except _UsageError as exc:
        return _fail(str(exc))
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    try:
        status: int = args.run(args)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader (e.g. `| head`) has gone: stop quietly, and keep Python's exit-time flush
        # from complaining too.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as exc:
        if not _is_user_error(exc):
            raise
        return _fail(" ".join(str(exc).split()) or type(exc).__name__)
    return status
