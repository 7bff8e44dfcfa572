"""Every number of a profile has a physical range and every string and list a length limit: a
value outside is refused, naming the field; the shipped and generated profiles fit inside; and
docs/api.md's table of ranges is the schema's."""

from __future__ import annotations

import copy
import json
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import profiles
from profiles import ProfileError
from profiles.generate import ListedBell
from profiles.notes import name_of

PROFILES_DIR = Path(profiles.__file__).parent
API_DOC = PROFILES_DIR.parent / "docs" / "api.md"
SCHEMA = profiles.json_schema()


def _canberra() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((PROFILES_DIR / "canberra.json").read_text("utf-8"))
    return doc


_CANBERRA = _canberra()


@dataclass(frozen=True)
class Bound:
    """One limit of the schema: ``path`` (display: ``[]`` any item, ``*`` any key), ``kind``
    (``number``, ``integer``, ``length``: characters, ``items``, ``keys``), ``lo``/``hi`` (None:
    no bound that side) and whether each is exclusive."""

    path: tuple[str, ...]
    kind: str
    lo: float | None
    hi: float | None
    lo_open: bool = False
    hi_open: bool = False

    @property
    def name(self) -> str:
        return ".".join(self.path)


def _deref(node: Any) -> Any:
    while isinstance(node, dict) and "$ref" in node:
        node = {
            **SCHEMA["$defs"][node["$ref"].split("/")[-1]],
            **{k: v for k, v in node.items() if k != "$ref"},
        }
    if isinstance(node, dict) and "anyOf" in node:  # "X or null": X
        rest = [_deref(b) for b in node["anyOf"] if _deref(b).get("type") != "null"]
        if len(rest) == 1:
            node = {**{k: v for k, v in node.items() if k != "anyOf"}, **rest[0]}
    return node


def _bounds(node: Any, path: tuple[str, ...]) -> Iterator[Bound]:
    node = _deref(node)
    kind = node.get("type")
    if "const" in node or "enum" in node:
        return
    if kind in ("number", "integer"):
        lo = node.get("minimum", node.get("exclusiveMinimum"))
        hi = node.get("maximum", node.get("exclusiveMaximum"))
        yield Bound(path, kind, lo, hi, "exclusiveMinimum" in node, "exclusiveMaximum" in node)
    elif kind == "string":
        yield Bound(path, "length", node.get("minLength"), node.get("maxLength"))
    elif kind == "array":
        if "prefixItems" in node:  # a tuple: its members, not its (fixed) length
            for i, item in enumerate(node["prefixItems"]):
                yield from _bounds(item, (*path, str(i)))
        else:
            yield Bound(path, "items", node.get("minItems"), node.get("maxItems"))
            yield from _bounds(node.get("items", {}), (*path, "[]"))
    elif kind == "object":
        for key, child in node.get("properties", {}).items():
            yield from _bounds(child, (*path, key))
        extra = node.get("additionalProperties")
        if isinstance(extra, dict):
            yield Bound(path, "keys", node.get("minProperties"), node.get("maxProperties"))
            names = node.get("propertyNames", {})
            yield Bound(
                (*path, "*", "(name)"), "length", names.get("minLength"), names.get("maxLength")
            )
            yield from _bounds(extra, (*path, "*"))


def _bell_path(path: tuple[str, ...]) -> tuple[str, ...] | None:
    """A bell's field (in ``defaults`` or an entry of ``bells``) as the table names it."""
    if path[:1] == ("defaults",) and len(path) > 1:
        return path[1:]
    if path[:2] == ("bells", "[]"):
        return path[2:]
    return None


def schema_bounds() -> dict[str, Bound]:
    """Every limit, a bell's fields once (``bell.``…)."""
    out: dict[str, Bound] = {}
    for b in _bounds(SCHEMA, ()):
        inner = _bell_path(b.path)
        path = ("bell", *inner) if inner is not None else b.path
        bound = Bound(path, b.kind, b.lo, b.hi, b.lo_open, b.hi_open)
        assert out.get(bound.name, bound) == bound, (bound, out[bound.name])
        out[bound.name] = bound
    return out


BOUNDS = schema_bounds()
NUMBERS = [b for b in BOUNDS.values() if b.kind in ("number", "integer")]


# --- every field has its range ------------------------------------------------------------------


def test_every_number_has_both_bounds_and_every_string_and_list_a_length_limit() -> None:
    unbounded = [
        b.name
        for b in BOUNDS.values()
        if b.hi is None or (b.kind in ("number", "integer") and b.lo is None)
    ]
    assert unbounded == []
    assert len(NUMBERS) > 50  # the walk saw the whole schema


def test_the_shipped_profiles_fit_inside() -> None:
    for name in profiles.shipped():
        profiles.load(name)


# --- values outside a range are refused, naming the field --------------------------------------


def _concrete(path: tuple[str, ...]) -> list[str | int]:
    """A display path made concrete in the Canberra document: the first item of a list, the
    ``hum`` key of a map."""
    out: list[str | int] = []
    for part in path:
        if part == "[]":
            out.append(0)
        elif part == "*":
            out.append("hum")
        else:
            out.append(int(part) if part.isdigit() else part)
    return out


def _put(doc: Any, path: list[str | int], value: Any) -> None:
    """Set ``value`` at ``path``, making what is missing on the way: objects, a list of objects,
    or a tuple (of ``value`` throughout)."""
    for i, (part, after) in enumerate(zip(path[:-1], path[1:], strict=True)):
        if isinstance(part, str) and doc.get(part) is None:
            if not isinstance(after, int):
                doc[part] = {}
            elif i + 2 < len(path):  # a list of objects
                doc[part] = [{} for _ in range(after + 1)]
            else:
                doc[part] = [value] * (after + 1)
        doc = doc[part]
    doc[path[-1]] = value


def _outside(bound: Bound) -> st.SearchStrategy[float | int]:
    sides: list[st.SearchStrategy[float | int]] = []
    if bound.kind == "integer":
        if bound.lo is not None:
            sides.append(st.integers(max_value=int(bound.lo) - 1, min_value=-(10**12)))
        if bound.hi is not None:
            sides.append(st.integers(min_value=int(bound.hi) + 1, max_value=10**12))
        return st.one_of(sides)
    if bound.lo is not None:
        sides.append(
            st.floats(
                max_value=bound.lo,
                exclude_max=not bound.lo_open,
                allow_infinity=False,
                allow_nan=False,
            )
        )
    if bound.hi is not None:
        sides.append(
            st.floats(
                min_value=bound.hi,
                exclude_min=not bound.hi_open,
                allow_infinity=False,
                allow_nan=False,
            )
        )
    return st.one_of(sides) | st.sampled_from([1e300, -1e300])


def _named_in(bound: Bound, where: str) -> tuple[list[str | int], str]:
    """The concrete path to set and the words the refusal must hold, for a bell's field set in
    ``where`` (``defaults`` or ``bell N``)."""
    if bound.path[0] != "bell":
        path = _concrete(bound.path)
        return path, ".".join(map(str, path)) + ": "
    inner = _concrete(bound.path[1:])
    if where == "defaults":
        return ["defaults", *inner], "defaults." + ".".join(map(str, inner)) + ": "
    number = int(where.split()[1])
    return ["bells", number - 1, *inner], f"{where}: " + ".".join(map(str, inner)) + ": "


_SETTABLE = [b for b in NUMBERS if b.name != "bell.bell"]  # renumbering: its own test


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_number_outside_its_range_is_refused_naming_the_field(data: st.DataObject) -> None:
    bound = data.draw(st.sampled_from(_SETTABLE), label="field")
    value = data.draw(_outside(bound), label="value")
    where = data.draw(st.sampled_from(["defaults", "bell 4", "bell 55"]), label="where")
    path, named = _named_in(bound, where)
    doc = copy.deepcopy(_CANBERRA)
    _put(doc, path, value)
    with pytest.raises(ProfileError) as info:
        profiles.resolve(doc, source="t")
    assert named in str(info.value), (str(info.value), named)


@pytest.mark.parametrize("number", [0, 129, 10**9])
def test_a_bell_number_outside_its_range_is_refused(number: int) -> None:
    doc = copy.deepcopy(_CANBERRA)
    doc["bells"][-1]["bell"] = number
    with pytest.raises(ProfileError) as info:
        profiles.resolve(doc, source="t")
    assert f"bell {number}: bell: " in str(info.value)


def test_the_values_of_the_issue_are_refused() -> None:
    """Issue 12 item 6 and issue 18 item 1: a preload of 1e300 N, a spring of 1e30 N/m, a bell
    of 999,999,999,999 kg, a 100,000-character name."""
    cases: list[tuple[list[str | int], Any, str]] = [
        (["defaults", "spring", "preload_n"], 1e300, "defaults.spring.preload_n: "),
        (["bells", 3, "spring", "stiffness_n_per_m"], 1e30, "bell 4: spring.stiffness_n_per_m: "),
        (["bells", 3, "weight_kg"], 999999999999, "bell 4: weight_kg: "),
        (["name"], "x" * 100_000, "name: "),
    ]
    for path, value, named in cases:
        doc = copy.deepcopy(_CANBERRA)
        _put(doc, path, value)
        with pytest.raises(ProfileError) as info:
            profiles.resolve(doc, source="t")
        message = str(info.value)
        assert named in message and len(message) < 500, message  # says what, not the value


@pytest.mark.parametrize("name", ["name", "place", "notes.[]", "acoustics.partials.[].name"])
def test_a_text_past_its_length_is_refused_naming_the_field(name: str) -> None:
    bound = BOUNDS[name]
    assert bound.kind == "length" and bound.hi is not None, bound
    where = "bell 4"
    path, named = _named_in(bound, where)
    doc = copy.deepcopy(_CANBERRA)
    if path[-1] == 0:  # an item of a list of texts (the notes)
        path = path[:-1]
        _put(doc, path, ["y" * (int(bound.hi) + 1)])
    else:
        _put(doc, path, "y" * (int(bound.hi) + 1))
    with pytest.raises(ProfileError) as info:
        profiles.resolve(doc, source="t")
    assert named in str(info.value), (str(info.value), named)
    assert "at most" in str(info.value)


@pytest.mark.parametrize(
    "path, value, named",
    [
        (["id"], "a" * 65, "id: "),
        (["bells", 3, "note"], "F#3" + " " * 10, "bell 4: note: "),
        (["acoustics", "partials", 0, "name"], "h" * 33, "acoustics.partials.0.name: "),
        (["bells", 3, "sound", "t60_s"], {"h" * 33: 5.0}, "bell 4: sound.t60_s."),
        (["notes"], ["n"] * 101, "notes: "),
        (
            ["acoustics", "partials"],
            [_CANBERRA["acoustics"]["partials"][0]] * 65,
            "acoustics.partials: ",
        ),
        (
            ["calibration", "break_force_anchors"],
            [[10.0, 1.0]] * 65,
            "calibration.break_force_anchors: ",
        ),
    ],
)
def test_lengths_of_names_notes_and_lists(path: list[str | int], value: Any, named: str) -> None:
    doc = copy.deepcopy(_CANBERRA)
    _put(doc, path, value)
    with pytest.raises(ProfileError) as info:
        profiles.resolve(doc, source="t")
    assert named in str(info.value), str(info.value)


# --- what is inside stays valid ----------------------------------------------------------------


@st.composite
def _bell_lists(draw: st.DrawFn) -> list[ListedBell]:
    """A bell list as a founder might give it: heaviest first, rising notes, weights from the
    lightest the fixed step integrates (about 3 kg, docs/model.md) to the schema's 40 t."""
    n = draw(st.integers(1, 6))
    heaviest = BOUNDS["bell.weight_kg"].hi or 40_000.0
    weights = sorted(draw(st.lists(st.floats(3.0, heaviest), min_size=n, max_size=n)), reverse=True)
    first = draw(st.integers(24, 96))
    return [ListedBell(i + 1, name_of(first + i), w) for i, w in enumerate(weights)]


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=_bell_lists())
def test_generated_profiles_fit_inside(rows: list[ListedBell]) -> None:
    inst = profiles.generate(
        rows, id="g", name="Generated", place="Here", transposition_semitones=0
    )
    profiles.resolve(json.loads(profiles.dump_json(inst)), source="g")  # and its file, read back


# --- the documented table is the schema's ------------------------------------------------------

_ROW = re.compile(r"^\| `(?P<path>[^`]+)` \| (?P<lo>[^|]*) \| (?P<hi>[^|]*) \| (?P<unit>[^|]*) \|")


def _number(text: str) -> tuple[float | None, bool]:
    text = text.strip().replace(" ", "").replace(",", "")
    if text in ("", "—"):
        return None, False
    open_ = text[0] in "<>"
    text = text.lstrip("<>")
    text = text.replace("−", "-").replace("×10^", "e")
    if text == "π/2":
        return math.pi / 2, open_
    if text == "-π/2":
        return -math.pi / 2, open_
    return float(text), open_


def documented() -> dict[str, tuple[float | None, bool, float | None, bool]]:
    text = API_DOC.read_text(encoding="utf-8")
    section = text.split("### Ranges", 1)[1].split("\n### ", 1)[0].split("\n## ", 1)[0]
    rows: dict[str, tuple[float | None, bool, float | None, bool]] = {}
    for line in section.splitlines():
        m = _ROW.match(line)
        if m:
            lo, lo_open = _number(m.group("lo"))
            hi, hi_open = _number(m.group("hi"))
            rows[m.group("path")] = (lo, lo_open, hi, hi_open)
    return rows


def test_the_documented_ranges_are_the_schemas() -> None:
    table = documented()
    want = {
        name: (b.lo, b.lo_open, b.hi, b.hi_open)
        for name, b in BOUNDS.items()
        if not (b.kind in ("items", "keys", "length") and b.hi is None)
    }

    def same(a: tuple[Any, ...], b: tuple[Any, ...]) -> bool:
        return all(
            (x is None and y is None)
            or (
                x is not None
                and y is not None
                and (x == y if isinstance(x, bool) else math.isclose(x, y, rel_tol=1e-9))
            )
            for x, y in zip(a, b, strict=True)
        )

    missing = sorted(set(want) - set(table))
    extra = sorted(set(table) - set(want))
    wrong = sorted(k for k in set(want) & set(table) if not same(want[k], table[k]))
    assert (missing, extra, wrong) == ([], [], []), [
        (k, want.get(k), table.get(k)) for k in missing + extra + wrong
    ]
