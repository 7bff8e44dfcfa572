"""``carillon device-sim``: a simulated haptic device on a pseudo-terminal or a UDP port.

::

    carillon device-sim (--serial new|PATH | --udp PORT) [--batons N] [--script FILE.json]
                        [--latency-ms X] [--jitter-ms X] [--drop P] [--corrupt P]
                        [--cut-at S --cut-for S] [--seconds S] [--lockstep]

It prints where the host should connect (``serial: <slave path>`` or ``udp: 127.0.0.1:<port>``),
then ``origin: <monotonic s>`` (the virtual finger's time zero) and ``ready``, and serves until
SIGINT/SIGTERM (exit 0) or ``--seconds``; then one line of counters. The faults
(``hw_bridge.faults``) apply to what the device sends; ``--cut-at`` and ``--cut-for`` (seconds
from ``ready``) cut the cable both ways. ``--lockstep``: the device's clock advances one tick per
command received (``hw_bridge.device``), so its time is the host's; it prints
``lockstep: one tick per command`` before ``origin: 0.000000`` (the finger's time zero is the
device's own time 0, not a monotonic time).

``server.cli.command`` wires it: ``cli_device.add_parser(sub)``; ``run`` is the handler."""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from hw_bridge.channel import Channel, PtyMasterChannel, UdpChannel, make_pty, open_channel
from hw_bridge.device import SimulatedDevice
from hw_bridge.errors import ChannelError
from hw_bridge.faults import FaultyChannel
from hw_bridge.finger import Finger, load_script
from hw_bridge.messages import MAX_BATONS
from server.engine.signals import stop_on_signals

HOST = "127.0.0.1"


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _non_negative(text)
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _fraction(text: str) -> float:
    value = _non_negative(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"must be a fraction in 0..1, got {text!r}")
    return value


def _port(text: str) -> int:
    if not (text.isascii() and text.isdigit() and int(text) <= 65535):
        raise argparse.ArgumentTypeError(f"not a UDP port (0..65535; 0 = any): {text!r}")
    return int(text)


def _batons(text: str) -> int:
    if not (text.isascii() and text.isdigit() and 1 <= int(text) <= MAX_BATONS):
        raise argparse.ArgumentTypeError(f"must be a whole number 1..{MAX_BATONS}, got {text!r}")
    return int(text)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``device-sim`` to ``carillon``'s subcommands."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "device-sim",
        help="a simulated haptic device on a pty or a UDP port",
        description="Serve a simulated actuator controller (the same bytes as the hardware).",
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--serial",
        metavar="new|PATH",
        help="'new': a fresh pseudo-terminal (prints its path); else a port path",
    )
    where.add_argument(
        "--udp", type=_port, metavar="PORT", help=f"bind {HOST}:PORT (0: any free port; prints it)"
    )
    p.add_argument("--batons", type=_batons, default=4, metavar="N", help="batons (default 4)")
    p.add_argument(
        "--script",
        type=Path,
        metavar="FILE.json",
        help="strokes for the virtual finger (hw_bridge.finger)",
    )
    p.add_argument("--latency-ms", type=_non_negative, default=0.0, metavar="X")
    p.add_argument("--jitter-ms", type=_non_negative, default=0.0, metavar="X")
    p.add_argument(
        "--drop", type=_fraction, default=0.0, metavar="P", help="fraction of sent frames lost"
    )
    p.add_argument(
        "--corrupt",
        type=_fraction,
        default=0.0,
        metavar="P",
        help="fraction of sent frames with a damaged byte",
    )
    p.add_argument(
        "--cut-at", type=_non_negative, metavar="S", help="cut the cable S seconds after ready..."
    )
    p.add_argument("--cut-for", type=_positive, metavar="S", help="...for S seconds")
    p.add_argument(
        "--seconds",
        type=_positive,
        metavar="S",
        help="stop after S seconds (default: until a signal)",
    )
    p.add_argument("--seed", type=int, default=0, help="for the faults (default 0)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="advance one tick per command received, not by the wall clock "
        "(the host's commands drive the device's time)",
    )
    p.set_defaults(run=run)
    return p


def _open(args: argparse.Namespace, out: TextIO) -> Channel:
    try:
        if args.udp is not None:
            udp = open_channel(f"udp://{HOST}:{args.udp}", role="device")
            assert isinstance(udp, UdpChannel)
            print(f"udp: {HOST}:{udp.local_address[1]}", file=out)
            return udp
        if args.serial == "new":
            fd, path = make_pty()
            print(f"serial: {path}", file=out)
            return PtyMasterChannel(fd, path)
        channel = open_channel(f"serial://{args.serial}", role="device")
        print(f"serial: {args.serial}", file=out)
        return channel
    except ChannelError as exc:
        from server.tools.report import CommandError

        raise CommandError(str(exc)) from exc


def _finger(args: argparse.Namespace) -> Finger | None:
    from server.tools.report import CommandError

    if args.script is None:
        return None
    try:
        finger = Finger(load_script(args.script.read_text(encoding="utf-8")))
    except ValueError as exc:
        raise CommandError(f"{args.script}: {exc}") from exc
    if finger.batons and max(finger.batons) >= args.batons:
        raise CommandError(
            f"{args.script}: plays baton {max(finger.batons)}, but the device "
            f"has batons 0..{args.batons - 1} (see --batons)"
        )
    return finger


def run(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """Serve until a signal or ``--seconds``; ``out`` (default stdout) gets the lines."""
    from server.tools.report import CommandError

    out = sys.stdout if out is None else out
    if (args.cut_at is None) != (args.cut_for is None):
        raise CommandError("--cut-at and --cut-for go together")
    finger = _finger(args)
    stop = threading.Event()
    channel = _open(args, out)
    faulty: FaultyChannel | None = None
    try:
        faults = (args.latency_ms, args.jitter_ms, args.drop, args.corrupt)
        if any(faults) or args.cut_at is not None:
            channel = faulty = FaultyChannel(
                channel,
                latency_s=args.latency_ms / 1e3,
                jitter_s=args.jitter_ms / 1e3,
                drop=args.drop,
                corrupt=args.corrupt,
                seed=args.seed,
            )
        device = SimulatedDevice(
            channel, n_batons=args.batons, finger=finger, lockstep=args.lockstep
        )
        with stop_on_signals(stop.set, then_ignore=True):
            device.start()
            try:
                # the finger's time zero on the monotonic clock, shared by every process here
                # (in lockstep, the device's own time 0)
                if args.lockstep:
                    print("lockstep: one tick per command", file=out, flush=True)
                print(f"origin: {device.finger_origin_s:.6f}", file=out, flush=True)
                print("ready", file=out, flush=True)
                _serve(stop, faulty, args)
            finally:
                device.stop()
    finally:
        channel.close()
    c = device.counters
    print(
        f"stopped: {c.states_sent} states sent, {c.commands} commands received, "
        f"{c.watchdog_trips} watchdog trips, {device.decoder_stats.dropped} bad frames",
        file=out,
        flush=True,
    )
    return 0


def _serve(stop: threading.Event, faulty: FaultyChannel | None, args: argparse.Namespace) -> None:
    """Wait for the end, cutting and restoring the cable on schedule (never spinning)."""
    t0 = time.monotonic()
    end = t0 + args.seconds if args.seconds is not None else math.inf
    events: list[tuple[float, str]] = []
    if faulty is not None and args.cut_at is not None:
        events = [(t0 + args.cut_at, "cut"), (t0 + args.cut_at + args.cut_for, "restore")]
    while not stop.is_set():
        now = time.monotonic()
        while events and events[0][0] <= now:
            _, what = events.pop(0)
            assert faulty is not None
            if what == "cut":
                faulty.cut()
            else:
                faulty.restore()
        if now >= end:
            return
        wake = min(end, events[0][0] if events else math.inf)
        stop.wait(None if math.isinf(wake) else wake - now)
