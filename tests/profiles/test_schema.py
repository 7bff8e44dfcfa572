"""The checked-in JSON Schema is what its generator gives, and it describes the shipped files."""

from __future__ import annotations

import importlib
import importlib.util
import json
from pathlib import Path

import profiles

PROFILES_DIR = Path(profiles.__file__).parent
HAVE_JSONSCHEMA = importlib.util.find_spec("jsonschema") is not None


def test_checked_in_schema_equals_generator() -> None:
    on_disk = json.loads((PROFILES_DIR / "schema.json").read_text(encoding="utf-8"))
    assert on_disk == profiles.json_schema(), (
        "profiles/schema.json is stale: regenerate it from profiles.json_schema()"
    )


def test_schema_is_well_formed() -> None:
    schema = profiles.json_schema()
    assert isinstance(schema.get("$defs"), dict) and schema["$defs"]
    props = schema.get("properties")
    assert isinstance(props, dict)
    for name in (
        "schema_version",
        "id",
        "keyboard",
        "calibration",
        "acoustics",
        "defaults",
        "bells",
    ):
        assert name in props, name
    assert set(schema.get("required", [])) >= {"id", "name", "bells", "defaults"}
    if HAVE_JSONSCHEMA:  # pragma: no cover - depends on the environment
        jsonschema = importlib.import_module("jsonschema")
        jsonschema.Draft202012Validator.check_schema(schema)


def test_shipped_document_validates_against_schema() -> None:
    doc = json.loads((PROFILES_DIR / "canberra.json").read_text(encoding="utf-8"))
    schema = profiles.json_schema()
    if HAVE_JSONSCHEMA:  # pragma: no cover - depends on the environment
        jsonschema = importlib.import_module("jsonschema")
        jsonschema.Draft202012Validator(schema).validate(doc)
    else:
        # without a validator: every top-level key of the document is one the schema declares,
        # and the schema's required keys are all present
        assert set(doc) <= set(schema["properties"])
        assert set(schema.get("required", [])) <= set(doc)


def test_a_profile_saved_with_the_old_doublet_split_still_loads() -> None:
    """Profiles saved before doublets were drawn per bell carry ``split`` on their partials:
    they load, the old field dropped (docs/sound.md, voices version 2)."""
    doc = json.loads(profiles.dump_json(profiles.load("canberra")))
    for partial in doc["acoustics"]["partials"]:
        partial.pop("beat_hz", None)
        partial.pop("doublet_db", None)
        partial["split"] = 0.0015
    inst = profiles.resolve(doc)
    assert all(p.beat_hz is None for p in inst.acoustics.partials)
