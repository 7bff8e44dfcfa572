"""Build a whole instrument from its bell list by scaling one reference bell (MODEL.md §3).

As the Wollongong analysis did from Canberra's bell 4: the baton mechanism is identical across
the instrument; the clapper's length scales with the bell's diameter and its mass comes from the
bell list (or a founder's curve); its travel to the bell is a fixed angle; the crank is slightly
smaller for the top twenty bells; the bell-wall contact stiffness is set so that the Hertzian
contact lasts as SOUND.md gives (1.3–2 ms for a bourdon, 0.2–0.3 ms for a treble, at 1 m/s).
Every figure that is an estimate says so in ``REFERENCE`` and in the profile's ``notes``.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dynamics.calibrate import cable_damping_n_s_per_m
from dynamics.layout import GRAVITY_M_S2

from .notes import midi_of, name_of
from .params import clapper_inertia
from .schema import SCHEMA_VERSION
from .store import Instrument, resolve

_DEG = math.pi / 180.0


# The laws fitted to Canberra (profiles/canberra.json's calibration; a test keeps them equal),
# for instruments without measurements of their own
FORWARD_SPRING_RATIO = 0.334  # bell 4's spring: its force falls by a third to the bell
FORWARD_SPRING_EXPONENT = 3.003274  # how its lighter neighbours' springs flatten (bell 9's sweep)
FRICTION_PIVOT_N_PER_N = 0.000769839  # pivot friction per N of clapper load (bell 9's offset)
CABLE_DAMPING_RATIO = 0.042651  # the cable's damping (bells 4 and 7 moving 3 s)


@dataclass(frozen=True)
class Reference:
    """The reference bell (Canberra bell 4) and the scaling laws; SI units."""

    weight_kg: float = 3044.0
    diameter_m: float = 1.73
    clapper_kg: float = 102.0
    ball_arm_m: float = 0.95  # estimate: 0.55 × diameter
    ball_arm_exponent: float = 0.8  # clapper length ∝ diameter^0.8 (small bells: longer clappers)
    flight_fraction: float = 0.2  # the flight extends the clapper by 20 % below the ball
    mass_split: tuple[float, float, float] = (0.75, 0.15, 0.10)  # ball, rod, flight
    clapper_travel_rad: float = 1.8 * _DEG  # détente to bell: about 3 cm at the ball of bell 4
    let_off: float = 0.9  # the baton stops when the clapper has done 90 % of its travel
    damper_fraction: float = 0.05  # the rubber damper engages 5 % of the travel behind détente
    clapper_hold_n: float = 155.0  # MODEL §4: force at the clapper to hold it on the bell
    baton_tip_arm_m: float = 0.30
    baton_cable_arm_m: float = 0.15  # the cable leaves the baton at mid-length
    baton_full_stroke_rad: float = 12.0 * _DEG
    baton_tilt_rad: float = 6.0 * _DEG
    baton_inertia_kg_m2: float = 0.30 * 0.30**2 / 3 + 0.08 * 0.15**2  # 300 g of oak + rod
    baton_moment_kg_m: float = 0.03  # part counterweighted: its weight helps by about 1 N
    crank_travel_rad: float = 24.0 * _DEG
    crank_mass_kg: float = 1.2
    crank_moment_kg_m: float = 0.01
    crank_rest_rad: float = 45.0 * _DEG
    small_crank_bells: int = 20  # the top twenty get a slightly smaller crank
    small_crank_scale: float = 0.92
    friction_breakaway_n: float = 0.15  # the guide rod's felt; the pivots add with the load
    friction_growth_n: float = 0.1  # added over the full stroke
    viscous_n_s_per_m: float = 1.0
    cable_stiffness_n_per_m: float = 2.0e5  # steel wire and its fittings over the tower's drop
    cable_damping_ratio: float = CABLE_DAMPING_RATIO  # of critical, on the crank and clapper
    felt_stiffness_n_per_m: float = 1.0e5
    felt_damping_s_per_m: float = 6.0  # détente beam: a lively return
    lower_felt_damping_s_per_m: float = 20.0  # full-stroke beam: thick felt, hardly bouncing
    bell_damping_s_per_m: float = 0.3  # restitution about 0.75 at 1 m/s
    damper_stiffness_n_per_m: float = 5.0e4  # for the reference clapper, ∝ clapper mass
    damper_damping_s_per_m: float = 100.0  # rubber: lively at a bounce, dead at a rebound
    contact_time_bourdon_s: float = 1.6e-3  # at 1 m/s, for a 6 t bell (SOUND.md)
    contact_time_treble_s: float = 0.25e-3  # at 1 m/s, for a 7 kg bell
    resting_after_s: float = 0.02
    diameter_exponent: float = 0.42  # diameter ∝ weight^0.42 where the list gives none
    clapper_exponent: float = 0.846  # clapper mass ∝ weight^0.846 where the list gives none


REFERENCE = Reference()

# SOUND.md's partial table of a minor-third bell, levels, decays and ratios refitted to its
# "Measured on a real carillon" (docs/sound.md, "The partial table"); doublets: each bell draws
# its beat (Hz) and its twin's depth (dB) within these ranges from its seed
_BEATING = (0.5, 9.0)  # dB: beats 6–31 dB deep
PARTIALS: list[dict[str, Any]] = [
    dict(
        name="hum",
        ratio=0.5,
        level_db=-17,
        slope_db_per_octave=11.0,
        t0_s=100,
        b=1.09,
        t60_min_s=4.0,
        beat_hz=(0.05, 0.6),
        doublet_db=_BEATING,
    ),
    dict(
        name="prime",
        ratio=1.0,
        level_db=-17,
        slope_db_per_octave=7.5,
        t0_s=37,
        b=1.05,
        t60_min_s=2.0,
        beat_hz=(0.1, 1.0),
        doublet_db=_BEATING,
    ),
    dict(
        name="tierce",
        ratio=1.2,
        level_db=-12,
        slope_db_per_octave=7.5,
        t0_s=25,
        b=0.89,
        t60_min_s=2.4,
        beat_hz=(0.1, 1.5),
        doublet_db=_BEATING,
    ),
    dict(name="quint", ratio=1.5, level_db=-33, slope_db_per_octave=6.0, t0_s=12.6, b=0.97),
    dict(
        name="nominal",
        ratio=2.0,
        level_db=0,
        slope_db_per_octave=0,
        t0_s=5.8,
        b=0.40,
        t60_min_s=1.8,
        beat_hz=(0.05, 0.5),
        doublet_db=(18.0, 40.0),
    ),
    dict(name="deciem", ratio=2.52, level_db=-33, slope_db_per_octave=2.0, t0_s=10, b=1.00),
    dict(name="undeciem", ratio=2.63, level_db=-22, slope_db_per_octave=-4.0, t0_s=9, b=0.90),
    dict(
        name="superquint",
        ratio=2.975,
        top_octave_ratio=2.85,
        ratio_cents_per_octave=-6.0,
        level_db=-6.5,
        slope_db_per_octave=-3.5,
        t0_s=10,
        b=0.71,
        t60_min_s=1.4,
        beat_hz=(0.2, 2.0),
        doublet_db=(1.0, 12.0),
    ),
    dict(
        name="octave_nominal",
        ratio=4.085,
        top_octave_ratio=3.95,
        ratio_cents_per_octave=-15.0,
        level_db=-7.5,
        slope_db_per_octave=-6.5,
        t0_s=7.5,
        b=0.70,
        beat_hz=(0.2, 2.0),
        doublet_db=(1.0, 12.0),
    ),
    dict(
        name="upper_fourth",
        ratio=5.31,
        ratio_cents_per_octave=-10.0,
        level_db=-9,
        slope_db_per_octave=-4.0,
        t0_s=6.5,
        b=0.90,
    ),
    dict(
        name="upper_sixth",
        ratio=6.60,
        ratio_cents_per_octave=-12.0,
        level_db=-11.5,
        slope_db_per_octave=0.0,
        t0_s=6.4,
        b=0.84,
    ),
    dict(
        name="double_octave",
        ratio=8.02,
        ratio_cents_per_octave=-10.0,
        level_db=-20,
        slope_db_per_octave=-6.0,
        t0_s=5.0,
        b=0.80,
    ),
]
# the strike transient and the clang (docs/sound.md, "The strike")
ACOUSTICS: dict[str, Any] = dict(
    splash_db=0.0, splash_s=0.03, clang_db=-18.0, clang_modes=12, clang_t60_s=2.5
)

BREAK_FORCE_ANCHORS = [(6000.0, 25.0), (3044.0, 10.0), (96.3, 1.5), (7.0, 1.1)]


@dataclass(frozen=True)
class ListedBell:
    """One row of a bell list: number, sounding note, weight and what else the list knows."""

    bell: int
    note: str
    weight_kg: float
    weight_source: str = "estimate"
    diameter_m: float | None = None
    clapper_kg: float | None = None
    spring: str | None = None
    t60_s: dict[str, float] | None = None


_ALIASES = {
    "note": ("note", "strike_note"),
    "diameter_m": ("diameter_m", "diameter_m_est"),
    "clapper_kg": ("clapper_kg", "clapper_kg_est"),
}


def read_bell_list(path: str | Path) -> list[ListedBell]:
    """Read a CSV bell list (``#`` lines are comments): columns ``bell``, ``note`` (or
    ``strike_note``), ``weight_kg``; optional ``weight_source``, ``diameter_m``,
    ``clapper_kg``, ``spring``, and ``t60_<partial>_s`` decay times. ``ValueError`` names the
    row and column of anything malformed."""
    text = Path(path).read_text(encoding="utf-8").splitlines()
    lines = [
        (n, line)
        for n, line in enumerate(text, start=1)
        if line.strip() and not line.startswith("#")
    ]
    rows = list(csv.DictReader((line for _, line in lines), restval=""))
    if not rows:
        raise ValueError(f"{path}: no bells listed")

    def pick(row: dict[str, str], key: str) -> str | None:
        for alias in _ALIASES.get(key, (key,)):
            if row.get(alias) not in (None, ""):
                return row[alias]
        return None

    out = []
    for (n, _), row in zip(lines[1:], rows, strict=True):  # n: the row's line in the file
        try:
            if None in row:
                raise ValueError(f"more fields than the header names: {row[None]}")
            bell = int(row["bell"])
            note = pick(row, "note")
            if note is None:
                raise KeyError("note")
            midi_of(note)
            weight = float(row["weight_kg"])
            if not weight > 0.0:
                raise ValueError(f"weight_kg must be > 0, got {weight}")
            d = pick(row, "diameter_m")
            c = pick(row, "clapper_kg")
            t60 = {
                k[4:].removesuffix("_est").removesuffix("_s"): float(v)
                for k, v in row.items()
                if k.startswith("t60_") and v not in (None, "")
            }
            out.append(
                ListedBell(
                    bell,
                    note,
                    weight,
                    row.get("weight_source") or "estimate",
                    float(d) if d else None,
                    float(c) if c else None,
                    row.get("spring") or None,
                    t60 or None,
                )
            )
        except KeyError as e:
            raise ValueError(f"{path}: line {n}: missing column {e}") from None
        except ValueError as e:
            raise ValueError(f"{path}: line {n}: {e}") from None
    return out


def spring_by_weight(weight_kg: float) -> str:
    """Canberra's layout by weight, for lists that give none: forward springs down to 100 kg,
    none down to 45 kg, return springs above."""
    return "forward" if weight_kg >= 100.0 else ("none" if weight_kg >= 45.0 else "return")


def contact_time_s(weight_kg: float, ref: Reference = REFERENCE) -> float:
    """Bell–clapper contact time (s) at 1 m/s, log–log between a 7 kg treble and a 6 t bourdon."""
    x = math.log(weight_kg / 7.0) / math.log(6000.0 / 7.0)
    return math.exp(
        math.log(ref.contact_time_treble_s)
        + x * math.log(ref.contact_time_bourdon_s / ref.contact_time_treble_s)
    )


def _clapper(
    weight: float, clapper_kg: float | None, diameter: float, ref: Reference
) -> dict[str, float]:
    mass = clapper_kg or ref.clapper_kg * (weight / ref.weight_kg) ** ref.clapper_exponent
    r = ref.ball_arm_m * (diameter / ref.diameter_m) ** ref.ball_arm_exponent
    ball, rod, flight = (mass * s for s in ref.mass_split)
    return dict(
        ball_kg=ball,
        rod_kg=rod,
        flight_kg=flight,
        ball_arm_m=r,
        cable_arm_m=r * (1.0 + ref.flight_fraction),
    )


def reference_rest_rad(ref: Reference = REFERENCE) -> float:
    """The clapper's rest angle from vertical that makes holding the reference clapper on its
    bell take ``clapper_hold_n`` at the cable without a spring (MODEL §4: 155 N)."""
    c = _clapper(ref.weight_kg, ref.clapper_kg, ref.diameter_m, ref)
    _inertia, moment = clapper_inertia(**c)
    s = ref.clapper_hold_n * c["cable_arm_m"] / (moment * GRAVITY_M_S2)
    return math.asin(s) - ref.clapper_travel_rad


def _defaults(ref: Reference) -> dict[str, Any]:
    felt = dict(
        stiffness=ref.felt_stiffness_n_per_m, exponent=1.0, damping_s_per_m=ref.felt_damping_s_per_m
    )
    return {
        "baton": dict(
            tip_arm_m=ref.baton_tip_arm_m,
            cable_arm_m=ref.baton_cable_arm_m,
            inertia_kg_m2=ref.baton_inertia_kg_m2,
            moment_kg_m=ref.baton_moment_kg_m,
            tilt_rad=ref.baton_tilt_rad,
            full_stroke_rad=ref.baton_full_stroke_rad,
        ),
        "crank": dict(moment_kg_m=ref.crank_moment_kg_m, rest_rad=ref.crank_rest_rad),
        "clapper": dict(
            rest_rad=reference_rest_rad(ref),
            bell_rad=ref.clapper_travel_rad,
            damper_rad=-ref.damper_fraction * ref.clapper_travel_rad,
        ),
        "spring": dict(preload_n=0.0, stiffness_n_per_m=0.0),
        "friction": dict(
            breakaway_n=ref.friction_breakaway_n,
            growth_n_per_rad=ref.friction_growth_n / ref.baton_full_stroke_rad,
            viscous_n_s_per_m=ref.viscous_n_s_per_m,
        ),
        "cable": dict(stiffness_n_per_m=ref.cable_stiffness_n_per_m),
        "contacts": {
            "upper_felt": felt,
            "lower_felt": {**felt, "damping_s_per_m": ref.lower_felt_damping_s_per_m},
            "bell": dict(exponent=1.5, damping_s_per_m=ref.bell_damping_s_per_m),
            "damper": dict(exponent=1.0, damping_s_per_m=ref.damper_damping_s_per_m),
        },
        "resting_after_s": ref.resting_after_s,
        "sound": {"t60_s": {}, "cents": 0.0},
    }


def _bell_entry(row: ListedBell, n_bells: int, position: int, ref: Reference) -> dict[str, Any]:
    diameter = (
        row.diameter_m or ref.diameter_m * (row.weight_kg / ref.weight_kg) ** ref.diameter_exponent
    )
    clapper = _clapper(row.weight_kg, row.clapper_kg, diameter, ref)
    scale = ref.small_crank_scale if position >= n_bells - ref.small_crank_bells else 1.0
    baton_arm = ref.baton_cable_arm_m * ref.baton_full_stroke_rad / ref.crank_travel_rad
    rho = ref.let_off * ref.clapper_travel_rad / ref.crank_travel_rad
    clapper_arm = rho * clapper["cable_arm_m"]
    crank_mass = ref.crank_mass_kg * scale**2
    crank = dict(
        baton_arm_m=baton_arm * scale,
        clapper_arm_m=clapper_arm * scale,
        inertia_kg_m2=crank_mass * ((baton_arm * scale) ** 2 + (clapper_arm * scale) ** 2) / 3.0,
    )
    i1, _moment = clapper_inertia(**clapper)
    rho_b = crank["clapper_arm_m"] / clapper["cable_arm_m"]
    j = crank["inertia_kg_m2"] + rho_b**2 * i1
    m_ball = j / (rho_b * clapper["ball_arm_m"]) ** 2  # crank + clapper seen at the ball
    m_cable = j / crank["baton_arm_m"] ** 2  # ... and at the baton cable
    cable_damping = cable_damping_n_s_per_m(
        ref.cable_stiffness_n_per_m, m_cable, ref.cable_damping_ratio
    )
    tc = contact_time_s(row.weight_kg, ref)
    hertz_k = math.sqrt(2.9432**5 * m_ball**2 / tc**5)  # t_c = 2.94 (m²/(k² v))^(1/5), v = 1
    clapper_mass = sum(clapper[k] for k in ("ball_kg", "rod_kg", "flight_kg"))
    entry: dict[str, Any] = {
        "bell": row.bell,
        "note": row.note,
        "weight_kg": row.weight_kg,
        "weight_source": "stated" if row.weight_source == "stated" else "estimate",
        "diameter_m": diameter,
        "crank": crank,
        "clapper": clapper,
        "cable": {"damping_n_s_per_m": cable_damping},
        "spring": {"kind": row.spring or spring_by_weight(row.weight_kg)},
        "contacts": {
            "bell": {"stiffness": hertz_k},
            "damper": {"stiffness": ref.damper_stiffness_n_per_m * clapper_mass / ref.clapper_kg},
        },
    }
    if row.t60_s:
        entry["sound"] = {"t60_s": row.t60_s}
    return entry


def generate(
    bell_list: str | Path | list[ListedBell],
    *,
    id: str,
    name: str,
    place: str,
    transposition_semitones: int,
    reference_bell: int | None = None,
    notes: list[str] | None = None,
    targets: dict[str, Any] | None = None,
    ref: Reference = REFERENCE,
) -> Instrument:
    """An uncalibrated instrument from a bell list (a CSV path or rows). ``targets`` adds
    dynamic calibration targets (``sweep``, ``free_motion``: schema ``Calibration``); without
    them the instrument inherits the laws fitted to Canberra."""
    rows = read_bell_list(bell_list) if isinstance(bell_list, str | Path) else bell_list
    defaults = _defaults(ref)
    bells = [_bell_entry(r, len(rows), i, ref) for i, r in enumerate(rows)]
    doc = {
        "schema_version": SCHEMA_VERSION,
        "id": id,
        "name": name,
        "place": place,
        "keyboard": {"transposition_semitones": transposition_semitones},
        "notes": list(notes or [])
        + [
            "Generated by scaling Canberra bell 4 (MODEL.md §3); clapper geometry, masses "
            "where not listed, contact stiffness and damping are estimates.",
            "Resting clapper: decay rates multiplied by acoustics.resting_damping_factor (10, "
            "chosen within SOUND.md's 5–20; no measured figure exists).",
        ],
        "calibration": {
            "break_force_anchors": BREAK_FORCE_ANCHORS,
            "reference_bell": reference_bell,
            "forward_spring_ratio": FORWARD_SPRING_RATIO,
            "forward_spring_exponent": FORWARD_SPRING_EXPONENT,
            "friction_pivot_n_per_n": FRICTION_PIVOT_N_PER_N,
            "cable_damping_ratio": ref.cable_damping_ratio,
            **(targets or {}),
        },
        "acoustics": {"partials": PARTIALS, "resting_damping_factor": 10.0, **ACOUSTICS},
        "defaults": defaults,
        "bells": bells,
    }
    return resolve(doc, source=id)


def keyboard(inst: Instrument) -> list[dict[str, Any]]:
    """The clavier: each bell's written key (its sounding note less the transposition), and
    whether it sits on the sharps' row."""
    out = []
    for b in inst.bells:
        key = b.midi - inst.keyboard.transposition_semitones
        out.append(
            {
                "bell": b.bell,
                "note": b.note,
                "key": name_of(key),
                "key_midi": key,
                "sharp": "#" in name_of(key),
            }
        )
    return out
