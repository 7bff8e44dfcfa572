"""The REST API of instrument profiles, the profile editor's live simulations, and applying a
profile to a running room (docs/api.md, section Profiles).

``router`` holds every route (include it in the app as it is): the profile routes under
``/api/profiles`` and ``POST /api/rooms/{room}/profile``. Reads are open to every role, writes
and simulations to editors (a simulation costs CPU: listeners are many). Every error is
``{"detail": "..."}``; a refused profile (422) adds ``"errors": [{"loc": [...], "msg": "..."}]``,
each message naming the bell and field. Storage is ``profile_library``; the simulations are
``run_simulation``; the numbers come from ``dynamics.analysis`` in SI units, in the shapes
``carillon simulate ... --json`` prints.
"""

from __future__ import annotations

import errno
import json
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

import profiles
from dynamics import analysis as A
from profiles import Instrument, ProfileError
from profiles.figures import DEFAULT_PRESS_S, N_STRIKE_FORCES, STRIKE_FORCE_SPAN, static_row
from profiles.store import merge
from server.app.auth import Principal, require
from server.app.profile_library import (
    ProfileConflict,
    ProfileLibrary,
    ProfileNotFound,
    ProfileReadOnly,
)
from server.app.settings import Settings, get_settings
from server.link.protocol import jsonable

MAX_BODY_BYTES = 512 * 1024
MAX_BODY_DEPTH = 32  # a profile nests about six deep

router = APIRouter()
profiles_router = APIRouter(prefix="/api/profiles", tags=["profiles"])


class BadRequest(ValueError):
    """A request body that is not what the route takes: ``errors`` are ``(loc, msg)`` pairs,
    ``loc`` inside the body."""

    def __init__(
        self,
        msg: str,
        loc: tuple[str | int, ...] = (),
        errors: list[tuple[tuple[str | int, ...], str]] | None = None,
    ) -> None:
        super().__init__(msg)
        self.errors = errors if errors is not None else [(loc, msg)]


def get_library(
    request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> ProfileLibrary:
    """The dependency: the app's ``ProfileLibrary`` (``app.state.library``) on
    ``settings.data_dir``, made there if the app has none."""
    library = getattr(request.app.state, "library", None)
    if not isinstance(library, ProfileLibrary) or library.data_dir != Path(settings.data_dir):
        library = ProfileLibrary(settings.data_dir)
        request.app.state.library = library
    return library


async def body_bytes(request: Request) -> bytes:
    """The request body, refused with 413 past ``MAX_BODY_BYTES`` by its Content-Length or by
    what actually arrives (a chunked body has no Content-Length). A client that disconnects
    before its body has arrived is not an error of the server's: the route never runs (nothing
    is written) and the 400 goes nowhere, quietly."""
    return await bounded_body(request, MAX_BODY_BYTES)


async def bounded_body(request: Request, limit: int) -> bytes:
    """``body_bytes`` with a limit of ``limit`` bytes (a MIDI file's route takes more)."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not _digits(declared):
            raise HTTPException(400, "Content-Length is not a number")
        if int(declared) > limit:
            raise HTTPException(413, f"the body is over {limit} bytes")
    chunks, size = [], 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise HTTPException(413, f"the body is over {limit} bytes")
            chunks.append(chunk)
    except ClientDisconnect:
        said = f" of the {declared} its Content-Length said" if declared is not None else ""
        raise HTTPException(
            400, f"the client disconnected after {size} bytes{said}; nothing was done"
        ) from None
    return b"".join(chunks)


Reader = Annotated[Principal, require()]  # any role
Editor = Annotated[Principal, require("editor")]
Library = Annotated[ProfileLibrary, Depends(get_library)]
Body = Annotated[bytes, Depends(body_bytes)]


def _no_constant(word: str) -> Any:
    raise BadRequest(f"the body is not valid JSON: {word} is not a JSON number")


def _depth(value: Any) -> int:
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            stack.extend(
                (v, depth + 1) for v in (item.values() if isinstance(item, dict) else item)
            )
    return deepest


def parse_json(body: bytes) -> Any:
    """The body as JSON (no NaN or Infinity, at most ``MAX_BODY_DEPTH`` deep); ``BadRequest``
    otherwise."""
    try:
        value = json.loads(body.decode("utf-8"), parse_constant=_no_constant)
    except BadRequest:
        raise
    except UnicodeDecodeError:
        raise BadRequest("the body is not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise BadRequest(f"the body is not valid JSON: {e}") from None
    except RecursionError:
        raise BadRequest("the body is nested too deeply") from None
    except ValueError as e:  # e.g. an integer past Python's digit limit
        raise BadRequest(f"the body is not usable JSON: {e}") from None
    if _depth(value) > MAX_BODY_DEPTH:
        raise BadRequest(f"the body is nested more than {MAX_BODY_DEPTH} deep")
    return value


def _object(body: bytes) -> dict[str, Any]:
    value = parse_json(body)
    if not isinstance(value, dict):
        raise BadRequest(f"the body is a JSON object, got {type(value).__name__}")
    return value


_PART = re.compile(r"^(?:[a-z0-9][a-z0-9_-]*: )?(?P<rest>.*)$", re.DOTALL)
_BELL = re.compile(r"^bell (?P<bell>[^:]+): (?P<field>[^:\s]+): ")
_FIELD = re.compile(r"^(?P<field>[^:\s]+): ")


def _loc(path: str) -> list[str | int]:
    return [int(p) if _digits(p) else p for p in path.split(".")]


def _digits(text: str) -> bool:
    """ASCII digits only: ``str.isdigit`` also takes "²", which ``int`` refuses."""
    return text.isascii() and text.isdigit()


def profile_errors(message: str) -> list[dict[str, Any]]:
    """``ProfileError``'s message as a list of ``{"loc", "msg"}``: ``loc`` is
    ``["bell", 4, "spring", "preload_n"]`` for a bell's field (4 is the bell number, not a list
    index) or the dotted path (``["acoustics", "partials", 0, "ratio"]``); ``msg`` is the part
    of the message that names the bell and field."""
    errors: list[dict[str, Any]] = []
    for part in message.split("; "):
        if errors and not (
            _BELL.match(part) or _FIELD.match(part) or _PART.match(part) and ": " in part
        ):
            errors[-1]["msg"] += f"; {part}"  # a "; " inside one error's own text
            continue
        match = _PART.fullmatch(part)
        rest = match.group("rest") if match and ": " in match.group("rest") else part
        bell, field = _BELL.match(rest), _FIELD.match(rest)
        loc: list[str | int] = []
        if bell:
            number = bell.group("bell")
            loc = ["bell", int(number) if _digits(number) else number, *_loc(bell.group("field"))]
        elif field:
            loc = _loc(field.group("field"))
        errors.append({"loc": loc, "msg": rest})
    return errors


def _error(status: int, detail: str, errors: list[dict[str, Any]] | None = None) -> Response:
    content: dict[str, Any] = {"detail": detail}
    if errors is not None:
        content["errors"] = errors
    return JSONResponse(content, status_code=status)


def failure(exc: Exception) -> Response | None:
    """The response for a refusal, or None for an exception that is not one."""
    if isinstance(exc, ProfileNotFound):
        return _error(404, str(exc))
    if isinstance(exc, ProfileReadOnly):
        return _error(403, str(exc))
    if isinstance(exc, ProfileConflict):
        return _error(409, str(exc))
    if isinstance(exc, BadRequest):
        return _error(
            422, str(exc), [{"loc": ["body", *loc], "msg": msg} for loc, msg in exc.errors]
        )
    if isinstance(exc, ProfileError):
        return _error(422, str(exc), profile_errors(str(exc)))
    return None


DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _respond(action: Callable[[], Any], status: int = 200) -> Response:
    try:
        value = action()
    except (KeyError, ValueError, ProfileReadOnly, ProfileConflict) as e:
        response = failure(e)
        if response is None:
            raise
        return response
    except OSError as e:  # the write failed; the library left the old files as they were
        if e.errno in DISK_FULL:
            return _error(
                507,
                f"not saved: the data directory's disk is full ({e.strerror}); "
                "the profile is as it was",
            )
        return _error(
            503,
            f"not saved: the data directory could not be written "
            f"({e.strerror or e}); the profile is as it was",
        )
    return JSONResponse(jsonable(value), status_code=status)


# --- reading ----------------------------------------------------------------------------------


@profiles_router.get("")
def list_profiles(who: Reader, library: Library) -> Response:
    return _respond(library.list)


@cache
def _schema() -> dict[str, Any]:
    return profiles.json_schema()


@profiles_router.get("/schema")
def profile_schema(who: Reader) -> Response:
    return JSONResponse(_schema())


@profiles_router.get("/{name}")
def get_profile(name: str, who: Reader, library: Library) -> Response:
    return _respond(lambda: library.get(name))


@profiles_router.get("/{name}/versions")
def list_versions(name: str, who: Reader, library: Library) -> Response:
    return _respond(lambda: library.versions(name))


def _version_number(text: str, name: str) -> int:
    if not _digits(text) or len(text) > 9:
        raise ProfileNotFound(f"profile {name!r} has no version {text!r}")
    return int(text)


@profiles_router.get("/{name}/versions/{n}")
def get_version(name: str, n: str, who: Reader, library: Library) -> Response:
    return _respond(lambda: library.version(name, _version_number(n, name)))


# --- writing ----------------------------------------------------------------------------------


def _fork(library: ProfileLibrary, name: str, body: bytes) -> dict[str, Any]:
    request = _object(body)
    unknown = sorted(set(request) - {"as", "name"})
    if unknown:
        raise BadRequest(
            f"unknown field {unknown[0]!r} (a fork takes 'as' and 'name')", (unknown[0],)
        )
    new_name, title = request.get("as"), request.get("name")
    if not isinstance(new_name, str):
        raise BadRequest("'as' is the new profile's name, a string", ("as",))
    if title is not None and not isinstance(title, str):
        raise BadRequest("'name' is the new instrument's title, a string", ("name",))
    return library.fork(name, new_name, title)


@profiles_router.post("/{name}/fork")
def fork_profile(name: str, who: Editor, body: Body, library: Library) -> Response:
    return _respond(lambda: _fork(library, name, body), status=201)


@profiles_router.put("/{name}")
def put_profile(name: str, who: Editor, body: Body, library: Library) -> Response:
    return _respond(lambda: library.update(name, _object(body)))


@profiles_router.patch("/{name}")
def patch_profile(name: str, who: Editor, body: Body, library: Library) -> Response:
    return _respond(lambda: library.patch(name, _object(body)))


@profiles_router.delete("/{name}")
def delete_profile(name: str, who: Editor, library: Library) -> Response:
    return _respond(lambda: library.delete(name))


# --- simulation -------------------------------------------------------------------------------

MAX_POINTS = 400  # per curve: enough to draw, small enough to redraw while a slider moves
_PeakForce = Annotated[float, Field(gt=0.0, le=5e3, allow_inf_nan=False)]
_PressTime = Annotated[float, Field(gt=0.0, le=2.0, allow_inf_nan=False)]


class _Options(BaseModel):
    """A simulation request: which bell, the proposed changes (a partial bell entry, as in the
    profile's ``bells``), and whether to run the stored bell as well."""

    model_config = ConfigDict(extra="forbid", strict=True)

    bell: int = Field(ge=1)
    changes: dict[str, Any] = Field(default_factory=dict)
    compare: bool = False


class _Static(_Options):
    n_points: int = Field(41, ge=2, le=MAX_POINTS, description="points of the force curve")


class _Sweep(_Options):
    speed_m_s: float = Field(
        0.05, ge=0.005, le=2.0, allow_inf_nan=False, description="tip speed, m/s"
    )
    n_points: int = Field(60, ge=2, le=MAX_POINTS, description="samples each way")


class _Free(_Options):
    duration_s: float = Field(8.0, gt=0.0, le=30.0, allow_inf_nan=False)
    n_points: int = Field(MAX_POINTS, ge=2, le=MAX_POINTS, description="samples returned")


class _Strike(_Options):
    forces_n: list[_PeakForce] | None = Field(None, min_length=1, max_length=16)
    press_s: list[_PressTime] | None = Field(None, min_length=1, max_length=8)


_KINDS: dict[str, type[_Options]] = {
    "static": _Static,
    "sweep": _Sweep,
    "free": _Free,
    "strike": _Strike,
}


def _one_bell(
    document: dict[str, Any], name: str, number: int, changes: dict[str, Any]
) -> Instrument:
    """Profile ``document`` reduced to bell ``number`` with ``changes`` merged into its entry:
    resolved and checked as a whole profile is, in a fraction of the time."""
    entries = document.get("bells")
    entry = (
        next((e for e in entries if isinstance(e, dict) and e.get("bell") == number), None)
        if isinstance(entries, list)
        else None
    )
    if entry is None:
        raise BadRequest(f"profile {name!r} has no bell {number}", ("bell",))
    if "bell" in changes and changes["bell"] != number:
        raise BadRequest("the changes cannot renumber the bell", ("changes", "bell"))
    return profiles.resolve({**document, "bells": [merge(entry, changes)]}, source=name)


def _thin(n: int, limit: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, limit)).round().astype(int))


def _envelope(t: np.ndarray, y: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``limit`` samples of ``y(t)`` that keep its shape: each of ``limit // 2``
    stretches gives its lowest and highest sample, in time order (a decimated oscillation would
    lose its peaks)."""
    if t.size <= limit:
        return t, y
    edges = np.linspace(0, t.size, max(limit // 2, 1) + 1).astype(int)
    keep: list[int] = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        lo, hi = a + int(np.argmin(y[a:b])), a + int(np.argmax(y[a:b]))
        keep.extend(sorted({lo, hi}))
    return t[keep], y[keep]


def _simulate(
    kind: str,
    options: _Options,
    instrument: Instrument,
    name: str,
    forces_n: np.ndarray | None = None,
) -> dict[str, Any]:
    """The CLI's ``--json`` shape of ``kind`` for the one bell of ``instrument`` (column 0)."""
    params = instrument.params()
    if isinstance(options, _Static):
        curve = A.static_curve(params, 0, n_points=options.n_points)
        return {
            "profile": name,
            "bells": [static_row(params, instrument, 0)],
            "curve": {"tip_m": curve.tip_m, "down_n": curve.down_n, "up_n": curve.up_n},
        }
    if isinstance(options, _Sweep):
        sweep = A.sweep(params, 0, options.speed_m_s, n_points=options.n_points)
        down, up = _thin(sweep.down_tip_m.size, MAX_POINTS), _thin(sweep.up_tip_m.size, MAX_POINTS)
        return {
            "down": {"tip_m": sweep.down_tip_m[down], "force_n": sweep.down_force_n[down]},
            "up": {"tip_m": sweep.up_tip_m[up], "force_n": sweep.up_force_n[up]},
        }
    if isinstance(options, _Free):
        motion = A.free_motion(params, 0, duration_s=options.duration_s)
        t, tip = _envelope(motion.t_s, motion.tip_m, options.n_points)
        return {"t_s": t, "tip_m": tip, "settle_s": motion.settle_s}
    assert isinstance(options, _Strike) and forces_n is not None
    press = np.asarray(options.press_s if options.press_s is not None else DEFAULT_PRESS_S)
    response = A.strike_response(params, 0, forces_n, press)
    points = [
        {"peak_force_n": f, "press_s": p, "impact_velocity_m_s": v}
        for f, p, v in zip(
            response.peak_force_n.tolist(),
            response.press_s.tolist(),
            response.impact_velocity_m_s.tolist(),
            strict=True,
        )
    ]
    return {"threshold_force_n": response.threshold_force_n, "points": points}


_RESULTS: OrderedDict[tuple[Any, ...], dict[str, Any]] = OrderedDict()
_RESULTS_SIZE = 64
_RESULTS_LOCK = threading.Lock()


def _simulate_cached(
    kind: str, options: _Options, instrument: Instrument, name: str, forces_n: np.ndarray | None
) -> dict[str, Any]:
    """``_simulate``, remembered by what decides its result (the bell's parameter column, its
    identity, the options): while a slider moves, the stored bell of ``compare`` and any value
    visited before cost nothing."""
    bell = instrument.bells[0]
    key = (
        kind,
        name,
        instrument.params().tobytes(),
        bell.bell,
        bell.note,
        bell.spring.kind,
        options.model_dump_json(exclude={"changes", "compare"}),
        None if forces_n is None else forces_n.tobytes(),
    )
    with _RESULTS_LOCK:
        if key in _RESULTS:
            _RESULTS.move_to_end(key)
            return dict(_RESULTS[key])
    result = _simulate(kind, options, instrument, name, forces_n)
    with _RESULTS_LOCK:
        _RESULTS[key] = result
        while len(_RESULTS) > _RESULTS_SIZE:
            _RESULTS.popitem(last=False)
    return dict(result)


def _strike_forces(options: _Strike, stored: Instrument) -> np.ndarray:
    """The requested peak forces (N), or the CLI's default span of the stored bell's holding
    force (0.5–4 ×): the same grid for the proposed and the stored bell, steady while a slider
    moves."""
    if options.forces_n is not None:
        return np.asarray(options.forces_n, dtype=np.float64)
    hold = max(A.static_curve(stored.params(), 0, n_points=2).hold_force_n, 0.1)
    lo, hi = STRIKE_FORCE_SPAN
    return np.geomspace(lo * hold, hi * hold, N_STRIKE_FORCES)


def run_simulation(
    document: dict[str, Any], name: str, kind: str, request: dict[str, Any]
) -> dict[str, Any]:
    """Simulate ``kind`` (static, sweep, free, strike) for one bell of profile ``document``
    with ``request["changes"]`` applied (nothing is saved); with ``"compare": true`` the stored
    bell's result is under ``"original"``, computed with the same options and peak forces."""
    model = _KINDS.get(kind)
    if model is None:
        raise ProfileNotFound(f"no simulation {kind!r} (one of {', '.join(_KINDS)})")
    try:
        options = model.model_validate(request)
    except ValidationError as e:
        errors = [(tuple(err["loc"]), err["msg"]) for err in e.errors()]
        raise BadRequest(
            "; ".join(f"{'.'.join(map(str, loc))}: {msg}" for loc, msg in errors), errors=errors
        ) from None
    proposed = _one_bell(document, name, options.bell, options.changes)
    stored = _one_bell(document, name, options.bell, {})
    try:
        forces = _strike_forces(options, stored) if isinstance(options, _Strike) else None
        result = _simulate_cached(kind, options, proposed, name, forces)
        if options.compare:
            result["original"] = _simulate_cached(kind, options, stored, name, forces)
    except ValueError as e:  # the analysis refusing what the options did not rule out
        raise BadRequest(f"{kind}: {e}") from None
    return result


def warm_up(profile: str = "canberra", bell: int = 28) -> float:
    """Compile the analysis kernels (Numba compiles on first call) by running every simulation
    once, briefly; call it from the app's startup. Returns the time it took, s."""
    start = time.perf_counter()
    document = json.loads(profiles.path_of(profile).read_text(encoding="utf-8"))
    for kind, request in (
        ("static", {"n_points": 3}),
        ("sweep", {"speed_m_s": 1.0, "n_points": 4}),
        ("free", {"duration_s": 0.05, "n_points": 4}),
        ("strike", {"press_s": [0.05]}),
    ):
        run_simulation(document, profile, kind, {"bell": bell, **request})
    return time.perf_counter() - start


@profiles_router.post("/{name}/simulate/{kind}")
def simulate(name: str, kind: str, who: Editor, body: Body, library: Library) -> Response:
    return _respond(lambda: run_simulation(library.get(name), name, kind, _object(body)))


router.include_router(profiles_router)


# --- rooms ------------------------------------------------------------------------------------


@router.post("/api/rooms/{room}/profile", tags=["profiles"])
async def apply_profile(
    room: str, request: Request, who: Editor, body: Body, library: Library
) -> Response:
    """Load profile ``{"profile": NAME}`` into the running room ``room``."""
    try:
        wanted = _object(body)
        name = wanted.get("profile")
        if set(wanted) != {"profile"} or not isinstance(name, str):
            raise BadRequest('the body is {"profile": NAME}', ("profile",))
        instrument = await run_in_threadpool(library.instrument, name)
    except (KeyError, ValueError) as e:
        response = failure(e)
        if response is None:
            raise
        return response
    try:
        applied = await request.app.state.rooms.apply_profile(room, instrument)
    except KeyError as e:
        return _error(404, str(e.args[0]) if e.args else f"there is no room {room!r}")
    except ValueError as e:
        return _error(409, f"room {room!r} refused profile {name!r}: {e}")
    answer: dict[str, Any] = {"room": room, "profile": name}
    if isinstance(applied, dict):
        answer["applied"] = applied
    return JSONResponse(jsonable(answer))
