"""The engine: the action model of one instrument played in real time.

One OS process per instrument. It joins ``dynamics`` (which knows nothing of devices) and
``hw_bridge`` (which knows nothing of carillons). Each 1 ms tick it gathers the player's force on
every baton from every input at once (the haptic device's measured force, the server's force
commands, MIDI strokes, a scripted performance, cue pulses), advances the model 50 sub-steps,
numbers the strikes and sends them on at once, commands the device's batons to where the model
says they are, and every ~16 ticks publishes a state frame; every 0.5 s its health.

Nothing compiles inside the loop (``warm_up`` runs the kernels first; Numba's cache makes the
next start fast) and the tick itself allocates no arrays.
"""

from __future__ import annotations

import gc
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

import profiles
from dynamics import Action
from dynamics import layout as L
from dynamics.analysis import equilibrium, static_curve, tip_mass_kg
from hw_bridge.messages import BatonLimits
from hw_bridge.messages import Fault as DeviceFault
from server.engine.inputs import LET_OFF_S, HeldForces, Performance, Pulses, ScriptedStroke
from server.engine.rtloop import FixedRateLoop, Summary
from server.link import protocol as link
from server.link.protocol import (
    LINK_VERSION,
    STATE_FLAG_CONTACT,
    STATE_FLAG_RESTING,
    CueCommand,
    CueEvent,
    Error,
    Fault,
    ForceCommand,
    Health,
    Hello,
    LinkError,
    Message,
    NoteCommand,
    Ping,
    Pong,
    Profile,
    ProfileApplied,
    Strike,
    StrikeEnd,
    StrokeCommand,
    decode_command,
    encode_state,
)
from server.music.score import MidiMapping as MidiMapping  # the engine's MIDI stroke, shared

if TYPE_CHECKING:
    from hw_bridge.host import DeviceHost

log = logging.getLogger("carillon.engine")


@dataclass(frozen=True)
class EngineConfig:
    tick_s: float = 1e-3
    substeps: int = 50  # 20 µs physics steps
    state_hz: float = 60.0
    health_s: float = 0.5
    realtime: bool = True
    inbox_per_tick: int = 64  # commands taken per tick, at most (a flood waits its turn)
    cue_pulse_n: float = 0.6  # the haptic tick a cue renders on the device's batons
    cue_pulse_s: float = 0.03


class Engine:
    """The real-time composition. ``strike_listeners`` hear each strike message (in-process
    uses: tests, recorders); ``link`` (a ``LinkClient``) carries everything to the server."""

    def __init__(
        self,
        instrument: profiles.Instrument,
        config: EngineConfig = EngineConfig(),
        device: DeviceHost | None = None,
        device_bells: list[int] | None = None,
        midi: MidiMapping = MidiMapping(),
    ) -> None:
        self.instrument = instrument
        self.config = config
        params = instrument.params()
        self.action = Action(params, config.tick_s / config.substeps)
        self.n = self.action.n_bells
        self.bells = [b.bell for b in instrument.bells]
        self.column = {b: i for i, b in enumerate(self.bells)}
        keys = profiles.keyboard(instrument)
        self.column_of_key = {k["key_midi"]: i for i, k in enumerate(keys)}
        self.hold_force_n = np.array(
            [static_curve(params, b, n_points=2).hold_force_n for b in range(self.n)]
        )
        self.midi = midi
        self._hold_keys = [False] * self.n
        self._tip_mass_kg = [tip_mass_kg(params, b) for b in range(self.n)]
        self.pulses = Pulses(self.n, np.array(self._tip_mass_kg), self.action.inputs)
        self._gripped = [False] * self.n
        self.held = HeldForces(self.n)
        self.performance: Performance | None = None
        self._performance_id: str | None = None  # a performance the server sent (``perform``)
        self._performance_end_s = math.inf
        self.force = np.zeros(self.n)
        self.device = device
        self.device_columns = np.array(
            [self.column[b] for b in (device_bells or [])], dtype=np.int64
        )
        self._device_cols = [int(c) for c in self.device_columns]
        self._device_tips = [float(params[L.P_BATON_TIP_ARM, c]) for c in self._device_cols]
        self._dev_pos = np.zeros(self.device_columns.size)
        self._dev_vel = np.zeros(self.device_columns.size)
        self._cue_until = -1.0
        self._metronome_s = 0.0
        self._metronome_next = math.inf
        self.inbox: queue.SimpleQueue[Message | dict[str, Any] | tuple[str, int, int]] = (
            queue.SimpleQueue()
        )
        self.strike_listeners: list[Callable[[Strike], None]] = []  # whole strikes, at their end
        self._striking: dict[int, Strike] = {}  # column → its strike's impact, until its end
        self.event_listeners: list[Callable[[Message], None]] = []
        self.link: Any = None  # a LinkClient, or anything with publish_* methods
        self.tick_count = 0
        self.strike_seq = 0
        self.errors = 0
        self._frame_seq = 0
        self._state_every = max(1, round(1.0 / (config.state_hz * config.tick_s)))
        self._health_every = max(1, round(config.health_s / config.tick_s))
        self._faults_seen = 0
        self._missed_reported = 0
        self.loop = FixedRateLoop(config.tick_s, realtime=config.realtime)
        self.summary: Summary | None = None
        self._stop = threading.Event()
        self.wake = threading.Event()  # an input or a stop ends the loop's rest at once
        self._resting = False
        self._still = False  # the last frame sent shows the idle action: no more until it moves
        self._frame_tick = -1  # the tick that sent the last state frame
        self._rest_ticks = 0  # the ticks the loop was told it may rest through
        self._wake_frame = False  # an input woke a still engine: a frame before it acts
        self._tick_from = 0  # the tick count before the loop's latest call
        self._warm = False
        self._rest()

    # -- set-up ------------------------------------------------------------------------------
    def _rest(self) -> None:
        for b in range(self.n):
            self.action.place(b, equilibrium(self.action.params, b, 0.0).crank_rad, 0.0)

    @staticmethod
    def limits_for(
        instrument: profiles.Instrument,
        bells: list[int],
        max_force_n: float,
        max_velocity_m_s: float,
    ) -> list[BatonLimits]:
        """Per-baton limits from the profile (travel: détente to a little past full stroke)
        and the device's declared capabilities."""
        out = []
        for i, number in enumerate(bells):
            bell = instrument.bells[instrument.bell_index(number)]
            stroke = bell.baton.tip_arm_m * bell.baton.full_stroke_rad
            out.append(BatonLimits(i, max_force_n, max_velocity_m_s, -0.003, stroke + 0.005))
        return out

    def warm_up(self) -> None:
        """Compile (or load from cache) every kernel and take one tick's path once; then a
        full garbage collection. Done once: ``run`` calls it if nobody has."""
        if self._warm:
            return
        self._warm = True
        self._settle()
        saved = self.action.state.copy()
        self.action.step_into(1)
        self.action.observe()
        self._publish_state()
        self.action.state[...] = saved
        self.strike_seq = 0
        self._frame_seq = 0
        self._frame_tick = -1
        gc.collect()  # now, not inside the loop

    def _settle(self, limit_s: float = 10.0) -> None:
        """Let every untouched action come to rest, off the clock (some 40 ms of computing for
        Canberra's 3.4 s of settling): a fresh engine's bells are asleep from its first tick,
        and an idle engine rests at once. Engine time stays at 0."""
        a = self.action
        chunk = 10 * self.config.substeps
        t0 = a.time_s
        for _ in range(int(limit_s / (10 * self.config.tick_s))):
            if a.state[L.S_ASLEEP].all():
                break
            a.step_into(chunk)
        a.time_s = t0

    @property
    def time_s(self) -> float:
        """Engine time (s): ticks since the start."""
        return self.tick_count * self.config.tick_s

    # -- running -----------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> Summary:
        """Run the fixed-rate loop on this thread until ``stop()`` or ``duration_s``."""
        self.warm_up()
        self.summary = self.loop.run(self._tick, self._stop, duration_s, self.rest_s, self.wake)
        return self.summary

    @property
    def wall_start(self) -> float:
        """``time.monotonic()`` at engine time 0 of the running loop (its first period's start)."""
        return self.loop.started_monotonic

    def stop(self) -> None:
        self._stop.set()
        self.wake.set()

    def _tick(self, due: int) -> None:
        if self._resting and due > 1:  # ticks rested through: nothing moved, time went on
            skip = min(due - 1, self._rest_ticks)  # (none that was to publish)
            if skip > 0:
                self.action.step_into(self.config.substeps * skip)  # every bell asleep
                self.tick_count += skip
                due -= skip
        self._resting = False
        self._tick_from = self.tick_count
        for _ in range(due):
            self.tick()

    def _ticks_to_publish(self) -> int:
        """Ticks until the next one that sends a state frame or the health (that one counted);
        while still, only the health's (its frame with it)."""
        c = self.tick_count
        to_health = self._health_every - c % self._health_every
        return (
            to_health if self._still else min(self._state_every - c % self._state_every, to_health)
        )

    def rest_s(self) -> float:
        """How long (s) the ticks to come can change nothing, asked by the loop after each tick:
        every bell asleep, no force on any baton, no finger following one, no input waiting, no
        device, performance or metronome. The loop rests that long (until the next state frame
        or health; once a frame of the idle action has gone out, until the next health, which
        sends a frame with it) unless an input wakes it: an idle room's engine sleeps, not
        spins."""
        a = self.action
        idle = (
            self.device is None
            and self.performance is None
            and self._metronome_next == math.inf
            and self.inbox.empty()
            and not self.force.any()
            and not self.held.target.any()
            and not self.pulses.busy()
            and bool(a.state[L.S_ASLEEP].all())
        )
        self._resting = idle
        # once a frame of the idle action has gone out, the next ones would repeat it
        self._still = idle and (self._still or self._frame_tick >= self._tick_from)
        self._rest_ticks = self._ticks_to_publish() - 1 if idle else 0
        return self._rest_ticks * self.config.tick_s

    def tick(self) -> None:
        """One control tick: inputs, model, strikes, device, state, health."""
        cfg = self.config
        t = self.time_s
        if self._wake_frame:
            self._wake_frame = False
            self._publish_state()
        self._drain()
        if self.performance is not None:
            self._perform(t)
        if t >= self._metronome_next:
            self._cue(t)
            self._metronome_next += self._metronome_s
        f = self.force
        f[:] = 0.0
        self.pulses.follow(t)
        self.pulses.value(t, f)
        self.held.value(cfg.tick_s, f)
        dev = self.device
        cols = self._device_cols
        if dev is not None:
            dev.poll()
            measured = dev.forces()
            for i, c in enumerate(cols):
                f[c] += measured[i]
        a = self.action
        a.inputs[L.U_FORCE] = f
        n = a.step_into(cfg.substeps)
        for k in range(n):
            self._strike(k)
        if n and self.link is not None:
            time.sleep(0)  # hand the interpreter to the link's thread: the strike goes out now
        if dev is not None:
            s, tips = a.state, self._device_tips
            nudge = 0.0015 if t < self._cue_until else 0.0  # the teacher's tick on the batons
            for i, c in enumerate(cols):
                self._dev_pos[i] = s[L.S_BATON_ANGLE, c] * tips[i] + nudge
                self._dev_vel[i] = s[L.S_BATON_RATE, c] * tips[i]
            dev.command(self._dev_pos, self._dev_vel)
            if dev.health.faults != self._faults_seen:
                self._report_faults(dev.health.faults)
        self.tick_count += 1
        health_due = self.tick_count % self._health_every == 0
        if (self.tick_count % self._state_every == 0 and not self._still) or health_due:
            self._publish_state()  # (still: nothing moves; a frame with each health only)
        if health_due:
            missed = self.loop.stats.missed
            if missed != self._missed_reported:  # the loop itself overran: a timer fault
                self._publish(
                    Fault(
                        t=t,
                        raised=["TIMER"],
                        cleared=[],
                        missed_ticks=missed - self._missed_reported,
                    )
                )
                self._missed_reported = missed
            self._publish(self.health())

    def _strike(self, k: int) -> None:
        """Event ``k`` of the tick: a strike's impact (numbered and sent at once) or its end
        (sent, and the whole strike to ``strike_listeners``)."""
        a = self.action
        col = int(a.events_i[k, L.EV_BELL])
        flags = int(a.events_i[k, L.EV_FLAGS])
        t_strike = float(a.events_f[k, L.EV_TIME])
        if a.events_i[k, L.EV_KIND] == L.KIND_IMPACT:
            self.strike_seq += 1
            impact = Strike(
                seq=self.strike_seq,
                bell=self.bells[col],
                t=t_strike,
                velocity_m_s=float(a.events_f[k, L.EV_VELOCITY]),
                still_moving=bool(flags & L.FLAG_STILL_MOVING),
            )
            self._striking[col] = impact
            if self.link is not None:
                self.link.publish_strike(impact)
            return
        ended = self._striking.pop(col, None)
        if ended is None:  # (an end whose impact came before a profile change): not one
            return
        impact = ended
        if (
            self._hold_keys[col]
            and self.pulses.until_strike[col]
            and self.pulses.stroking(col, t_strike)
        ):
            self.pulses.struck(col, t_strike, follow=False)
            self._grip(col)  # the key kept down holds the baton
        else:
            self.pulses.struck(col, t_strike)  # the hand follows the baton up
        contact_s = float(a.events_f[k, L.EV_DURATION])
        resting = bool(flags & L.FLAG_RESTING)
        if self.link is not None:
            self.link.publish_strike_end(
                StrikeEnd(
                    seq=impact.seq,
                    bell=impact.bell,
                    t=t_strike + contact_s,
                    contact_s=contact_s,
                    resting=resting,
                )
            )
        if self.strike_listeners:
            whole = msgspec.structs.replace(impact, contact_s=contact_s, resting=resting)
            for listener in self.strike_listeners:
                listener(whole)

    def _publish(self, msg: Message) -> None:
        if self.link is not None:
            self.link.publish(msg)
        for listener in self.event_listeners:
            listener(msg)

    def _publish_state(self) -> None:
        self._frame_tick = self.tick_count
        if self.link is None:
            return
        o = self.action.observe()
        self._frame_seq += 1
        flags = (
            (o[L.O_RESTING] != 0.0) * STATE_FLAG_RESTING
            + (o[L.O_BELL_FORCE] > 0.0) * STATE_FLAG_CONTACT
        ).astype(np.uint8)
        self.link.publish_state(
            encode_state(
                self._frame_seq,
                self.time_s,
                o[L.O_BATON_ANGLE],
                o[L.O_CRANK_ANGLE],
                o[L.O_CLAPPER_ANGLE],
                o[L.O_PLAYER_FORCE],
                flags,
            )
        )

    def _report_faults(self, faults: int) -> None:
        new = DeviceFault(faults & ~self._faults_seen)
        cleared = DeviceFault(self._faults_seen & ~faults)
        self._faults_seen = faults
        self._publish(
            Fault(
                t=self.time_s,
                raised=[f.name for f in DeviceFault if f & new and f.name],
                cleared=[f.name for f in DeviceFault if f & cleared and f.name],
                device=self.device.health.as_dict() if self.device else None,
            )
        )

    def health(self) -> Health:
        st = self.loop.stats.live(self.loop.sched)
        return Health(
            t=self.time_s,
            loop=st.as_dict(),
            strikes=self.strike_seq,
            errors=self.errors,
            overflows=self.action.overflows,
            device=self.device.health.as_dict() if self.device else None,
        )

    # -- commands ----------------------------------------------------------------------------
    def submit(self, msg: Message | dict[str, Any]) -> None:
        """Queue a server command (thread-safe): a link message (``ForceCommand`` ...) or its
        dict, validated when it is taken; it takes effect at the next tick."""
        self.inbox.put(msg)
        self._wake_input()
        self.wake.set()

    def note_on(self, key: int, velocity: int) -> None:
        """A MIDI note-on (thread-safe): the key is the written key of the clavier."""
        self.inbox.put(("note_on", key, velocity))
        self._wake_input()
        self.wake.set()

    def note_off(self, key: int) -> None:
        self.inbox.put(("note_off", key, 0))
        self._wake_input()
        self.wake.set()

    def _wake_input(self) -> None:
        """An input for a still engine: the next tick first sends a frame of the action at
        rest as the input finds it (pages draw a stroke from where it began, not from the
        still frame of up to 0.5 s before), then frames at the full rate again."""
        if self._still:
            self._wake_frame = True
        self._still = False

    def _drain(self) -> None:
        for _ in range(self.config.inbox_per_tick):
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                return
            try:
                if isinstance(item, tuple):
                    self._midi(*item)
                else:
                    self._command(item)
            except (LinkError, profiles.ProfileError, ValueError) as e:
                self.errors += 1
                kind = item[0] if isinstance(item, tuple) else item.get("type")
                self._publish(
                    Error(message=str(e), command=kind if isinstance(kind, str) else None)
                )

    def _midi(self, kind: str, key: int, velocity: int) -> None:
        col = self.column_of_key.get(key)
        if col is None:
            raise ValueError(f"MIDI key {key} is not on this clavier")
        if kind == "note_on" and velocity > 0:
            self._let_go(col)
            self._hold_keys[col] = self.midi.hold
            self.pulses.stroke(
                col,
                self.midi.peak_n(velocity, float(self.hold_force_n[col])),
                self.midi.press_s,
                self.time_s,
                until_strike=True,
            )
        else:
            self._hold_keys[col] = False
            self._let_go(col)  # a gripping hand lets go; a following one goes on following

    def _let_go(self, col: int) -> None:
        if self._gripped[col]:
            self._gripped[col] = False
            self.action.inputs[L.U_FINGER_STIFFNESS, col] = 0.0

    def _grip(self, col: int) -> None:
        """Hold bell ``col``'s baton at full stroke with a hand-like finger."""
        p, u = self.action.params, self.action.inputs
        u[L.U_FINGER_TARGET, col] = p[L.P_BATON_FULL_STROKE, col] * p[L.P_BATON_TIP_ARM, col]
        u[L.U_FINGER_SPEED, col] = 0.0
        u[L.U_FINGER_STIFFNESS, col] = self.midi.hold_stiffness_n_m
        u[L.U_FINGER_DAMPING, col] = 2.0 * math.sqrt(
            self.midi.hold_stiffness_n_m * self._tip_mass_kg[col]
        )
        self._gripped[col] = True

    def _command(self, msg: Message | dict[str, Any]) -> None:
        cmd = decode_command(msg)
        if isinstance(cmd, Ping):
            self._publish(Pong(id=cmd.id, t=self.time_s))
        elif isinstance(cmd, Profile):
            self._apply_profile(cmd.profile)
        elif isinstance(cmd, ForceCommand):
            col = self._column(cmd.bell)
            self.pulses.lift(col)  # a force command takes the baton from a following hand
            getattr(self.held, cmd.action)(
                col, *((cmd.force_n,) if cmd.action in ("press", "drag") else ())
            )
        elif isinstance(cmd, StrokeCommand):  # pressed until the strike, then followed up
            col = self._column(cmd.bell)
            self._let_go(col)
            self.pulses.stroke(col, cmd.peak_n, cmd.press_s, self.time_s)
        elif isinstance(cmd, NoteCommand):
            self._midi("note_on" if cmd.velocity else "note_off", cmd.key, cmd.velocity)
        elif isinstance(cmd, CueCommand):
            if cmd.kind == "tick":
                self._cue(self.time_s)
            elif cmd.kind == "metronome":
                self._metronome_s = 60.0 / cmd.bpm
                self._metronome_next = self.time_s
            else:
                self._metronome_next = math.inf
        elif isinstance(cmd, link.PerformCommand | link.StopPerformance):
            self._performance_command(cmd)
        else:  # welcome, ack and error are the link client's, not commands
            raise LinkError(f"{cmd.type}: not a command for the engine")

    # -- performances: a piece sent whole by the server, played on engine time ---------------
    def _performance_command(self, cmd: link.PerformCommand | link.StopPerformance) -> None:
        current = self._performance_id
        if isinstance(cmd, link.StopPerformance):
            if current is None:
                raise ValueError("stop_performance: no performance is playing")
            if cmd.id is not None and cmd.id != current:
                raise ValueError(f"stop_performance: {cmd.id} is not playing ({current} is)")
            self._end_performance("stopped")
            return
        if current is not None:
            raise ValueError(f"perform: performance {current} is playing; stop it first")
        strokes = [ScriptedStroke(s.t, s.bell, s.peak_n, s.press_s) for s in cmd.strokes]
        strokes.sort(key=lambda s: s.t_s)
        start = self.time_s + cmd.lead_s
        self.performance = Performance(strokes, self.column, start_s=start)
        self._performance_id = cmd.id
        # it has finished once its last stroke's press, and the strike it may bring, are over
        self._performance_end_s = start + max(s.t_s + s.press_s for s in strokes) + LET_OFF_S
        self._publish(self._performance_event("playing"))

    def _perform(self, t: float) -> None:
        """Start the performance's strokes due by ``t``; end it once its last is over."""
        assert self.performance is not None
        self.performance.due(t, self.pulses)
        if self._performance_id is not None and t >= self._performance_end_s:
            self._end_performance("finished")

    def _performance_event(self, state: str) -> link.PerformanceEvent:
        p = self.performance
        assert p is not None and self._performance_id is not None
        return link.PerformanceEvent(
            id=self._performance_id,
            state=state,  # type: ignore[arg-type]
            t=self.time_s,
            start_s=p.start_s,
            strokes=len(p.strokes),
            played=p.next,
        )

    def _end_performance(self, state: str) -> None:
        """The performance ends; stopped, every baton is let go at once: strokes under way
        end, following hands lift, held forces are released."""
        event = self._performance_event(state)
        self.performance = None
        self._performance_id = None
        if state == "stopped":
            for col in range(self.n):
                self.pulses.cancel(col)
                self._let_go(col)
                self._hold_keys[col] = False
                self.held.release(col)
        self._publish(event)

    def _cue(self, t: float) -> None:
        self._cue_until = t + self.config.cue_pulse_s
        self._publish(CueEvent(t=t))

    def _column(self, bell: int) -> int:
        col = self.column.get(bell)
        if col is None:
            raise ValueError(f"there is no bell {bell} on {self.instrument.id}")
        return col

    def _apply_profile(self, document: Any) -> None:
        inst = profiles.resolve(document, source="link")
        if [b.bell for b in inst.bells] != self.bells:
            raise ValueError("a new profile must keep the instrument's bells")
        self.action.set_params(inst.params())
        self.instrument = inst
        self._publish(ProfileApplied(t=self.time_s, profile=inst.id))


def make_hello(engine: Engine, token: str, engine_id: str) -> Hello:
    """The engine's hello. Its ``sched`` is the loop's as it stands: None before the loop has
    run and asked for SCHED_FIFO (an engine dials the server before its warm-up), after which
    every ``health`` says what the loop got (``loop.sched``), and the server reports that."""
    return Hello(
        version=LINK_VERSION,
        token=token,
        engine=engine_id,
        profile=engine.instrument.id,
        bells=engine.bells,
        tick_s=engine.config.tick_s,
        dt_s=engine.action.dt_s,
        sched=engine.loop.sched,
    )
