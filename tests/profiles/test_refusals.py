"""Bad profiles are refused with a ProfileError that names the bell and the field."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import profiles
from profiles import ProfileError

PROFILES_DIR = Path(profiles.__file__).parent
_CANBERRA = json.loads((PROFILES_DIR / "canberra.json").read_text(encoding="utf-8"))


def _doc() -> dict[str, Any]:
    doc: dict[str, Any] = copy.deepcopy(_CANBERRA)
    return doc


def _bell(doc: dict[str, Any], number: int) -> dict[str, Any]:
    (entry,) = [b for b in doc["bells"] if b["bell"] == number]
    return entry  # type: ignore[no-any-return]


def _refused(doc: Any) -> str:
    with pytest.raises(ProfileError) as info:
        profiles.resolve(doc, source="t")
    return str(info.value)


def test_the_unmodified_document_resolves() -> None:
    inst = profiles.resolve(_doc(), source="t")
    assert len(inst.bells) == 55


def test_negative_ball_mass() -> None:
    doc = _doc()
    _bell(doc, 7)["clapper"]["ball_kg"] = -1.0
    msg = _refused(doc)
    assert "bell 7" in msg and "clapper.ball_kg" in msg


def test_nan_mass() -> None:
    doc = _doc()
    _bell(doc, 12)["clapper"]["ball_kg"] = float("nan")
    msg = _refused(doc)
    assert "bell 12" in msg and "clapper.ball_kg" in msg


def test_missing_required_field() -> None:
    doc = _doc()
    del doc["defaults"]["baton"]
    msg = _refused(doc)
    assert "bell 1" in msg and "baton" in msg


def test_duplicate_bell_number() -> None:
    doc = _doc()
    _bell(doc, 4)["bell"] = 3
    msg = _refused(doc)
    assert "duplicate" in msg and "bell 3" in msg


def test_bells_out_of_order() -> None:
    doc = _doc()
    doc["bells"][2], doc["bells"][3] = doc["bells"][3], doc["bells"][2]
    msg = _refused(doc)
    assert "bells" in msg and "order" in msg


def test_unknown_field() -> None:
    doc = _doc()
    _bell(doc, 7)["clapper"]["bal_kg"] = 50.0
    msg = _refused(doc)
    assert "bell 7" in msg and "clapper.bal_kg" in msg


def test_unknown_field_in_defaults() -> None:
    doc = _doc()
    doc["defaults"]["clapper"]["bal_kg"] = 50.0
    assert "defaults.clapper.bal_kg" in _refused(doc)


def test_bad_note_name() -> None:
    doc = _doc()
    _bell(doc, 9)["note"] = "H3"
    msg = _refused(doc)
    assert "bell 9" in msg and "note" in msg and "H3" in msg


def test_stiffness_the_fixed_step_cannot_integrate() -> None:
    doc = _doc()
    _bell(doc, 55)["contacts"]["bell"]["stiffness"] *= 10  # inside its physical range
    msg = _refused(doc)
    assert "bell 55" in msg and "contacts.bell.stiffness" in msg and "too stiff" in msg


def test_stiffness_just_accepted_is_accepted() -> None:
    # the refusal above is about the magnitude, not about any change at all
    doc = _doc()
    _bell(doc, 55)["contacts"]["bell"]["stiffness"] *= 1.01
    profiles.resolve(doc, source="t")


def test_unknown_spring_kind() -> None:
    doc = _doc()
    _bell(doc, 20)["spring"]["kind"] = "sideways"
    msg = _refused(doc)
    assert "bell 20" in msg and "spring.kind" in msg


@pytest.mark.parametrize("raw", [[], [{"id": "x"}], "canberra", 3, None])
def test_non_object_document(raw: Any) -> None:
    msg = _refused(raw)
    assert "JSON object" in msg


def test_non_object_bell_entry() -> None:
    doc = _doc()
    doc["bells"][5] = "bell six"
    assert "bell 6" in _refused(doc)


def test_unknown_shipped_profile() -> None:
    with pytest.raises(ProfileError) as info:
        profiles.load("no-such-profile")
    msg = str(info.value)
    assert "no-such-profile" in msg and "canberra" in msg and "loughborough" in msg


def test_invalid_json_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text('{"id": "broken", ', encoding="utf-8")
    with pytest.raises(ProfileError) as info:
        profiles.load(str(path))
    assert "broken.json" in str(info.value)


def test_missing_profile_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.json"
    with pytest.raises(ProfileError) as info:
        profiles.load(str(path))
    assert "absent.json" in str(info.value)


_BAD_BALL = st.one_of(
    st.floats(max_value=0.0, allow_nan=False),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0]),
)
_BAD_ROD = st.one_of(
    st.floats(max_value=-1e-300, allow_nan=False, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, -1e-9]),
)


@settings(max_examples=25, deadline=None)
@given(bell=st.integers(1, 55), data=st.data())
def test_bad_masses_are_refused(bell: int, data: st.DataObject) -> None:
    field = data.draw(st.sampled_from(["ball_kg", "rod_kg", "flight_kg"]), label="field")
    value = data.draw(_BAD_BALL if field == "ball_kg" else _BAD_ROD, label="value")
    doc = _doc()
    _bell(doc, bell)["clapper"][field] = value
    msg = _refused(doc)
    assert f"bell {bell}:" in msg and f"clapper.{field}" in msg
