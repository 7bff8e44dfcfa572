"""The instrument profile: one pydantic schema, the single source of truth for profile files.

A profile file states the instrument, instrument-wide ``defaults`` for every bell's mechanism and
sound, and a ``bells`` list whose entries give each bell's identity and only the values where it
differs from the defaults. ``Bell`` is the fully resolved bell; ``partial_model(Bell)`` gives
the shape of the defaults and the per-bell overrides. All quantities are SI (m, kg, kg·m², rad,
N, N/m, s); note names are the edge format for pitch. ``profiles/schema.json`` is generated
from these models and checked against them by a test.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator

from .notes import midi_of

SCHEMA_VERSION: Literal[1] = 1

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Angle = Annotated[float, Field(ge=-math.pi / 2, le=math.pi / 2, allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Contact(_Model):
    """A penalty contact ``F = k d^n (1 + a d')`` (Hunt–Crossley), never pulling."""

    stiffness: Positive = Field(description="k, N/m^n")
    exponent: float = Field(ge=1.0, le=2.0, description="n: 1 for felt and rubber, 1.5 Hertz")
    damping_s_per_m: NonNegative = Field(description="a, s/m: energy loss grows with speed")


class Contacts(_Model):
    upper_felt: Contact = Field(description="détente beam, at the baton tip")
    lower_felt: Contact = Field(description="full-stroke beam, at the baton tip")
    bell: Contact = Field(description="bronze wall, at the clapper ball")
    damper: Contact = Field(description="rubber stopper, at the clapper cable point")


class Baton(_Model):
    """The wooden key, pivoted at its back end."""

    tip_arm_m: Positive = Field(description="pivot to the tip, where the player presses")
    cable_arm_m: Positive = Field(description="pivot to the baton cable")
    inertia_kg_m2: Positive = Field(description="baton and cable rod about the pivot")
    moment_kg_m: Finite = Field(description="first mass moment; its weight helps the player")
    tilt_rad: Angle = Field(description="centre of mass above horizontal at détente")
    full_stroke_rad: Positive = Field(le=0.6, description="baton angle at the lower felt beam")


class Crank(_Model):
    """The L-shaped bell crank in the tower."""

    baton_arm_m: Positive
    clapper_arm_m: Positive
    inertia_kg_m2: Positive
    moment_kg_m: NonNegative
    rest_rad: Angle = Field(description="centre of mass from vertical at détente")


class Clapper(_Model):
    """Rod, ball and lower rod (flight), pivoted inside the bell."""

    ball_kg: Positive
    rod_kg: NonNegative = Field(description="upper rod, uniform from the pivot to the ball")
    flight_kg: NonNegative = Field(description="lower rod, uniform from the ball to the cable")
    ball_arm_m: Positive = Field(description="pivot to the ball's striking point")
    cable_arm_m: Positive = Field(description="pivot to the clapper cable (end of the flight)")
    rest_rad: Angle = Field(description="from vertical at détente, toward the bell +")
    bell_rad: Positive = Field(le=0.2, description="clapper travel from détente to the bell")
    damper_rad: float = Field(le=0.0, ge=-0.2, allow_inf_nan=False,
                              description="clapper angle where the rubber damper engages")


class Spring(_Model):
    """Forward (pulls the clapper toward the bell, helping the player), return, or none; acts
    along the clapper cable."""

    kind: Literal["forward", "return", "none"]
    preload_n: NonNegative = 0.0
    stiffness_n_per_m: NonNegative = 0.0


class Friction(_Model):
    """Felt on the baton's guide rod, at the tip."""

    breakaway_n: NonNegative
    growth_n_per_rad: NonNegative = Field(description="the flexure presses harder as it bends")
    viscous_n_s_per_m: NonNegative


class Cable(_Model):
    """The baton–crank cable (the clapper–crank cable is always taut: rigid here)."""

    stiffness_n_per_m: Positive
    damping_n_s_per_m: NonNegative


class Sound(_Model):
    """Per-bell departures of the sound from the instrument's partial table."""

    t60_s: dict[str, Positive] = Field(
        default_factory=dict, description="decay time (s) by partial name, overriding T0·f^-b")
    cents: Finite = Field(0.0, description="tuning of the strike note against equal temperament")


class Bell(_Model):
    """One bell, resolved: identity, mechanism and sound."""

    bell: int = Field(ge=1, strict=True, description="1 = the bourdon (largest)")
    note: str = Field(description="sounding strike note, e.g. 'F#3'")
    weight_kg: Positive
    weight_source: Literal["stated", "estimate"] = "estimate"
    diameter_m: Positive
    baton: Baton
    crank: Crank
    clapper: Clapper
    spring: Spring
    friction: Friction
    cable: Cable
    contacts: Contacts
    resting_after_s: Positive = Field(
        description="unbroken bell contact after which the clapper counts as resting (damping)")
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

    name: str
    ratio: Positive
    top_octave_ratio: Positive | None = None
    level_db: Finite = Field(description="relative to the nominal, for a 440 Hz strike note")
    slope_db_per_octave: Finite
    t0_s: Positive = Field(description="T60 = t0 · (f_s / 200 Hz)^-b")
    b: Finite
    split: NonNegative | None = Field(None, description="doublet split, fraction of f")


class Acoustics(_Model):
    partials: list[Partial] = Field(min_length=1)
    resting_damping_factor: Positive = Field(
        description="decay-rate factor while the clapper rests on the bell (no measured figure "
                    "exists; SOUND.md suggests 5–20)")
    splash_db: Finite = Field(-20.0, description="attack noise level against the nominal")
    splash_s: Positive = 0.03
    t60_max_s: Positive = 120.0


class Calibration(_Model):
    """What ``carillon profile calibrate`` fits to (MODEL.md §4)."""

    break_force_anchors: list[tuple[Positive, Positive]] = Field(
        min_length=2, description="(bell weight kg, breakaway force N), log–log in between")
    reference_bell: int | None = Field(
        None, description="forward-sprung bell whose spring is fitted to forward_spring_share")
    forward_spring_share: float = Field(0.5, gt=0.0, lt=1.0)
    forward_spring_ratio: NonNegative = Field(
        0.4, description="spring force change détente→bell / preload, without a reference bell")
    return_spring_ratio: NonNegative = 0.5


class Keyboard(_Model):
    transposition_semitones: int = Field(
        ge=-24, le=24, description="sounding minus written pitch: -1 sounds a semitone lower")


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
        f"{model.__name__}Partial", __config__=ConfigDict(extra="forbid"), **fields)
    return partial


BellPartial = partial_model(Bell)


class ProfileFile(_Model):
    """The file: an instrument, its defaults and its bells' differences from them."""

    schema_version: Literal[1] = SCHEMA_VERSION
    id: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$", description="short name, e.g. 'canberra'")
    name: str = Field(min_length=1)
    place: str
    keyboard: Keyboard
    notes: list[str] = Field(default_factory=list, description="sources and estimates")
    calibration: Calibration
    acoustics: Acoustics
    defaults: BellPartial  # type: ignore[valid-type]
    bells: list[BellPartial] = Field(min_length=1)  # type: ignore[valid-type]

    def defaults_dict(self) -> dict[str, Any]:
        return self.defaults.model_dump(exclude_none=True)  # type: ignore[no-any-return,attr-defined]

    def bell_dicts(self) -> list[dict[str, Any]]:
        return [b.model_dump(exclude_none=True) for b in self.bells]  # type: ignore[attr-defined]
