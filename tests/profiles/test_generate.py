"""Generating an instrument from a bell list, and the clavier it gives."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import profiles
from profiles.generate import spring_by_weight

CSV = """# a tiny instrument: comment lines are skipped
bell,note,weight_kg
1,C4,400
2,D4,100
3,E4,45
4,F4,44.9
"""


def _write(tmp_path: Path, text: str, name: str = "bells.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _generate(path: Path) -> profiles.Instrument:
    return profiles.generate(
        path, id="tiny", name="Tiny Carillon", place="Nowhere", transposition_semitones=0
    )


def test_spring_by_weight_thresholds() -> None:
    assert spring_by_weight(6000.0) == "forward"
    assert spring_by_weight(100.0) == "forward"
    assert spring_by_weight(99.9) == "none"
    assert spring_by_weight(45.0) == "none"
    assert spring_by_weight(44.9) == "return"


def test_generate_from_a_tiny_list(tmp_path: Path) -> None:
    inst = _generate(_write(tmp_path, CSV))
    assert (inst.id, inst.name, inst.place) == ("tiny", "Tiny Carillon", "Nowhere")
    assert [b.bell for b in inst.bells] == [1, 2, 3, 4]
    assert [b.note for b in inst.bells] == ["C4", "D4", "E4", "F4"]
    assert [b.weight_kg for b in inst.bells] == [400.0, 100.0, 45.0, 44.9]
    assert [b.spring.kind for b in inst.bells] == ["forward", "forward", "none", "return"]
    assert all(b.weight_source == "estimate" for b in inst.bells)
    # heavier bells get heavier and longer clappers
    balls = [b.clapper.ball_kg for b in inst.bells]
    assert all(a > b for a, b in zip(balls, balls[1:], strict=False))
    assert profiles.to_params(inst).shape[1] == 4
    assert any("estimate" in n for n in inst.notes)


def test_spring_column_wins_over_weight(tmp_path: Path) -> None:
    text = "bell,note,weight_kg,spring\n1,C4,400,none\n2,D4,20,forward\n"
    inst = _generate(_write(tmp_path, text))
    assert [b.spring.kind for b in inst.bells] == ["none", "forward"]


def test_generated_instrument_survives_save_and_load(tmp_path: Path) -> None:
    inst = _generate(_write(tmp_path, CSV))
    path = profiles.save(inst, tmp_path / "tiny.json")
    assert profiles.dump_json(profiles.load(str(path))) == profiles.dump_json(inst)


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("bell,note,weight_kg\n1,C4,400\n2,D4,heavy\n", 3, ["heavy"]),
        ("# comment\n# another\nbell,note,weight_kg\n1,C4,400\n2,D4,heavy\n", 5, ["heavy"]),
        ("bell,weight_kg\n1,400\n", 2, ["note"]),
        ("bell,note,weight_kg\n1,H3,400\n", 2, ["H3"]),
        ("bell,note,weight_kg\n1,C4,-5\n", 2, ["weight_kg"]),
        ("bell,note,weight_kg\n1,C4,400\n2,D4\n", 3, []),
        ("bell,note,weight_kg\n1,C4,400,7\n", 2, []),
        ("bell,note,weight_kg\none,C4,400\n", 2, ["one"]),
    ],
)
def test_malformed_rows_name_the_line(
    tmp_path: Path, text: str, line: int, words: list[str]
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ValueError) as info:
        profiles.read_bell_list(path)
    msg = str(info.value)
    assert f"line {line}:" in msg, msg
    assert str(path) in msg
    for w in words:
        assert w in msg, msg
    with pytest.raises(ValueError):
        _generate(path)


def test_empty_list_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no bells"):
        profiles.read_bell_list(_write(tmp_path, "# nothing\nbell,note,weight_kg\n"))


def _leaves(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


@pytest.mark.parametrize("source", ["tiny", "canberra", "loughborough"])
def test_bell_entries_are_minimal(tmp_path: Path, source: str) -> None:
    inst = _generate(_write(tmp_path, CSV)) if source == "tiny" else profiles.load(source)
    doc = json.loads(profiles.dump_json(inst))
    defaults = _leaves(doc["defaults"])
    for entry in doc["bells"]:
        assert "baton" not in entry, entry["bell"]  # identical across the instrument
        assert "resting_after_s" not in entry, entry["bell"]
        # friction differs by bell only in its breakaway (the pivots' part grows with the load)
        assert set(entry.get("friction", {})) <= {"breakaway_n"}, entry["bell"]
        repeated = {k for k, v in _leaves(entry).items() if k in defaults and defaults[k] == v}
        assert repeated == set(), f"bell {entry['bell']} repeats defaults: {sorted(repeated)}"
    # and the minimal document still resolves to the same bells
    assert profiles.resolve(doc, source="t").bells == inst.bells


@pytest.fixture(scope="module")
def canberra_keys() -> list[dict[str, Any]]:
    return profiles.keyboard(profiles.load("canberra"))


def test_canberra_keyboard(canberra_keys: list[dict[str, Any]]) -> None:
    first = canberra_keys[0]
    assert (first["bell"], first["note"], first["key"]) == (1, "F#3", "G3")
    assert first["sharp"] is False
    last = canberra_keys[-1]
    assert (last["note"], last["key"]) == ("C#8", "D8")
    assert all(
        k["key_midi"] - 1 == profiles.load("canberra").bells[i].midi
        for i, k in enumerate(canberra_keys[:3])
    )


def test_loughborough_keyboard() -> None:
    keys = profiles.keyboard(profiles.load("loughborough"))
    first = keys[0]
    assert (first["bell"], first["note"], first["key"]) == (1, "G#3", "C4")
    written = [k["key"] for k in keys]
    assert "C#4" not in written and "D#4" not in written
    midis = [k["key_midi"] for k in keys]
    c4 = 60
    expected = [m for m in range(c4, max(midis) + 1) if m not in (61, 63)]
    assert sorted(midis) == expected  # every other key from C4 to the top, exactly once
    assert len(set(midis)) == len(midis) == 47
    assert all(k["sharp"] == ("#" in k["key"]) for k in keys)
