"""Saving a profile: round trip, permissions, atomic replacement."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

import profiles
import profiles.store


@pytest.fixture(scope="module")
def inst() -> profiles.Instrument:
    return profiles.load("loughborough")


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_round_trip(inst: profiles.Instrument, tmp_path: Path) -> None:
    path = profiles.save(inst, tmp_path / "x.json")
    assert path == tmp_path / "x.json"
    again = profiles.load(str(path))
    assert profiles.dump_json(again) == profiles.dump_json(inst)
    assert path.read_text(encoding="utf-8") == profiles.dump_json(inst)


def test_new_file_mode_follows_umask(inst: profiles.Instrument, tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        path = profiles.save(inst, tmp_path / "x.json")
    finally:
        os.umask(old)
    assert _mode(path) == 0o644  # not mkstemp's 0600
    assert _mode(path) != 0o600


def test_new_file_mode_with_current_umask(inst: profiles.Instrument, tmp_path: Path) -> None:
    path = profiles.save(inst, tmp_path / "x.json")
    assert _mode(path) == 0o666 & ~_umask()


def test_saving_over_a_file_keeps_its_mode(inst: profiles.Instrument, tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    path.write_text("old\n", encoding="utf-8")
    path.chmod(0o640)
    profiles.save(inst, path)
    assert _mode(path) == 0o640
    assert path.read_text(encoding="utf-8") == profiles.dump_json(inst)


def test_no_temporary_file_left(inst: profiles.Instrument, tmp_path: Path) -> None:
    profiles.save(inst, tmp_path / "x.json")
    profiles.save(inst, tmp_path / "x.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_failed_dump_leaves_the_old_file(
    inst: profiles.Instrument, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "x.json"
    profiles.save(inst, path)
    before = path.read_bytes()

    def broken(_inst: profiles.Instrument) -> str:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(profiles.store, "dump_json", broken)
    with pytest.raises(RuntimeError):
        profiles.save(inst, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_failed_write_leaves_the_old_file(
    inst: profiles.Instrument, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a failure after the temporary file exists (here: at fsync) must remove it too
    path = tmp_path / "x.json"
    profiles.save(inst, path)
    before = path.read_bytes()

    def broken(_fd: int) -> None:
        raise OSError("no space left")

    monkeypatch.setattr(os, "fsync", broken)  # the os module profiles.store uses
    with pytest.raises(OSError):
        profiles.save(inst, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]
