"""The shipped profiles: regenerated exactly by their recipes, and the facts they must state."""

from __future__ import annotations

from pathlib import Path

import pytest

import profiles
import profiles.recipes
from dynamics import stability
from dynamics.model import REALTIME_STEP_S

PROFILES_DIR = Path(profiles.__file__).parent


def test_shipped_list() -> None:
    assert profiles.shipped() == ["canberra", "loughborough"]


@pytest.mark.parametrize("id", ["canberra", "loughborough"])
def test_shipped_profile_regenerates_exactly(id: str) -> None:
    built = profiles.dump_json(profiles.recipes.build(id))
    on_disk = (PROFILES_DIR / f"{id}.json").read_text(encoding="utf-8")
    assert built == on_disk, f"profiles/{id}.json is not what profiles.recipes.build({id!r}) gives"


def test_canberra_facts(canberra: profiles.Instrument) -> None:
    bells = canberra.bells
    assert len(bells) == 55
    assert [b.bell for b in bells] == list(range(1, 56))
    first, last = bells[0], bells[-1]
    assert (first.note, first.weight_kg, first.weight_source) == ("F#3", 6000.0, "stated")
    assert (last.note, last.weight_kg, last.weight_source) == ("C#8", 7.0, "stated")
    kinds = {b.bell: b.spring.kind for b in bells}
    assert all(kinds[n] == "forward" for n in range(1, 28))
    assert all(kinds[n] == "none" for n in range(28, 35))
    assert all(kinds[n] == "return" for n in range(35, 56))
    assert canberra.keyboard.transposition_semitones == -1


def test_loughborough_facts(loughborough: profiles.Instrument) -> None:
    bells = loughborough.bells
    assert len(bells) == 47
    assert (bells[0].note, bells[0].weight_kg, bells[0].weight_source) == ("G#3", 4210.0, "stated")
    smallest = min(b.weight_kg for b in bells)
    assert 5.0 <= smallest <= 8.0
    sounding = {b.note for b in bells}
    assert "A3" not in sounding and "B3" not in sounding
    assert loughborough.keyboard.transposition_semitones == -4


@pytest.mark.parametrize("id", ["canberra", "loughborough"])
def test_weights_fall_strictly_with_bell_number(id: str) -> None:
    bells = profiles.load(id).bells
    weights = [b.weight_kg for b in bells]
    assert all(a > b for a, b in zip(weights, weights[1:], strict=False)), weights
    midis = [b.midi for b in bells]
    assert all(a < b for a, b in zip(midis, midis[1:], strict=False)), "pitch rises with bell"


@pytest.mark.parametrize("id", ["canberra", "loughborough"])
def test_notes_mention_estimates(id: str) -> None:
    inst = profiles.load(id)
    assert any("estimate" in n.lower() for n in inst.notes), inst.notes


@pytest.mark.parametrize("id", ["canberra", "loughborough"])
def test_shipped_profiles_are_integrable(id: str) -> None:
    inst = profiles.load(id)
    params = profiles.to_params(inst)
    assert params.shape[1] == len(inst.bells)
    assert stability.unstable(params, REALTIME_STEP_S) == []
