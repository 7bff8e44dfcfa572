"""``carillon engine``: run one instrument's engine in this process.

    carillon engine --profile canberra [--device URL] [--device-bells 1,4,28,55]
                    [--server ws://HOST:PORT/engine --token T] [--midi-file F [--transpose N]
                    [--fold]] [--midi-in PORT]
                    [--performance F.json] [--seconds S] [--no-realtime] [--strikes]

``--device sim://NAME`` starts a simulated actuator in this process on that in-process link
(``--finger F.json`` gives it a virtual finger script); ``serial://`` and ``udp://`` reach a real
(or ``carillon device-sim``) device. Prints ``engine: ...`` and ``ready``, then with
``--strikes`` one JSON line per strike, and on exit the loop's figures as one JSON line. With
``--midi-file`` a line first says how many of its notes fall outside the instrument, e.g.
``engine: 8 of 16 notes outside canberra's range (C3 F3): dropped`` (``--fold``: folded).
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import signal
import threading
from typing import TYPE_CHECKING, Any

from server.engine.signals import stop_on_signals

if TYPE_CHECKING:
    import profiles


def add_parser(sub: Any) -> None:
    p = sub.add_parser("engine", help="run an instrument's real-time engine")
    p.add_argument("--profile", default="canberra", help="shipped name or profile file")
    p.add_argument("--device", help="sim://NAME, serial:///dev/ttyACM0?baud=N, udp://HOST:PORT")
    p.add_argument(
        "--device-bells",
        default="1,4,28,55",
        help="the bells the device's batons play, in baton order",
    )
    p.add_argument("--finger", help="virtual finger script for a sim:// device (JSON)")
    p.add_argument("--server", help="the server's engine link, ws://HOST:PORT/engine")
    p.add_argument(
        "--token",
        default=os.environ.get("CARILLON_LINK_TOKEN", ""),
        help="link token (default: $CARILLON_LINK_TOKEN)",
    )
    p.add_argument("--midi-file", help="play a MIDI file into the engine")
    p.add_argument(
        "--transpose",
        type=int,
        default=0,
        help="--midi-file: move every note by this many semitones (±48, default 0)",
    )
    p.add_argument(
        "--fold",
        action="store_true",
        help="--midi-file: move notes outside the instrument's range by octaves into it "
        "(else they are dropped)",
    )
    p.add_argument(
        "--midi-in",
        help="a live MIDI input port ('' for the first; 'auto': the "
        "first if there is one, else none)",
    )
    p.add_argument(
        "--midi-press-s",
        type=float,
        default=0.2,
        help="MIDI stroke: length of the press (s, default 0.2)",
    )
    p.add_argument(
        "--midi-force",
        type=float,
        nargs=2,
        default=(2.5, 6.0),
        metavar=("SOFT", "LOUD"),
        help="MIDI stroke: peak force at velocity 1 and 127, as multiples of each "
        "bell's holding force (default 2.5 6.0)",
    )
    p.add_argument(
        "--midi-hold",
        action="store_true",
        help="a key kept down holds its baton at full stroke until the note-off",
    )
    p.add_argument("--performance", help="a scripted performance (JSON strokes)")
    p.add_argument("--seconds", type=float, help="stop after this long")
    p.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO")
    p.add_argument("--strikes", action="store_true", help="print each strike as a JSON line")
    p.set_defaults(run=run)


def _bells(text: str, inst: profiles.Instrument) -> list[int]:
    from server.tools.report import CommandError

    try:
        bells = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CommandError(f"--device-bells: not a list of bell numbers: {text!r}") from None
    for b in bells:
        inst.bell_index(b)
    return bells


def run(args: argparse.Namespace) -> int:
    """Run the engine until a signal or ``--seconds``."""
    import profiles
    from hw_bridge.host import DeviceHost
    from server.engine.core import Engine, EngineConfig, MidiMapping, make_hello
    from server.engine.inputs import Performance, load_performance
    from server.engine.link_client import LinkClient
    from server.link.protocol import Strike
    from server.tools.report import CommandError

    # `kill -USR1 <pid>` prints every thread's stack to stderr: what a stuck engine is doing
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    inst = profiles.load(args.profile)
    device = sim = None
    bells: list[int] = []
    if args.device:
        bells = _bells(args.device_bells, inst)
        if args.device.startswith("sim://"):
            sim = _start_sim(args.device, len(bells), args.finger)
        limits = Engine.limits_for(inst, bells, max_force_n=120.0, max_velocity_m_s=3.5)
        device = DeviceHost(args.device, list(range(len(bells))), limits)
    config = EngineConfig(realtime=not args.no_realtime)
    soft, loud = args.midi_force
    if not (0.01 <= args.midi_press_s <= 2.0 and 0 < soft <= loud):
        raise CommandError(
            "--midi-press-s must be within [0.01, 2] s, --midi-force SOFT LOUD "
            "with 0 < SOFT <= LOUD"
        )
    midi = MidiMapping(
        press_s=args.midi_press_s, min_factor=soft, max_factor=loud, hold=args.midi_hold
    )
    engine = Engine(inst, config, device=device, device_bells=bells, midi=midi)
    if args.performance:
        try:
            engine.performance = Performance(load_performance(args.performance), engine.column)
        except ValueError as e:
            raise CommandError(str(e)) from None
    out_lock = threading.Lock()
    if args.strikes:

        def show(msg: Strike) -> None:
            with out_lock:
                print(json.dumps(dict(msg)), flush=True)  # its own line format

        engine.strike_listeners.append(show)
    link = None
    if args.server:
        link = LinkClient(
            args.server,
            make_hello(engine, args.token, f"engine-{os.getpid()}"),
            engine.submit,
            fifo_priority=None if args.no_realtime else 40,
        )
        engine.link = link
    players: list[Any] = []
    try:
        if device is not None:
            device.start()
        if link is not None:
            link.start()
        engine.warm_up()
        if args.midi_file:
            players.append(_midi_file_player(args, engine, inst))
        if args.midi_in is not None:
            from server.engine.midi_input import MidiPortInput

            try:
                players.append(
                    MidiPortInput(None if args.midi_in in ("", "auto") else args.midi_in, engine)
                )
            except ValueError as e:
                if args.midi_in != "auto":
                    raise CommandError(str(e)) from None
                print(f"engine: no MIDI input ({e})", flush=True)
        with stop_on_signals(engine.stop, then_ignore=True):
            print(
                f"engine: {inst.id}, {engine.n} bells, device {args.device or 'none'}, "
                f"server {args.server or 'none'}",
                flush=True,
            )
            print("ready", flush=True)
            for p in players:
                if hasattr(p, "start"):
                    p.start()
            summary = engine.run(args.seconds)
    finally:
        for p in players:
            (p.stop if hasattr(p, "stop") else p.close)()
        if link is not None:
            link.stop()
        if device is not None:
            device.stop()
        if sim is not None:
            sim.stop()
    with out_lock:
        print(
            json.dumps(
                {
                    "type": "summary",
                    **summary.as_dict(),
                    "strikes": engine.strike_seq,
                    # CLOCK_MONOTONIC (s) at engine time 0: one machine's processes share it
                    "monotonic_at_t0": engine.wall_start,
                }
            ),
            flush=True,
        )
    return 0


def _midi_file_player(args: argparse.Namespace, engine: Any, inst: profiles.Instrument) -> Any:
    """The MIDI file's player, its keys moved by ``--transpose`` / ``--fold``; prints how many
    of its notes fall outside the instrument (``server.music.score``)."""
    from server.engine.midi_input import MidiFilePlayer
    from server.music.score import MAX_TRANSPOSE, Clavier, notes_of, place
    from server.tools.report import CommandError

    if not -MAX_TRANSPOSE <= args.transpose <= MAX_TRANSPOSE:
        raise CommandError(f"--transpose must be within ±{MAX_TRANSPOSE} semitones")
    clavier = Clavier.of(inst)
    try:
        player = MidiFilePlayer(
            args.midi_file,
            engine,
            lambda key: clavier.key_for(key, args.transpose, args.fold),
        )
    except ValueError as e:
        raise CommandError(str(e)) from None
    placement = place(notes_of(player.file), clavier, args.transpose, args.fold)
    print(f"engine: {placement.outside_line(inst.id)}", flush=True)
    return player


def _start_sim(url: str, n_batons: int, finger_path: str | None) -> Any:
    from hw_bridge.channel import open_channel
    from hw_bridge.device import SimulatedDevice
    from hw_bridge.finger import Finger, load_script

    finger = None
    if finger_path:
        with open(finger_path, encoding="utf-8") as f:
            finger = Finger(load_script(f.read()))
    device = SimulatedDevice(open_channel(url, role="device"), n_batons=n_batons, finger=finger)
    device.start()
    return device
