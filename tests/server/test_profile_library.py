"""The profile library: shipped profiles read-only, edited ones forked, changed with versions kept,
deleted into an archive; every refusal leaves the data directory byte-for-byte as it was."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import pytest

import profiles
from profiles import ProfileError
from server.app.profile_library import (
    ProfileConflict,
    ProfileLibrary,
    ProfileNotFound,
    ProfileReadOnly,
    apply_changes,
    valid_name,
)


def tree(root: Path) -> dict[str, str]:
    """Every file and folder under ``root`` with a hash of its bytes."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


@pytest.fixture
def library(tmp_path: Path) -> ProfileLibrary:
    return ProfileLibrary(tmp_path / "data")


@pytest.fixture
def mine(library: ProfileLibrary) -> ProfileLibrary:
    """A library holding ``mine``, forked from the shipped Loughborough."""
    library.fork("loughborough", "mine")
    return library


def _with_preload(doc: dict[str, Any], bell: int, preload_n: float) -> dict[str, Any]:
    return apply_changes(doc, {"bells": {str(bell): {"spring": {"preload_n": preload_n}}}})


def _bell(inst: profiles.Instrument, number: int) -> profiles.Bell:
    return inst.bells[inst.bell_index(number)]


# --- reading ----------------------------------------------------------------------------------


def test_list_holds_the_shipped_profiles(library: ProfileLibrary) -> None:
    entries = {e["id"]: e for e in library.list()}
    assert set(entries) == set(profiles.shipped())
    canberra = entries["canberra"]
    assert canberra["shipped"] is True and canberra["versions"] == 0
    assert canberra["bells"] == 55 and canberra["name"] == "National Carillon, Canberra"
    assert canberra["updated_at"].endswith("Z")
    assert not (library.data_dir).exists()  # reading creates nothing


def test_get_shipped_is_the_file(library: ProfileLibrary) -> None:
    path = profiles.path_of("canberra")
    assert library.get("canberra") == json.loads(path.read_text(encoding="utf-8"))
    assert library.instrument("canberra") == profiles.load("canberra")
    assert library.versions("canberra") == []


@pytest.mark.parametrize("name", ["nothing", "Canberra", "../canberra", "a/b", "CON", "", "x" * 65])
def test_unknown_names_are_not_found(library: ProfileLibrary, name: str) -> None:
    for call in (library.get, library.versions, library.delete, library.instrument):
        with pytest.raises(ProfileNotFound):
            call(name)
    with pytest.raises(ProfileNotFound):
        library.version(name, 1)
    with pytest.raises(ProfileNotFound):
        library.update(name, {})


def test_not_found_reads_as_its_message() -> None:
    assert str(ProfileNotFound("no profile 'x'")) == "no profile 'x'"


@pytest.mark.parametrize("name", ["canberra", "a", "a-b_c", "0x", "x" * 64])
def test_valid_names(name: str) -> None:
    assert valid_name(name)


@pytest.mark.parametrize(
    "name",
    [
        "",
        "A",
        "a/b",
        "../x",
        ".x",
        "-x",
        "a.b",
        "a b",
        "con",
        "nul",
        "com1",
        "lpt9",
        "schema",
        "x" * 65,
        "é",
    ],
)
def test_invalid_names(name: str) -> None:
    assert not valid_name(name)


# --- fork -------------------------------------------------------------------------------------


def test_fork_copies_under_the_new_id(library: ProfileLibrary) -> None:
    doc = library.fork("canberra", "practice", name="Practice carillon")
    assert doc["id"] == "practice" and doc["name"] == "Practice carillon"
    path = library.root / "practice.json"
    assert json.loads(path.read_text(encoding="utf-8")) == doc
    source = library.get("canberra")
    assert {k: v for k, v in doc.items() if k not in ("id", "name")} == {
        k: v for k, v in source.items() if k not in ("id", "name")
    }
    entry = {e["id"]: e for e in library.list()}["practice"]
    assert entry["shipped"] is False and entry["versions"] == 0 and entry["bells"] == 55
    assert library.instrument("practice").id == "practice"


def test_fork_of_an_edited_profile(mine: ProfileLibrary) -> None:
    mine.update("mine", _with_preload(mine.get("mine"), 5, 7.0))
    mine.fork("mine", "copy")
    assert _bell(mine.instrument("copy"), 5).spring.preload_n == 7.0
    assert mine.versions("copy") == []


@pytest.mark.parametrize("target", ["canberra", "mine"])
def test_fork_onto_a_taken_name_is_a_conflict(mine: ProfileLibrary, target: str) -> None:
    before = tree(mine.data_dir)
    with pytest.raises(ProfileConflict, match=target):
        mine.fork("loughborough", target)
    assert tree(mine.data_dir) == before


@pytest.mark.parametrize("new_name", ["../escape", "a/b", "Upper", "con", "schema", "x" * 65])
def test_fork_refuses_a_bad_name(library: ProfileLibrary, tmp_path: Path, new_name: str) -> None:
    before = tree(tmp_path)
    with pytest.raises(ProfileError, match="as: a profile name"):
        library.fork("canberra", new_name)
    assert tree(tmp_path) == before


def test_fork_of_nothing_is_not_found(library: ProfileLibrary) -> None:
    with pytest.raises(ProfileNotFound):
        library.fork("nothing", "new")
    assert not library.data_dir.exists()


# --- update and patch -------------------------------------------------------------------------


def test_update_keeps_each_earlier_version(mine: ProfileLibrary) -> None:
    first = mine.get("mine")
    path = mine.root / "mine.json"
    second = mine.update("mine", _with_preload(first, 5, 6.0))
    assert json.loads(path.read_text(encoding="utf-8")) == second
    assert _bell(mine.instrument("mine"), 5).spring.preload_n == 6.0
    third = mine.update("mine", _with_preload(second, 5, 8.0))
    assert [v["version"] for v in mine.versions("mine")] == [1, 2]
    assert mine.version("mine", 1) == first and mine.version("mine", 2) == second
    assert mine.get("mine") == third
    assert sorted(p.name for p in (mine.root / "versions" / "mine").iterdir()) == [
        "0001.json",
        "0002.json",
    ]
    assert {e["id"]: e for e in mine.list()}["mine"]["versions"] == 2
    assert not [p for p in mine.data_dir.rglob(".*")]  # no temporary files left behind


def test_update_that_changes_nothing_writes_nothing(mine: ProfileLibrary) -> None:
    before = tree(mine.data_dir)
    mine.update("mine", mine.get("mine"))
    assert tree(mine.data_dir) == before and mine.versions("mine") == []


def test_update_refuses_invalid_content(mine: ProfileLibrary) -> None:
    before = tree(mine.data_dir)
    with pytest.raises(ProfileError, match=r"bell 5: spring\.preload_n"):
        mine.update("mine", _with_preload(mine.get("mine"), 5, -1.0))
    with pytest.raises(ProfileError, match="profile is a JSON object"):
        mine.update("mine", [])
    assert tree(mine.data_dir) == before


def test_update_refuses_another_id(mine: ProfileLibrary) -> None:
    before = tree(mine.data_dir)
    with pytest.raises(ProfileError, match="id: the document's id 'other'"):
        mine.update("mine", {**mine.get("mine"), "id": "other"})
    assert tree(mine.data_dir) == before


def test_shipped_profiles_are_read_only(library: ProfileLibrary) -> None:
    doc = library.get("canberra")
    with pytest.raises(ProfileReadOnly, match="fork"):
        library.update("canberra", doc)
    with pytest.raises(ProfileReadOnly):
        library.patch("canberra", {"name": "x"})
    with pytest.raises(ProfileReadOnly):
        library.delete("canberra")
    assert not library.data_dir.exists()


def test_patch_merges_into_one_bell(mine: ProfileLibrary) -> None:
    before = mine.instrument("mine")
    mine.patch("mine", {"name": "Mine", "bells": {"5": {"spring": {"preload_n": 4.5}}}})
    after = mine.instrument("mine")
    assert after.name == "Mine" and _bell(after, 5).spring.preload_n == 4.5
    assert _bell(after, 5).spring.kind == _bell(before, 5).spring.kind
    assert [b for b in after.bells if b.bell != 5] == [b for b in before.bells if b.bell != 5]
    assert len(mine.versions("mine")) == 1


def test_patch_null_drops_an_override(mine: ProfileLibrary) -> None:
    mine.patch("mine", {"bells": {"5": {"friction": {"breakaway_n": 0.9}}}})
    mine.patch("mine", {"bells": {"5": {"friction": {"breakaway_n": None}}}})
    default = mine.instrument("mine").defaults["friction"]["breakaway_n"]
    assert _bell(mine.instrument("mine"), 5).friction.breakaway_n == default


def test_patch_with_a_list_replaces_the_bells(mine: ProfileLibrary) -> None:
    bells = mine.get("mine")["bells"][:3]
    mine.patch("mine", {"bells": bells})
    assert [b.bell for b in mine.instrument("mine").bells] == [1, 2, 3]


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"bells": {"99": {"spring": {"preload_n": 1.0}}}}, "no bell 99"),
        ({"bells": {"5": {"bell": 6}}}, "cannot renumber"),
        ({"bells": {"5": 3}}, "bell 5: entry"),
        ({"keyboard": {"transposition_semitones": 99}}, "keyboard.transposition_semitones"),
        ({"id": "other"}, "id"),
        ({"name": None}, "name"),
    ],
)
def test_patch_refusals_write_nothing(
    mine: ProfileLibrary, changes: dict[str, Any], match: str
) -> None:
    before = tree(mine.data_dir)
    with pytest.raises(ProfileError, match=match):
        mine.patch("mine", changes)
    assert tree(mine.data_dir) == before


def test_patch_takes_an_object(mine: ProfileLibrary) -> None:
    with pytest.raises(ProfileError, match="changes are a JSON object"):
        mine.patch("mine", [1])


# --- delete -----------------------------------------------------------------------------------


def test_delete_archives_the_history(mine: ProfileLibrary) -> None:
    first = mine.get("mine")
    last = mine.update("mine", _with_preload(first, 5, 6.0))
    info = mine.delete("mine")
    assert info["id"] == "mine" and info["versions"] == 2
    archive = mine.data_dir / info["archived_as"]
    assert archive.parent == mine.root / "deleted"
    assert json.loads((archive / "0001.json").read_text(encoding="utf-8")) == first
    assert json.loads((archive / "0002.json").read_text(encoding="utf-8")) == last
    assert not (mine.root / "mine.json").exists()
    assert not (mine.root / "versions" / "mine").exists()
    with pytest.raises(ProfileNotFound):
        mine.get("mine")
    mine.fork("canberra", "mine")  # the name is free again, with no history
    assert mine.versions("mine") == []


# --- files on disk ----------------------------------------------------------------------------


def test_an_edited_file_cannot_shadow_a_shipped_one(library: ProfileLibrary) -> None:
    library.root.mkdir(parents=True)
    (library.root / "canberra.json").write_text("{}", encoding="utf-8")
    assert [e["id"] for e in library.list()].count("canberra") == 1
    assert library.get("canberra")["name"] == "National Carillon, Canberra"


def test_an_unreadable_file_is_listed_with_its_error(library: ProfileLibrary) -> None:
    library.root.mkdir(parents=True)
    (library.root / "broken.json").write_text("{not json", encoding="utf-8")
    (library.root / "Not-A-Name.json").write_text("{}", encoding="utf-8")
    entries = {e["id"]: e for e in library.list()}
    assert "Not-A-Name" not in entries
    assert "not valid JSON" in entries["broken"]["error"]
    with pytest.raises(ProfileError, match="broken: the stored file is not valid JSON"):
        library.get("broken")


def test_a_failed_write_leaves_the_profile(
    mine: ProfileLibrary, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = mine.root / "mine.json"
    old = path.read_bytes()

    def broken_save(inst: profiles.Instrument, target: Path) -> Path:
        raise OSError("disk full")

    monkeypatch.setattr(profiles, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        mine.update("mine", _with_preload(mine.get("mine"), 5, 6.0))
    assert path.read_bytes() == old
