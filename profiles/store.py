"""Reading, resolving, checking and writing profile files.

Exceptions::

    ValueError
     └── ProfileError     a profile that cannot be used; the message names the bell and field
"""

from __future__ import annotations

import json
import os
import tempfile
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from dynamics import stability
from dynamics.model import REALTIME_STEP_S

from .params import SOURCE, params_of
from .schema import (
    SCHEMA_VERSION,
    Acoustics,
    Bell,
    Calibration,
    Keyboard,
    ProfileFile,
)


class ProfileError(ValueError):
    """A profile that cannot be used. The message names the bell (or section) and the field."""


class Instrument(BaseModel):
    """A loaded profile with every bell resolved against the defaults."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str
    name: str
    place: str
    keyboard: Keyboard
    notes: list[str]
    calibration: Calibration
    acoustics: Acoustics
    defaults: dict[str, Any]
    bells: list[Bell]

    def bell_index(self, number: int) -> int:
        """Column of bell ``number`` (1 = bourdon); ``ProfileError`` if it has no such bell."""
        for i, b in enumerate(self.bells):
            if b.bell == number:
                return i
        raise ProfileError(
            f"{self.id}: there is no bell {number} "
            f"(bells {self.bells[0].bell}..{self.bells[-1].bell})"
        )

    def params(self) -> np.ndarray:
        """The dynamics parameter array ``(N_PARAMS, n_bells)``."""
        return params_of(self.bells)


def _where(loc: tuple[int | str, ...], raw: dict[str, Any]) -> str:
    """'bell 4: clapper.ball_kg' for a location inside the bells list, else the dotted path."""
    if len(loc) >= 2 and loc[0] == "bells" and isinstance(loc[1], int):
        entries = raw.get("bells") or []
        entry = entries[loc[1]] if loc[1] < len(entries) else {}
        number = entry.get("bell", f"#{loc[1] + 1}") if isinstance(entry, dict) else loc[1] + 1
        rest = ".".join(str(x) for x in loc[2:]) or "entry"
        return f"bell {number}: {rest}"
    return ".".join(str(x) for x in loc) or "profile"


def _explain(err: ValidationError, raw: dict[str, Any], prefix: str = "") -> ProfileError:
    lines = []
    for e in err.errors():
        where = prefix + _where(tuple(e["loc"]), raw)
        lines.append(f"{where}: {e['msg']}")
    return ProfileError("; ".join(lines))


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of nested dicts: values of ``over`` win."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def _difference(full: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """The leaves of ``full`` that ``base`` does not already give."""
    out: dict[str, Any] = {}
    for k, v in full.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            d = _difference(v, base[k])
            if d:
                out[k] = d
        elif k not in base or base[k] != v:
            out[k] = v
    return out


def resolve(raw: Any, source: str = "profile") -> Instrument:
    """Validate a profile document (parsed JSON) and resolve its bells; ``ProfileError``
    otherwise, naming the bell and field."""
    if not isinstance(raw, dict):
        raise ProfileError(f"{source}: a profile is a JSON object, got {type(raw).__name__}")
    try:
        doc = ProfileFile.model_validate(raw)
    except ValidationError as e:
        raise _explain(e, raw, f"{source}: ") from None
    defaults = doc.defaults_dict()
    bells: list[Bell] = []
    seen: set[int] = set()
    for i, over in enumerate(doc.bell_dicts()):
        number = over.get("bell")
        if number is None:
            raise ProfileError(f"{source}: bell #{i + 1}: bell: the bell number is missing")
        if number in seen:
            raise ProfileError(f"{source}: bell {number}: bell: duplicate bell number")
        seen.add(number)
        try:
            bells.append(Bell.model_validate(merge(defaults, over)))
        except ValidationError as e:
            raise ProfileError(
                "; ".join(
                    f"{source}: bell {number}: {'.'.join(str(x) for x in err['loc'])}: {err['msg']}"
                    for err in e.errors()
                )
            ) from None
    if [b.bell for b in bells] != sorted(b.bell for b in bells):
        raise ProfileError(f"{source}: bells: list the bells in order, bourdon (1) first")
    partials = {p.name for p in doc.acoustics.partials}
    for b in bells:
        unknown = sorted(set(b.sound.t60_s) - partials)
        if unknown:
            raise ProfileError(
                f"{source}: bell {b.bell}: sound.t60_s: no partial named "
                f"{', '.join(unknown)} (partials: {', '.join(sorted(partials))})"
            )
    inst = Instrument(
        id=doc.id,
        name=doc.name,
        place=doc.place,
        keyboard=doc.keyboard,
        notes=doc.notes,
        calibration=doc.calibration,
        acoustics=doc.acoustics,
        defaults=defaults,
        bells=bells,
    )
    _check_integrable(inst, source)
    return inst


def _check_integrable(inst: Instrument, source: str) -> None:
    params = inst.params()
    bad = stability.unstable(params, REALTIME_STEP_S)
    if bad:
        worst = bad[0]
        bell = inst.bells[worst.index]
        field = SOURCE.get(worst.field, worst.field)
        raise ProfileError(
            f"{source}: bell {bell.bell}: {field}: too stiff for the fixed "
            f"{REALTIME_STEP_S * 1e6:.0f} µs step (omega·dt = {worst.omega_dt:.2f} at a "
            f"{stability.MAX_STRIKE_M_S} m/s impact; at most {stability.OMEGA_DT_LIMIT})"
        )


def to_document(inst: Instrument) -> dict[str, Any]:
    """The file form: defaults plus each bell's differences from them."""
    bells = [_difference(b.model_dump(), inst.defaults) for b in inst.bells]
    for b, d in zip(inst.bells, bells, strict=True):
        d["bell"] = b.bell  # identity first and always present
    bells = [{"bell": d.pop("bell"), **d} for d in bells]
    doc = ProfileFile.model_validate(
        {
            "schema_version": SCHEMA_VERSION,
            "id": inst.id,
            "name": inst.name,
            "place": inst.place,
            "keyboard": inst.keyboard.model_dump(),
            "notes": inst.notes,
            "calibration": inst.calibration.model_dump(),
            "acoustics": inst.acoustics.model_dump(),
            "defaults": inst.defaults,
            "bells": bells,
        }
    )
    return doc.model_dump(exclude_none=True)


def dump_json(inst: Instrument) -> str:
    return json.dumps(to_document(inst), indent=1, ensure_ascii=False) + "\n"


def _shipped_dir() -> Path:
    return Path(str(resources.files("profiles")))


def shipped() -> list[str]:
    """Names of the profiles shipped (read-only) with the package."""
    return sorted(p.stem for p in _shipped_dir().glob("*.json") if p.stem != "schema")


def path_of(name_or_path: str) -> Path:
    """A shipped profile's file by name, or the given path if it names a file."""
    p = Path(name_or_path)
    if p.suffix == ".json" or os.sep in name_or_path:
        if not p.is_file():
            raise ProfileError(f"{name_or_path}: no such profile file")
        return p
    candidate = _shipped_dir() / f"{name_or_path}.json"
    if not candidate.is_file():
        raise ProfileError(f"{name_or_path}: no such profile (shipped: {', '.join(shipped())})")
    return candidate


def load(name_or_path: str) -> Instrument:
    """Load and resolve a shipped profile by name (``"canberra"``) or a profile file by path."""
    path = path_of(name_or_path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ProfileError(f"{path.name}: not valid JSON: {e}") from None
    except UnicodeDecodeError as e:
        raise ProfileError(f"{path.name}: not UTF-8 text: {e}") from None
    return resolve(raw, source=path.stem)


def save(inst: Instrument, path: str | os.PathLike[str]) -> Path:
    """Write atomically (temporary file, fsync, rename): a reader sees the old or the new file,
    never half of one."""
    target = Path(path)
    text = dump_json(inst)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent or ".")
    try:
        mode = target.stat().st_mode & 0o777 if target.exists() else 0o666 & ~_umask()
        os.chmod(tmp, mode)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(target.parent or ".", os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return target


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def json_schema() -> dict[str, Any]:
    """The JSON Schema of profile files (``profiles/schema.json`` is this, checked in)."""
    schema = ProfileFile.model_json_schema()
    schema["$id"] = "https://haptic-carillon.invalid/profile.schema.json"
    return schema
