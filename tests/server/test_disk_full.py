"""The disk fills while a curator saves a profile: a clear error (507), the old version intact to
the byte, the server playing on, and the save going through once there is room again.

A small tmpfs filled to the last byte (ENOSPC, the real thing; needs root to mount), and the server
under RLIMIT_FSIZE so that writing the profile fails with EFBIG (any user)."""

from __future__ import annotations

import contextlib
import copy
import errno
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from server.tools.serve_process import ServeProcess

from .serving import SECRET, peer, play

AS_ROOT = os.geteuid() == 0


@contextlib.contextmanager
def small_disk(where: Path) -> Iterator[Path]:
    where.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(where)], check=True)
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(disk: Path) -> Path:
    """Write a file until the disk refuses another byte; the file."""
    filler = disk / "filler"
    with filler.open("wb", buffering=0) as f:  # unbuffered: nothing left to fail at close
        block = b"\0" * 65536
        try:
            for _ in range(10_000):  # 640 MiB at most: bounded, the tmpfs is 8 MiB
                f.write(block)
        except OSError as e:
            assert e.errno == errno.ENOSPC
            while True:  # the last few bytes too
                try:
                    f.write(b"\0")
                except OSError:
                    break
    return filler


@pytest.fixture(params=["tmpfs", "file-size-limit"] if AS_ROOT else ["file-size-limit"])
def disk_server(
    request: pytest.FixtureRequest, tmp_path: Path
) -> Iterator[tuple[ServeProcess, Path, bool]]:
    full_disk = request.param == "tmpfs"
    with contextlib.ExitStack() as stack:
        if full_disk:
            data = stack.enter_context(small_disk(tmp_path / "disk"))
            s = ServeProcess(data, "--no-viser", "--no-realtime", secret=SECRET)
        else:  # files up to 120 kB: the profiles fit, one with 160 kB more of notes does not
            data = tmp_path / "data"
            s = ServeProcess(
                data, "--no-viser", "--no-realtime", secret=SECRET, file_size_limit=120_000
            )
        stack.callback(s.stop)
        yield s, data, full_disk


def test_a_full_disk_refuses_the_save_clearly_and_keeps_the_old_version(
    disk_server: tuple[ServeProcess, Path, bool],
) -> None:
    s, data, full_disk = disk_server
    with httpx.Client(
        base_url=s.base_url,
        timeout=30.0,
        headers={"Authorization": f"Bearer {s.token('editor')}", "Origin": s.origin},
    ) as api:
        check(s, data, full_disk, api)


def check(s: ServeProcess, data: Path, full_disk: bool, api: httpx.Client) -> None:
    r = api.post("/api/profiles/canberra/fork", json={"as": "tower"})
    assert r.status_code == 201, r.text
    edited = copy.deepcopy(r.json())
    stored = data / "profiles" / "tower.json"
    before = stored.read_bytes()
    filler = fill(data) if full_disk else None
    # a bigger file than the disk has room for (or than the server may write)
    notes = list(edited["notes"])  # (each note at most 2,000 characters, 100 notes)
    edited["notes"] = [*notes, *["re-hung in 2026 " * 124] * 80]
    r = api.put("/api/profiles/tower", json=edited)
    assert r.status_code == 507, r.text
    assert "disk is full" in r.json()["detail"] and "as it was" in r.json()["detail"]
    assert stored.read_bytes() == before  # the old version, to the byte
    assert api.get("/api/profiles/tower/versions").json() == []  # and not kept twice
    assert api.get("/api/profiles/tower").json()["notes"] == notes
    leftovers = [p.name for p in (data / "profiles").rglob(".*") if p.is_file()]
    assert leftovers == []  # no temporary file left behind

    # the server and the engine play on
    performer, listener = peer(s, "performer"), peer(s, "listener")
    try:
        listener.wait_for("welcome")
        play(performer, 20)
        assert listener.wait_for("strike", lambda m: m["bell"] == 20)
    finally:
        performer.close()
        listener.close()

    # room again (or a save that fits): it goes through, the old one kept as a version
    if filler is not None:
        filler.unlink()
    else:
        edited["notes"] = [*notes, "re-hung in 2026"]
    r = api.put("/api/profiles/tower", json=edited)
    assert r.status_code == 200, r.text
    assert stored.read_bytes() != before
    assert [v["version"] for v in api.get("/api/profiles/tower/versions").json()] == [1]
