"""A performance in the engine, ticked by hand (no real time): ``perform`` plays its strokes on
engine time through the model, each strike at its scheduled time plus the model's own
press-to-strike time; the engine says when it plays and when it is over; ``stop_performance``
lets go of every baton at once; a second one, or a bell the instrument lacks, is refused."""

from __future__ import annotations

import pytest

import profiles
from dynamics import layout as L
from server.engine.core import Engine, EngineConfig
from server.link.protocol import (
    MAX_PERFORMANCE_STROKES,
    MAX_TEXT_BYTES,
    Error,
    ForceCommand,
    LinkError,
    Message,
    PerformanceEvent,
    PerformCommand,
    PerformStroke,
    StopPerformance,
    Strike,
    decode_command,
    dumps,
)

from .pieces import press_to_strike_s


class Ticked:
    def __init__(self, instrument: profiles.Instrument) -> None:
        self.engine = Engine(instrument, EngineConfig(realtime=False))
        self.strikes: list[Strike] = []
        self.events: list[Message] = []
        self.engine.strike_listeners.append(self.strikes.append)
        self.engine.event_listeners.append(self.events.append)

    def until(self, predicate: object, limit_s: float) -> None:
        for _ in range(round(limit_s / self.engine.config.tick_s)):
            self.engine.tick()
            if predicate():  # type: ignore[operator]
                return
        raise AssertionError(f"not within {limit_s} s of engine time: {self.events[-3:]}")

    def performance_events(self) -> list[PerformanceEvent]:
        return [e for e in self.events if isinstance(e, PerformanceEvent)]


PIECE = [  # t (s from the start), bell, peak (N), press (s): distinct bells, each from rest
    (0.0, 28, 12.0, 0.2),
    (0.15, 55, 8.0, 0.2),
    (0.4, 4, 110.0, 0.2),
    (0.55, 40, 10.0, 0.15),
]


def test_a_performance_plays_on_engine_time_and_finishes(canberra: profiles.Instrument) -> None:
    t = Ticked(canberra)
    for _ in range(7):
        t.engine.tick()
    sent_at = t.engine.time_s
    t.engine.submit(
        PerformCommand(
            id="p1",
            strokes=[PerformStroke(t=a, bell=b, peak_n=f, press_s=p) for a, b, f, p in PIECE],
        )
    )
    t.engine.tick()
    (playing,) = t.performance_events()
    assert (playing.id, playing.state, playing.strokes, playing.played) == ("p1", "playing", 4, 0)
    assert playing.start_s == pytest.approx(sent_at + 0.2)  # the default lead
    t.until(lambda: len(t.performance_events()) == 2, 3.0)
    finished = t.performance_events()[1]
    assert (finished.state, finished.played) == ("finished", 4)
    assert [s.bell for s in t.strikes] == [b for _, b, _, _ in PIECE]
    tick = t.engine.config.tick_s
    for strike, (at, bell, peak, press) in zip(t.strikes, PIECE, strict=True):
        expected = playing.start_s + at + press_to_strike_s(canberra, bell, peak, press)
        assert abs(strike.t - expected) <= tick, (bell, strike.t, expected)
    # over: the last stroke's press and the strike it may bring are done
    last = max(a + p for a, _, _, p in PIECE)
    assert finished.t == pytest.approx(playing.start_s + last + 0.3, abs=tick)
    assert t.engine.performance is None


def test_stop_lets_go_of_every_baton_at_once(canberra: profiles.Instrument) -> None:
    t = Ticked(canberra)
    strokes = [
        PerformStroke(t=0.3 * i, bell=1 + (7 * i) % 55, peak_n=30.0, press_s=0.3) for i in range(20)
    ]
    t.engine.submit(PerformCommand(id="long", strokes=strokes, lead_s=0.0))
    t.engine.submit(ForceCommand(bell=20, action="press", force_n=3.0))  # a held force too
    t.until(lambda: len(t.strikes) >= 2, 3.0)
    t.until(lambda: bool(t.engine.pulses._active.any()), 1.0)  # a press under way
    t.engine.submit(StopPerformance())
    t.engine.tick()
    stopped = t.performance_events()[-1]
    assert (stopped.id, stopped.state) == ("long", "stopped")
    assert 2 <= stopped.played < 20
    assert t.engine.performance is None and not t.engine.pulses.busy()
    assert not t.engine.held.target.any()
    t.engine.tick()
    t.until(lambda: not t.engine.force.any(), 0.05)  # the held force ramps off (release)
    assert not t.engine.action.inputs[L.U_FINGER_STIFFNESS].any()  # no hand on any baton
    heard = len(t.strikes)
    t.until(lambda: t.engine.rest_s() > 0.0, 10.0)  # every bell settles: the engine rests
    late = [s for s in t.strikes[heard:] if s.t > stopped.t + 0.1]
    assert late == []  # nothing struck after the stop, but what was already falling


def test_a_second_performance_and_a_foreign_bell_are_refused(
    canberra: profiles.Instrument,
) -> None:
    t = Ticked(canberra)
    one = [PerformStroke(t=0.0, bell=10, peak_n=20.0, press_s=0.2)]
    t.engine.submit(PerformCommand(id="a", strokes=one * 1))
    t.engine.submit(PerformCommand(id="b", strokes=one))
    t.engine.submit(StopPerformance(id="b"))
    t.engine.tick()
    errors = [e for e in t.events if isinstance(e, Error)]
    assert [(e.command, e.message) for e in errors] == [
        ("perform", "perform: performance a is playing; stop it first"),
        ("stop_performance", "stop_performance: b is not playing (a is)"),
    ]
    t.engine.submit(StopPerformance(id="a"))
    t.engine.submit(
        PerformCommand(id="c", strokes=[PerformStroke(t=0.0, bell=99, peak_n=1.0, press_s=0.2)])
    )
    t.engine.tick()
    assert t.performance_events()[-1].state == "stopped"
    assert "lacks: [99]" in [e for e in t.events if isinstance(e, Error)][-1].message
    t.engine.submit(StopPerformance())
    t.engine.tick()
    last = [e for e in t.events if isinstance(e, Error)][-1]
    assert (last.command, last.message) == (
        "stop_performance",
        "stop_performance: no performance is playing",
    )


def test_the_largest_performance_fits_one_link_message() -> None:
    worst = PerformStroke(t=1799.999999, bell=128, peak_n=499.999999, press_s=0.123457)
    cmd = PerformCommand(id="x" * 64, strokes=[worst] * MAX_PERFORMANCE_STROKES, lead_s=0.2)
    text = dumps(cmd)
    assert len(text.encode()) < MAX_TEXT_BYTES
    assert decode_command(text) == cmd
    assert text.startswith('{"type":"perform","id":"xxx') and "[1799.999999,128," in text
    with pytest.raises(LinkError, match="perform: Expected `array` of length <= 4000"):
        decode_command(dumps(PerformCommand(id="y", strokes=[worst] * 4001)))
    with pytest.raises(
        LinkError, match=r"perform: Expected `float` <= 500.0 - at `\$.strokes\[0\]\[2\]`"
    ):
        decode_command('{"type":"perform","id":"z","strokes":[[0.0,1,501.0,0.2]]}')
