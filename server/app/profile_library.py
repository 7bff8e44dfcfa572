"""Edited instrument profiles in the data directory, beside the shipped ones, with versions.

The shipped profiles (``profiles.shipped()``) are read-only; a curator forks one under a new
name and edits the copy. Layout under ``data_dir``::

    profiles/NAME.json                 the current document of an edited profile
    profiles/versions/NAME/0001.json   its earlier documents, numbered from 1, oldest first
    profiles/deleted/NAME-<UTC time>/  a deleted profile: its versions, its last document last

A name is the schema's id pattern ``^[a-z0-9][a-z0-9_-]*$``, at most 64 characters, and not a
word reserved by the API (``schema``) or by Windows (``con``, ``nul``, ``com1`` ...). It is
checked before any path is built from it, so no name reaches outside ``data_dir/profiles``. Names
are unique across shipped and edited profiles: an edited file that shadows a shipped name is
ignored.

Every change is validated by ``profiles.resolve`` before anything is written: a refused change
leaves every file as it was. A change that is accepted first keeps the current file as the next
version (its modification time kept: a version's ``saved_at`` is when that content was saved),
then replaces the file atomically (``profiles.save``: temporary file, fsync, rename, fsync of the
directory). A change that leaves the stored document as it is writes nothing. Writers in one
process are serialised by a lock per data directory.

Exceptions::

    KeyError
     └── ProfileNotFound       no such profile or version (or a name that cannot be one)
    Exception
     └── LibraryError
          ├── ProfileReadOnly  a shipped profile cannot be changed or deleted
          └── ProfileConflict  a fork onto a name already taken (shipped or edited)
    ValueError
     └── profiles.ProfileError invalid content or new name; the message names the bell and field
"""

from __future__ import annotations

import builtins
import copy
import json
import os
import re
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import profiles
from profiles import Instrument, ProfileError
from profiles.store import merge

NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_-]*$")
MAX_NAME_LENGTH = 64
# "schema" is a route of the API; the others are device names on Windows.
RESERVED_NAMES = frozenset(
    {"schema", "con", "prn", "aux", "nul"}
    | {f"{dev}{k}" for dev in ("com", "lpt") for k in range(10)}
)
_VERSION_FILE = re.compile(r"^(\d{4,})\.json$")

_LOCKS: dict[Path, threading.RLock] = {}
_LOCKS_GUARD = threading.Lock()


class ProfileNotFound(KeyError):
    """No such profile or version. ``str()`` is the message (not ``KeyError``'s quoted key)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "no such profile"


class LibraryError(Exception):
    """A change the library refuses for what the profile is, not for its content."""


class ProfileReadOnly(LibraryError):
    """A shipped profile: fork it to change it."""


class ProfileConflict(LibraryError):
    """A fork onto a name that is taken."""


def valid_name(name: object) -> bool:
    """Whether ``name`` may name a profile (pattern, length, not reserved)."""
    return (
        isinstance(name, str)
        and len(name) <= MAX_NAME_LENGTH
        and NAME_PATTERN.fullmatch(name) is not None
        and name not in RESERVED_NAMES
    )


def _iso(mtime_ns: int) -> str:
    stamp = datetime.fromtimestamp(mtime_ns / 1e9, UTC).isoformat(timespec="milliseconds")
    return stamp.replace("+00:00", "Z")


def _lock_for(root: Path) -> threading.RLock:
    key = root.resolve()
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(key, threading.RLock())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_atomic(target: Path, data: bytes, mode: int, mtime_ns: int | None = None) -> None:
    """Write ``data`` to ``target``: temporary file in the same directory, fsync, rename, fsync
    of the directory."""
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if mtime_ns is not None:
            os.utime(tmp, ns=(mtime_ns, mtime_ns))
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(target.parent)


def _parse(data: bytes, name: str) -> dict[str, Any]:
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ProfileError(f"{name}: the stored file is not valid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise ProfileError(f"{name}: the stored file is not a JSON object")
    return doc


def apply_changes(
    document: dict[str, Any], changes: dict[str, Any], source: str = "profile"
) -> dict[str, Any]:
    """``document`` with ``changes`` merged in (``profiles.store.merge``: nested objects merge,
    anything else replaces, ``null`` removes an optional value). ``bells`` may also be an object
    keyed by bell number, ``{"4": {"spring": {"preload_n": 3.0}}}``, whose entries merge into
    those bells' entries; a list replaces the whole list."""
    bells = changes.get("bells")
    if not isinstance(bells, dict):
        return merge(document, changes)
    out = merge(document, {k: v for k, v in changes.items() if k != "bells"})
    entries = [dict(e) if isinstance(e, dict) else e for e in document.get("bells", [])]
    where = {str(e.get("bell")): i for i, e in enumerate(entries) if isinstance(e, dict)}
    for key, over in bells.items():
        if key not in where:
            raise ProfileError(f"{source}: bells.{key}: there is no bell {key} in this profile")
        if not isinstance(over, dict):
            raise ProfileError(f"{source}: bell {key}: entry: changes to a bell are an object")
        if "bell" in over and str(over["bell"]) != key:
            raise ProfileError(f"{source}: bell {key}: bell: a change cannot renumber a bell")
        entries[where[key]] = merge(entries[where[key]], over)
    out["bells"] = entries
    return out


class ProfileLibrary:
    """The shipped profiles and the edited ones under ``data_dir/profiles``."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.root = self.data_dir / "profiles"
        self._versions = self.root / "versions"
        self._deleted = self.root / "deleted"
        self._shipped = frozenset(profiles.shipped())
        self._lock = _lock_for(self.root)

    # --- reading ----------------------------------------------------------------------------

    def is_shipped(self, name: str) -> bool:
        return name in self._shipped

    def _edited_path(self, name: str) -> Path:
        if not valid_name(name):
            raise ProfileNotFound(f"no profile {name!r}: not a profile name")
        return self.root / f"{name}.json"

    def _file(self, name: str) -> Path:
        """The file holding profile ``name``; ``ProfileNotFound`` if there is none."""
        if name in self._shipped:
            return profiles.path_of(name)
        path = self._edited_path(name)
        if not path.is_file():
            raise ProfileNotFound(f"no profile {name!r}")
        return path

    def _writable(self, name: str) -> Path:
        if name in self._shipped:
            raise ProfileReadOnly(
                f"{name!r} is a shipped profile and cannot be changed: "
                "fork it under a new name and edit the copy"
            )
        return self._file(name)

    def _edited_names(self) -> builtins.list[str]:
        if not self.root.is_dir():
            return []
        return sorted(
            p.stem
            for p in self.root.glob("*.json")
            if valid_name(p.stem) and p.stem not in self._shipped and p.is_file()
        )

    def list(self) -> builtins.list[dict[str, Any]]:
        """Every profile, shipped first: ``id, name, place, bells`` (count), ``shipped``,
        ``versions`` (count) and ``updated_at`` (ISO 8601, UTC); an unreadable edited file is
        listed with an ``error``."""
        out = []
        for name in [*sorted(self._shipped), *self._edited_names()]:
            path = self._file(name)
            entry: dict[str, Any] = {
                "id": name,
                "name": None,
                "place": None,
                "bells": 0,
                "shipped": name in self._shipped,
                "versions": len(self._version_numbers(name)),
                "updated_at": _iso(path.stat().st_mtime_ns),
            }
            try:
                doc = _parse(path.read_bytes(), name)
            except ProfileError as e:
                entry["error"] = str(e)
            else:
                bells = doc.get("bells")
                entry.update(
                    name=doc.get("name"),
                    place=doc.get("place"),
                    bells=len(bells) if isinstance(bells, list) else 0,
                )
            out.append(entry)
        return out

    def get(self, name: str) -> dict[str, Any]:
        """The profile document (parsed JSON, as stored)."""
        return _parse(self._file(name).read_bytes(), name)

    def instrument(self, name: str) -> Instrument:
        """The profile resolved; ``ProfileError`` if its file is not a valid profile."""
        return profiles.resolve(self.get(name), source=name)

    def _version_numbers(self, name: str) -> builtins.list[int]:
        folder = self._versions / name
        if name in self._shipped or not folder.is_dir():
            return []
        found = (_VERSION_FILE.fullmatch(p.name) for p in folder.iterdir())
        return sorted(int(m.group(1)) for m in found if m)

    def versions(self, name: str) -> builtins.list[dict[str, Any]]:
        """The earlier versions of ``name``, oldest first: ``version`` (number), ``saved_at``
        (when that content was saved, ISO 8601 UTC) and ``bytes``. Shipped profiles have none."""
        self._file(name)
        out = []
        for n in self._version_numbers(name):
            st = (self._versions / name / f"{n:04d}.json").stat()
            out.append({"version": n, "saved_at": _iso(st.st_mtime_ns), "bytes": st.st_size})
        return out

    def version(self, name: str, n: int) -> dict[str, Any]:
        """The document of version ``n`` of ``name``."""
        self._file(name)
        if n not in self._version_numbers(name):
            raise ProfileNotFound(f"profile {name!r} has no version {n}")
        return _parse((self._versions / name / f"{n:04d}.json").read_bytes(), name)

    # --- writing ----------------------------------------------------------------------------

    def fork(self, source: str, new_name: str, name: str | None = None) -> dict[str, Any]:
        """Copy profile ``source`` (shipped or edited) as ``new_name``; the document's ``id``
        becomes ``new_name`` and, if given, its ``name`` (the instrument's title) ``name``."""
        if not valid_name(new_name):
            raise ProfileError(
                f"{new_name!r}: as: a profile name is lowercase letters, digits, '-' and '_', "
                f"starting with a letter or digit, at most {MAX_NAME_LENGTH} characters, and "
                f"not one of {', '.join(sorted(RESERVED_NAMES))}"
            )
        doc = copy.deepcopy(self.get(source))
        doc["id"] = new_name
        if name is not None:
            doc["name"] = name
        with self._lock:
            target = self._edited_path(new_name)
            if new_name in self._shipped or target.exists():
                kind = "shipped" if new_name in self._shipped else "edited"
                raise ProfileConflict(f"there is already a {kind} profile {new_name!r}")
            inst = profiles.resolve(doc, source=new_name)
            self.root.mkdir(parents=True, exist_ok=True)
            if (self._versions / new_name).exists():  # left by hand: not this profile's past
                self._retire(new_name)
            profiles.save(inst, target)
        return _parse(profiles.dump_json(inst).encode("utf-8"), new_name)  # JSON types

    def update(self, name: str, document: Any) -> dict[str, Any]:
        """Replace edited profile ``name`` by ``document`` (whose ``id`` must be ``name``),
        keeping the current file as a version; returns the document as stored."""
        self._writable(name)
        inst = profiles.resolve(document, source=name)
        if inst.id != name:
            raise ProfileError(
                f"{name}: id: the document's id {inst.id!r} must be the "
                f"profile's name {name!r} (fork to copy it under another name)"
            )
        text = profiles.dump_json(inst).encode("utf-8")
        with self._lock:
            path = self._file(name)
            try:
                old, st = path.read_bytes(), path.stat()
            except FileNotFoundError:
                raise ProfileNotFound(f"no profile {name!r}") from None
            if old != text:
                kept = self._keep_version(name, old, st.st_mode & 0o777, st.st_mtime_ns)
                try:
                    profiles.save(inst, path)
                except BaseException:  # not saved (a full disk): the current file is the old
                    kept.unlink(missing_ok=True)  # one, so it is not a version as well
                    raise
        return _parse(text, name)  # as stored: JSON types, not tuples

    def patch(self, name: str, changes: Any) -> dict[str, Any]:
        """Merge ``changes`` into edited profile ``name`` (``apply_changes``) and ``update``."""
        self._writable(name)
        if not isinstance(changes, dict):
            raise ProfileError(
                f"{name}: profile: changes are a JSON object, got {type(changes).__name__}"
            )
        with self._lock:  # no other writer between reading and writing
            return self.update(name, apply_changes(self.get(name), changes, source=name))

    def delete(self, name: str) -> dict[str, Any]:
        """Remove edited profile ``name``: its versions and its last document (as the last
        version) move to ``profiles/deleted/NAME-<UTC time>/``. Returns ``id``, ``archived_as``
        (relative to ``data_dir``) and ``versions`` (the count archived)."""
        self._writable(name)
        with self._lock:
            path = self._file(name)
            st = path.stat()
            self._keep_version(name, path.read_bytes(), st.st_mode & 0o777, st.st_mtime_ns)
            path.unlink()
            _fsync_dir(path.parent)
            count = len(self._version_numbers(name))
            archive = self._retire(name)
        return {
            "id": name,
            "archived_as": str(archive.relative_to(self.data_dir)),
            "versions": count,
        }

    def _keep_version(self, name: str, data: bytes, mode: int, mtime_ns: int) -> Path:
        folder = self._versions / name
        folder.mkdir(parents=True, exist_ok=True)
        numbers = self._version_numbers(name)
        n = numbers[-1] + 1 if numbers else 1
        target = folder / f"{n:04d}.json"
        _write_atomic(target, data, mode, mtime_ns)
        return target

    def _retire(self, name: str) -> Path:
        """Move ``versions/NAME`` into ``deleted/``; the new folder."""
        self._deleted.mkdir(parents=True, exist_ok=True)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
        archive = self._deleted / f"{name}-{stamp}"
        k = 1
        while archive.exists():
            k += 1
            archive = self._deleted / f"{name}-{stamp}-{k}"
        source = self._versions / name
        if source.exists():
            os.replace(source, archive)
            _fsync_dir(self._versions)
        else:
            archive.mkdir()
        _fsync_dir(self._deleted)
        return archive
