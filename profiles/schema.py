"""The instrument profile: one pydantic schema, the single source of truth for profile files.

A profile file states the instrument, instrument-wide ``defaults`` for every bell's mechanism and
sound, and a ``bells`` list whose entries give each bell's identity and only the values where it
differs from the defaults. ``Bell`` is the fully resolved bell; ``partial_model(Bell)`` gives
the shape of the defaults and the per-bell overrides. All quantities are SI (m, kg, kg·m², rad,
N, N/m, s); note names are the edge format for pitch. ``profiles/schema.json`` is generated
from these models and checked against them by a test.

Every number has a physical range (``ge``/``le``; a few exclusive ``gt``/``lt``) that no real
carillon goes past and every real one fits inside, with wide margins around the shipped and
generated profiles (docs/api.md, "Ranges", lists them and says where each comes from); every
string and list has a length limit. A value outside is refused, naming the field.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator, model_validator

from .notes import midi_of

SCHEMA_VERSION: Literal[1] = 1

MAX_BELLS = 128  # the largest carillons have 77 bells
BELL_WEIGHT_KG = (1.0, 40_000.0)  # the lightest trebles weigh about 5 kg, heaviest bourdons 20 t
MAX_TEXT = 200  # a name or place, in characters
MAX_NOTE_TEXT = 2_000  # one of the profile's notes

Angle = Annotated[float, Field(ge=-math.pi / 2, le=math.pi / 2, allow_inf_nan=False)]
Weight = Annotated[float, Field(ge=BELL_WEIGHT_KG[0], le=BELL_WEIGHT_KG[1], allow_inf_nan=False)]
T60 = Annotated[float, Field(ge=0.01, le=600.0, allow_inf_nan=False)]
PartialName = Annotated[str, Field(min_length=1, max_length=32)]
BeatHz = Annotated[float, Field(ge=0.0, le=20.0, allow_inf_nan=False)]
DoubletDb = Annotated[float, Field(ge=0.0, le=60.0, allow_inf_nan=False)]


def span(lo: float, hi: float, description: str | None = None, default: Any = ...) -> Any:
    """A number bounded to the physical range ``lo``..``hi`` (inclusive, finite)."""
    return Field(default, ge=lo, le=hi, allow_inf_nan=False, description=description)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Contact(_Model):
    """A penalty contact ``F = k d^n (1 + a d')`` (Hunt–Crossley), never pulling. Each kind
    bounds its stiffness (its unit, N/m^n, depends on the exponent)."""

    stiffness: float = span(1.0, 1e14, "k, N/m^n")
    exponent: float = span(1.0, 2.0, "n: 1 for felt and rubber, 1.5 Hertz")
    damping_s_per_m: float = span(0.0, 1e3, "a, s/m: energy loss grows with speed")


class FeltContact(Contact):
    stiffness: float = span(1e2, 1e10, "k, N/m^n (a linear felt: about 1e5 N/m)")


class DamperContact(Contact):
    stiffness: float = span(1.0, 1e10, "k, N/m^n (linear rubber: 1e2–1e5 N/m)")


class BellContact(Contact):
    stiffness: float = span(1e6, 1e14, "k, N/m^n (Hertzian bronze: 1e10–1e12 N/m^1.5)")


class Contacts(_Model):
    upper_felt: FeltContact = Field(description="détente beam, at the baton tip")
    lower_felt: FeltContact = Field(description="full-stroke beam, at the baton tip")
    bell: BellContact = Field(description="bronze wall, at the clapper ball")
    damper: DamperContact = Field(description="rubber stopper, at the clapper cable point")


class Baton(_Model):
    """The wooden key, pivoted at its back end."""

    tip_arm_m: float = span(0.05, 2.0, "pivot to the tip, where the player presses")
    cable_arm_m: float = span(0.01, 2.0, "pivot to the baton cable")
    inertia_kg_m2: float = span(1e-5, 5.0, "baton and cable rod about the pivot")
    moment_kg_m: float = span(-5.0, 5.0, "first mass moment; its weight helps the player")
    tilt_rad: Angle = Field(description="centre of mass above horizontal at détente")
    full_stroke_rad: float = Field(
        gt=0.0, le=0.6, allow_inf_nan=False, description="baton angle at the lower felt beam"
    )


class Crank(_Model):
    """The L-shaped bell crank in the tower."""

    baton_arm_m: float = span(0.001, 1.0)
    clapper_arm_m: float = span(0.001, 1.0)
    inertia_kg_m2: float = span(1e-6, 5.0)
    moment_kg_m: float = span(0.0, 5.0)
    rest_rad: Angle = Field(description="centre of mass from vertical at détente")


class Clapper(_Model):
    """Rod, ball and lower rod (flight), pivoted inside the bell."""

    ball_kg: float = span(0.01, 3_000.0)
    rod_kg: float = span(0.0, 3_000.0, "upper rod, uniform from the pivot to the ball")
    flight_kg: float = span(0.0, 3_000.0, "lower rod, uniform from the ball to the cable")
    ball_arm_m: float = span(0.02, 5.0, "pivot to the ball's striking point")
    cable_arm_m: float = span(0.02, 6.0, "pivot to the clapper cable (end of the flight)")
    rest_rad: Angle = Field(description="from vertical at détente, toward the bell +")
    bell_rad: float = Field(
        gt=0.0, le=0.2, allow_inf_nan=False, description="clapper travel from détente to the bell"
    )
    damper_rad: float = span(-0.2, 0.0, "clapper angle where the rubber damper engages")


class Spring(_Model):
    """Forward (pulls the clapper toward the bell, helping the player), return, or none; acts
    along the clapper cable."""

    kind: Literal["forward", "return", "none"]
    preload_n: float = span(0.0, 1e4, default=0.0)
    stiffness_n_per_m: float = span(0.0, 1e6, default=0.0)


class Friction(_Model):
    """Felt on the baton's guide rod, at the tip."""

    breakaway_n: float = span(0.0, 100.0)
    growth_n_per_rad: float = span(0.0, 1e3, "the flexure presses harder as it bends")
    viscous_n_s_per_m: float = span(0.0, 1e3)


class Cable(_Model):
    """The baton–crank cable (the clapper–crank cable is always taut: rigid here)."""

    stiffness_n_per_m: float = span(1e3, 1e8)
    damping_n_s_per_m: float = span(0.0, 1e6)


class Sound(_Model):
    """Per-bell departures of the sound from the instrument's partial table."""

    t60_s: dict[PartialName, T60] = Field(
        default_factory=dict,
        max_length=64,
        description="decay time (s) by partial name, overriding T0·f^-b",
    )
    cents: float = span(
        -100.0, 100.0, "tuning of the strike note against equal temperament", default=0.0
    )
    seed: int | None = Field(
        None,
        ge=0,
        le=2**32 - 1,
        description="seed of the bell's own doublets and clang (default 1000 · MIDI note + bell)",
    )


class Bell(_Model):
    """One bell, resolved: identity, mechanism and sound."""

    bell: int = Field(ge=1, le=MAX_BELLS, strict=True, description="1 = the bourdon (largest)")
    note: str = Field(max_length=8, description="sounding strike note, e.g. 'F#3'")
    weight_kg: Weight
    weight_source: Literal["stated", "estimate"] = "estimate"
    diameter_m: float = span(0.05, 6.0)
    baton: Baton
    crank: Crank
    clapper: Clapper
    spring: Spring
    friction: Friction
    cable: Cable
    contacts: Contacts
    resting_after_s: float = span(
        0.001, 2.0, "unbroken bell contact after which the clapper counts as resting (damping)"
    )
    sound: Sound = Field(default_factory=Sound)

    @field_validator("note")
    @classmethod
    def _note(cls, v: str) -> str:
        midi_of(v)
        return v

    @property
    def midi(self) -> int:
        return midi_of(self.note)


class Partial(_Model):
    """One partial of the bell sound (SOUND.md): ratio to the strike note, level, decay."""

    name: PartialName
    ratio: float = span(0.1, 20.0)
    top_octave_ratio: float | None = span(0.1, 20.0, default=None)
    level_db: float = span(-120.0, 60.0, "relative to the nominal, for a 440 Hz strike note")
    slope_db_per_octave: float = span(-40.0, 40.0)
    t0_s: float = span(0.01, 1_000.0, "T60 = t0 · (f_s / 200 Hz)^-b")
    b: float = span(0.0, 4.0)
    ratio_cents_per_octave: float = span(
        -100.0,
        100.0,
        "drift of the ratio, cents per octave of the strike note above 440 Hz "
        "(not in the top octave)",
        0.0,
    )
    t60_min_s: float = span(0.0, 600.0, "T60 never shorter than this (s)", 0.0)
    beat_hz: tuple[BeatHz, BeatHz] | None = Field(
        None, description="a doublet: range (lo, hi) of each bell's beat, Hz, drawn from its seed"
    )
    doublet_db: tuple[DoubletDb, DoubletDb] | None = Field(
        None, description="range (lo, hi) of how far a doublet's twin sits under it, dB"
    )

    @model_validator(mode="before")
    @classmethod
    def _saved_before_doublet_ranges(cls, data: Any) -> Any:
        """A profile saved before doublets were drawn per bell carried ``split`` (one ratio
        times frequency for every bell): it is read and dropped, so such a profile still
        loads; its partial then has no doublet unless ``beat_hz`` and ``doublet_db`` say so."""
        if isinstance(data, dict) and "split" in data:
            data = {k: v for k, v in data.items() if k != "split"}
        return data

    @model_validator(mode="after")
    def _doublet(self) -> Partial:
        if (self.beat_hz is None) != (self.doublet_db is None):
            raise ValueError(f"partial {self.name}: beat_hz and doublet_db go together")
        for key in ("beat_hz", "doublet_db"):
            pair = getattr(self, key)
            if pair is not None and pair[0] > pair[1]:
                raise ValueError(f"partial {self.name}: {key} low end {pair[0]} above {pair[1]}")
        return self


class Acoustics(_Model):
    partials: list[Partial] = Field(min_length=1, max_length=64)
    resting_damping_factor: float = span(
        1.0,
        1_000.0,
        "decay-rate factor while the clapper rests on the bell (no measured "
        "figure exists; SOUND.md suggests 5–20)",
    )
    splash_db: float = span(-120.0, 20.0, "strike transient level against the nominal", -20.0)
    splash_s: float = span(0.001, 1.0, "strike transient length at the reference contact (s)", 0.03)
    t60_max_s: float = span(1.0, 600.0, default=120.0)
    clang_db: float = span(
        -120.0, 0.0, "the clang's level against the nominal, all its modes", -120.0
    )
    clang_modes: int = Field(0, ge=0, le=32, description="modes of the clang (0: none)")
    clang_t60_s: float = span(0.05, 30.0, "the clang's T60 at a 200 Hz strike note (s)", 2.0)


class SweepTarget(_Model):
    """A slow sweep's regression lines (MODEL.md §5, bell 9): what the fit aims at."""

    bell: int = Field(ge=1, le=MAX_BELLS, strict=True, description="the bell swept")
    speed_m_s: float = span(1e-4, 0.5, "tip speed of the sweep")
    slope_n_per_m: float = span(0.0, 1000.0, "force on tip position, both ways (80 = 0.8 N/cm)")
    offset_n: float = span(0.0, 20.0, "the down-stroke's line above the up-stroke's")


class FreeMotionTarget(_Model):
    """Released from full stroke, the baton stays past ±1 mm of détente this long."""

    bell: int = Field(ge=1, le=MAX_BELLS, strict=True)
    moving_s: float = span(0.01, 30.0, "seconds in motion past ±1 mm of détente")


class Calibration(_Model):
    """What ``carillon profile calibrate`` fits to (MODEL.md §4, §5), and the instrument-wide
    laws it fits (``dynamics.calibrate.Laws``)."""

    break_force_anchors: list[
        tuple[Weight, Annotated[float, Field(ge=0.01, le=200.0, allow_inf_nan=False)]]
    ] = Field(
        min_length=2,
        max_length=64,
        description="(bell weight kg, breakaway force N), log–log in between",
    )
    reference_bell: int | None = Field(
        None,
        ge=1,
        le=MAX_BELLS,
        description="forward-sprung bell whose spring is fitted to forward_spring_share",
    )
    forward_spring_share: float = Field(0.5, gt=0.0, lt=1.0, allow_inf_nan=False)
    forward_spring_ratio: float = span(
        0.0, 10.0, "spring force change détente→bell / preload, without a reference bell", 0.4
    )
    return_spring_ratio: float = span(0.0, 10.0, default=0.5)
    forward_spring_exponent: float = span(
        0.0,
        20.0,
        "forward springs of bells lighter than the reference fall by ratio × "
        "(weight / reference weight)^exponent: flatter toward the treble",
        0.0,
    )
    friction_pivot_n_per_n: float = span(
        0.0,
        0.01,
        "felt friction grows by this many N at the tip per N of the clapper's "
        "weight at its cable (pivot friction, lumped at the guide rod)",
        0.0,
    )
    cable_damping_ratio: float = span(
        0.0,
        1.0,
        "the baton cable's damping, fraction of critical against the crank and "
        "clapper: how much motion survives each return onto the détente felt",
        0.25,
    )
    sweep: SweepTarget | None = Field(None, description="a slow sweep's slope and offset")
    free_motion: list[FreeMotionTarget] = Field(
        default_factory=list,
        max_length=MAX_BELLS,
        description="how long released batons keep moving",
    )


class Keyboard(_Model):
    transposition_semitones: int = Field(
        ge=-24, le=24, description="sounding minus written pitch: -1 sounds a semitone lower"
    )


@cache
def partial_model(model: type[BaseModel]) -> type[BaseModel]:
    """``model`` with every field optional (recursively): the shape of defaults and overrides."""
    fields: dict[str, Any] = {}
    for name, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            ann = partial_model(ann)
        elif info.metadata:  # keep the field's limits (gt, ge, allow_inf_nan, ...)
            ann = Annotated[(ann, *info.metadata)]  # type: ignore[assignment]
        fields[name] = (Optional[ann], Field(None, description=info.description))  # noqa: UP045
    partial: type[BaseModel] = create_model(
        f"{model.__name__}Partial", __config__=ConfigDict(extra="forbid"), **fields
    )
    return partial


BellPartial = partial_model(Bell)


class ProfileFile(_Model):
    """The file: an instrument, its defaults and its bells' differences from them."""

    schema_version: Literal[1] = SCHEMA_VERSION
    id: str = Field(
        pattern=r"^[a-z0-9][a-z0-9_-]*$", max_length=64, description="short name, e.g. 'canberra'"
    )
    name: str = Field(min_length=1, max_length=MAX_TEXT)
    place: str = Field(max_length=MAX_TEXT)
    keyboard: Keyboard
    notes: list[Annotated[str, Field(max_length=MAX_NOTE_TEXT)]] = Field(
        default_factory=list, max_length=100, description="sources and estimates"
    )
    calibration: Calibration
    acoustics: Acoustics
    defaults: BellPartial  # type: ignore[valid-type]
    bells: list[BellPartial] = Field(  # type: ignore[valid-type]
        min_length=1, max_length=MAX_BELLS
    )

    def defaults_dict(self) -> dict[str, Any]:
        return self.defaults.model_dump(exclude_none=True)  # type: ignore[no-any-return,attr-defined]

    def bell_dicts(self) -> list[dict[str, Any]]:
        return [b.model_dump(exclude_none=True) for b in self.bells]  # type: ignore[attr-defined]
