"""The profiles REST API on a small app: reading, forking, editing with versions, every refusal
(each leaving the data directory byte-for-byte), the editor's simulations in the CLI's shapes,
applying a profile to a room, and a fuzz of PATCH bodies."""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from starlette.exceptions import StarletteDeprecationWarning

import profiles
from profiles.store import merge
from server.app import api_profiles
from server.app.auth import Authority
from server.app.profile_library import ProfileLibrary
from server.app.settings import Settings
from server.cli import main as cli_main

with warnings.catch_warnings():  # starlette 1.x asks for httpx2; httpx is what we have
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

ORIGIN = "http://127.0.0.1:8000"


class Rooms:
    """Stands in for the lead's RoomManager: records what it is asked to apply."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, profiles.Instrument]] = []
        self.refusal: str | None = None

    def get(self, room: str) -> object | None:
        """The rooms that are open (a token's room must be)."""
        return self if room == "main" else None

    async def find(self, room: str) -> object | None:  # (a RoomManager's: no cluster here)
        return self.get(room)

    async def apply_profile(self, room: str, instrument: profiles.Instrument) -> dict[str, Any]:
        if room != "main":
            raise KeyError(f"there is no room {room!r}")
        if self.refusal is not None:
            raise ValueError(self.refusal)
        self.calls.append((room, instrument))
        return {"bells": len(instrument.bells)}


class Api:
    def __init__(self, tmp_path: Path) -> None:
        self.root = tmp_path
        self.data = tmp_path / "data"
        app = FastAPI()
        app.state.settings = Settings(data_dir=self.data, port=8000)
        app.state.authority = Authority("secret", 3600)
        app.state.rooms = self.rooms = Rooms()
        app.include_router(api_profiles.router)
        self.app = app
        self.client = TestClient(app)
        self.editor = self.auth("editor")
        self.listener = self.auth("listener")

    def auth(self, role: str, room: str = "main") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.app.state.authority.issue(role, room)}"}

    def tree(self) -> dict[str, str]:
        """Every file and folder under the test's folder (data_dir and around it), hashed."""
        return {
            str(p.relative_to(self.root)): hashlib.sha256(p.read_bytes()).hexdigest()
            if p.is_file()
            else "dir"
            for p in sorted(self.root.rglob("*"))
        }


@pytest.fixture
def api(tmp_path: Path) -> Api:
    return Api(tmp_path)


@pytest.fixture
def forked(api: Api) -> Api:
    r = api.client.post("/api/profiles/loughborough/fork", json={"as": "mine"}, headers=api.editor)
    assert r.status_code == 201, r.text
    return api


def _stored(api: Api, name: str = "mine") -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((api.data / "profiles" / f"{name}.json").read_bytes())
    return doc


def _bell_entry(doc: dict[str, Any], number: int) -> dict[str, Any]:
    entry: dict[str, Any] = next(e for e in doc["bells"] if e["bell"] == number)
    return entry


def _preload(doc: dict[str, Any], number: int, preload_n: Any) -> dict[str, Any]:
    bells = [
        merge(e, {"spring": {"preload_n": preload_n}}) if e["bell"] == number else e
        for e in doc["bells"]
    ]
    return {**doc, "bells": bells}


# --- reading ----------------------------------------------------------------------------------


def test_list_and_get_for_any_role(api: Api) -> None:
    r = api.client.get("/api/profiles", headers=api.listener)
    assert r.status_code == 200
    ids = [e["id"] for e in r.json()]
    assert ids == profiles.shipped()
    assert all(e["shipped"] and e["versions"] == 0 for e in r.json())
    r = api.client.get("/api/profiles/canberra", headers=api.listener)
    assert r.status_code == 200
    assert r.json() == json.loads(profiles.path_of("canberra").read_text(encoding="utf-8"))


def test_schema_for_the_editor_forms(api: Api) -> None:
    r = api.client.get("/api/profiles/schema", headers=api.listener)
    assert r.status_code == 200 and r.json() == profiles.json_schema()


def test_unknown_profile_and_version(forked: Api) -> None:
    c, h = forked.client, forked.listener
    assert c.get("/api/profiles/nothing", headers=h).status_code == 404
    assert c.get("/api/profiles/nothing/versions", headers=h).status_code == 404
    assert c.get("/api/profiles/mine/versions/1", headers=h).status_code == 404
    for version in ("one", "²", "١"):  # digits to str.isdigit, not to int or to us
        r = c.get(f"/api/profiles/mine/versions/{version}", headers=h)
        assert r.status_code == 404 and f"no version {version!r}" in r.json()["detail"]


# --- fork, update, patch, delete --------------------------------------------------------------


def test_fork(api: Api) -> None:
    r = api.client.post(
        "/api/profiles/canberra/fork", json={"as": "practice", "name": "Mine"}, headers=api.editor
    )
    assert r.status_code == 201
    assert r.json()["id"] == "practice" and r.json()["name"] == "Mine"
    assert _stored(api, "practice") == r.json()
    listed = {e["id"]: e for e in api.client.get("/api/profiles", headers=api.editor).json()}
    assert listed["practice"]["shipped"] is False and listed["practice"]["bells"] == 55


def test_put_keeps_versions(forked: Api) -> None:
    c, h = forked.client, forked.editor
    first = _stored(forked)
    r = c.put("/api/profiles/mine", json=_preload(first, 5, 6.0), headers=h)
    assert r.status_code == 200, r.text
    second = _stored(forked)
    assert second == r.json() and _bell_entry(second, 5)["spring"]["preload_n"] == 6.0
    r = c.put("/api/profiles/mine", json=_preload(second, 5, 7.0), headers=h)
    assert r.status_code == 200
    versions = c.get("/api/profiles/mine/versions", headers=h).json()
    assert [v["version"] for v in versions] == [1, 2]
    assert c.get("/api/profiles/mine/versions/1", headers=h).json() == first
    assert c.get("/api/profiles/mine/versions/2", headers=h).json() == second
    assert _bell_entry(_stored(forked), 5)["spring"]["preload_n"] == 7.0


def test_patch_one_bell(forked: Api) -> None:
    r = forked.client.patch(
        "/api/profiles/mine",
        headers=forked.editor,
        json={"bells": {"5": {"spring": {"preload_n": 4.5}}}},
    )
    assert r.status_code == 200, r.text
    assert _bell_entry(_stored(forked), 5)["spring"]["preload_n"] == 4.5
    assert len(forked.client.get("/api/profiles/mine/versions", headers=forked.editor).json()) == 1


def test_delete(forked: Api) -> None:
    r = forked.client.delete("/api/profiles/mine", headers=forked.editor)
    assert r.status_code == 200 and r.json()["archived_as"].startswith("profiles/deleted/mine-")
    assert forked.client.get("/api/profiles/mine", headers=forked.editor).status_code == 404
    assert not (forked.data / "profiles" / "mine.json").exists()


# --- refusals: each leaves every file as it was ------------------------------------------------


def _refusal_cases(api: Api) -> list[tuple[str, str, dict[str, Any], int, str]]:
    """(method, path, request keywords, status, text in the detail)."""
    doc = _stored(api)
    ed, ls = api.editor, api.listener
    big = b"{" + b" " * (api_profiles.MAX_BODY_BYTES + 1) + b"}"

    def chunks() -> Any:
        for _ in range(9):
            yield b" " * (64 * 1024)

    return [
        (
            "PUT",
            "/api/profiles/mine",
            {"json": _preload(doc, 5, -1.0), "headers": ed},
            422,
            "bell 5: spring.preload_n",
        ),
        ("PUT", "/api/profiles/mine", {"json": {**doc, "id": "other"}, "headers": ed}, 422, "id"),
        ("PUT", "/api/profiles/mine", {"content": b"{not json", "headers": ed}, 422, "JSON"),
        ("PUT", "/api/profiles/mine", {"content": b'{"a": NaN}', "headers": ed}, 422, "NaN"),
        (
            "PATCH",
            "/api/profiles/mine",
            {"content": b'{"name": ' + b"[" * 200 + b"]" * 200 + b"}", "headers": ed},
            422,
            "nested",
        ),
        ("PUT", "/api/profiles/canberra", {"json": doc, "headers": ed}, 403, "shipped"),
        ("PATCH", "/api/profiles/canberra", {"json": {"name": "x"}, "headers": ed}, 403, "shipped"),
        ("DELETE", "/api/profiles/canberra", {"headers": ed}, 403, "shipped"),
        ("PUT", "/api/profiles/mine", {"json": doc, "headers": ls}, 403, "listener"),
        ("PATCH", "/api/profiles/mine", {"json": {"name": "x"}}, 401, "token"),
        (
            "DELETE",
            "/api/profiles/mine",
            {"headers": {**ed, "Origin": "http://evil.example"}},
            403,
            "origin",
        ),
        ("POST", "/api/profiles/mine/fork", {"json": {"as": "x"}, "headers": ls}, 403, ""),
        ("PUT", "/api/profiles/mine", {"content": big, "headers": ed}, 413, "body"),
        ("PUT", "/api/profiles/mine", {"content": chunks(), "headers": ed}, 413, "body"),
        (
            "POST",
            "/api/profiles/canberra/fork",
            {"json": {"as": "mine"}, "headers": ed},
            409,
            "already",
        ),
        (
            "POST",
            "/api/profiles/canberra/fork",
            {"json": {"as": "loughborough"}, "headers": ed},
            409,
            "shipped",
        ),
        (
            "POST",
            "/api/profiles/canberra/fork",
            {"json": {"as": "../../evil"}, "headers": ed},
            422,
            "as: a profile name",
        ),
        ("POST", "/api/profiles/canberra/fork", {"json": {"as": "CON"}, "headers": ed}, 422, "as"),
        (
            "POST",
            "/api/profiles/canberra/fork",
            {"json": {"to": "x"}, "headers": ed},
            422,
            "unknown field",
        ),
        ("PUT", "/api/profiles/..%2F..%2Fevil", {"json": doc, "headers": ed}, 404, ""),
        ("GET", "/api/profiles/..%2Fetc", {"headers": ed}, 404, ""),
        ("PATCH", "/api/profiles/%2E%2E", {"json": {"name": "x"}, "headers": ed}, 404, ""),
        ("PUT", "/api/profiles/a%2Fb", {"json": doc, "headers": ed}, 404, ""),
        ("PUT", "/api/profiles/CON", {"json": {**doc, "id": "CON"}, "headers": ed}, 404, ""),
        ("PUT", "/api/profiles/Mine", {"json": doc, "headers": ed}, 404, ""),
        ("DELETE", "/api/profiles/nothing", {"headers": ed}, 404, "no profile"),
        (
            "POST",
            "/api/profiles/mine/simulate/static",
            {"json": {"bell": 5, "changes": {"spring": {"preload_n": -1}}}, "headers": ed},
            422,
            "bell 5: spring.preload_n",
        ),
    ]


def test_refusals_change_nothing(forked: Api) -> None:
    for method, path, kwargs, status, text in _refusal_cases(forked):
        before = forked.tree()
        r = forked.client.request(method, path, **kwargs)
        assert r.status_code == status, (method, path, r.status_code, r.text)
        assert text.lower() in r.json()["detail"].lower(), (path, r.json())
        assert forked.tree() == before, (method, path)
    assert not (forked.root.parent / "evil.json").exists()


def test_invalid_content_names_bell_and_field(forked: Api) -> None:
    doc = _preload(_stored(forked), 5, "heavy")
    doc["acoustics"]["partials"][0]["ratio"] = -1.0
    r = forked.client.put("/api/profiles/mine", json=doc, headers=forked.editor)
    assert r.status_code == 422
    body = r.json()
    assert "bell 5: spring.preload_n" in body["detail"]
    locs = {tuple(e["loc"]): e["msg"] for e in body["errors"]}
    assert ("acoustics", "partials", 0, "ratio") in locs
    assert locs[("bell", 5, "spring", "preload_n")].startswith("bell 5: spring.preload_n: ")


@pytest.mark.parametrize(
    "body, loc, words",
    [
        (
            {"defaults": {"spring": {"preload_n": 1e300}}},
            ["defaults", "spring", "preload_n"],
            "less than or equal to 10000",
        ),
        ({"name": "x" * 100_000}, ["name"], "at most 200 characters"),
        (
            {"bells": {"4": {"spring": {"stiffness_n_per_m": 1e30}}}},
            ["bell", 4, "spring", "stiffness_n_per_m"],
            "less than or equal to 1000000",
        ),
        (
            {"bells": {"4": {"weight_kg": 999999999999}}},
            ["bell", 4, "weight_kg"],
            "less than or equal to 40000",
        ),
        ({"place": "p" * 201}, ["place"], "at most 200 characters"),
        ({"bells": {"4": {"note": "C4" + " " * 100}}}, ["bell", 4, "note"], "at most 8 characters"),
    ],
)
def test_values_past_their_range_are_refused_naming_the_field(
    forked: Api, body: dict[str, Any], loc: list[Any], words: str
) -> None:
    """Issue 12 item 6 (and issue 18 item 1): what PATCH used to store, and simulate to run."""
    before = forked.tree()
    r = forked.client.patch("/api/profiles/mine", json=body, headers=forked.editor)
    assert r.status_code == 422, r.text
    [error] = r.json()["errors"]
    assert error["loc"] == loc and words in error["msg"], error
    assert len(r.text) < 1000  # the refusal does not echo a 100,000-character value
    assert forked.tree() == before


def test_the_apps_library_is_used(api: Api) -> None:
    api.app.state.library = library = ProfileLibrary(api.data)
    library.fork("canberra", "elsewhere")
    listed = api.client.get("/api/profiles", headers=api.listener).json()
    assert "elsewhere" in [e["id"] for e in listed]
    assert api.app.state.library is library


def test_an_origin_of_this_server_is_accepted(forked: Api) -> None:
    r = forked.client.get("/api/profiles/mine", headers={**forked.listener, "Origin": ORIGIN})
    assert r.status_code == 200


# --- simulation -------------------------------------------------------------------------------


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    assert cli_main(["simulate", *argv, "--profile", "canberra", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _simulate(api: Api, kind: str, body: dict[str, Any], name: str = "canberra") -> Any:
    r = api.client.post(f"/api/profiles/{name}/simulate/{kind}", json=body, headers=api.editor)
    assert r.status_code == 200, r.text
    return r.json()


def test_static_is_the_cli_row_plus_a_curve(api: Api, capsys: pytest.CaptureFixture[str]) -> None:
    cli = _cli(capsys, "static", "--bell", "4")
    got = _simulate(api, "static", {"bell": 4})
    assert set(got) == {"profile", "bells", "curve"}
    assert got["profile"] == cli["profile"]
    assert got["bells"][0] == cli["bells"][0]
    curve = got["curve"]
    assert len(curve["tip_m"]) == len(curve["down_n"]) == len(curve["up_n"]) == 41
    assert curve["down_n"][0] == pytest.approx(cli["bells"][0]["break_force_n"])


def test_sweep_and_free_are_the_cli_shapes(api: Api, capsys: pytest.CaptureFixture[str]) -> None:
    cli = _cli(capsys, "sweep", "--bell", "4", "--speed", "0.05")
    got = _simulate(api, "sweep", {"bell": 4, "speed_m_s": 0.05})
    assert got == cli
    cli = _cli(capsys, "free", "--bell", "4")
    got = _simulate(api, "free", {"bell": 4})
    assert set(got) == set(cli) == {"t_s", "tip_m", "settle_s"}
    assert got["settle_s"] == cli["settle_s"]
    assert len(got["t_s"]) == len(got["tip_m"]) <= 400 < len(cli["t_s"])
    index = [round(t * 1e3) - 1 for t in got["t_s"]]  # 1 ms samples from t = 1 ms
    assert got["tip_m"] == [cli["tip_m"][k] for k in index]
    assert max(got["tip_m"]) == pytest.approx(max(cli["tip_m"]))  # the envelope keeps peaks
    assert min(got["tip_m"]) == pytest.approx(min(cli["tip_m"]))


def test_strike_is_the_cli_shape(api: Api, capsys: pytest.CaptureFixture[str]) -> None:
    cli = _cli(capsys, "strike", "--bell", "28")
    got = _simulate(api, "strike", {"bell": 28})
    assert got == cli and len(got["points"]) == 32


def test_a_stiffer_return_spring_changes_the_static_curve(api: Api) -> None:
    bell = profiles.load("canberra").bells[39]
    assert bell.spring.kind == "return"
    stiffer = 3.0 * bell.spring.stiffness_n_per_m + 500.0
    before = api.tree()
    got = _simulate(
        api,
        "static",
        {"bell": 40, "compare": True, "changes": {"spring": {"stiffness_n_per_m": stiffer}}},
    )
    assert api.tree() == before  # a simulation saves nothing
    plain = _simulate(api, "static", {"bell": 40})
    assert got["original"] == plain
    assert got["bells"][0]["hold_force_n"] > plain["bells"][0]["hold_force_n"]
    assert got["curve"]["tip_m"] == plain["curve"]["tip_m"]
    assert got["curve"]["down_n"][-1] > plain["curve"]["down_n"][-1] + 0.5  # at full stroke


def test_compare_returns_both(forked: Api) -> None:
    for kind, options in (
        ("sweep", {}),
        ("free", {"duration_s": 2.0}),
        ("strike", {"press_s": [0.1]}),
    ):
        got = _simulate(
            forked,
            kind,
            {"bell": 5, "compare": True, **options, "changes": {"spring": {"preload_n": 2.0}}},
            "mine",
        )
        original = got.pop("original")
        assert set(original) == set(got) and original != got
    free = _simulate(forked, "free", {"bell": 5, "duration_s": 2.0}, "mine")
    assert original  # strike last: same force grid for both
    assert set(free) == {"t_s", "tip_m", "settle_s"}


@pytest.mark.parametrize(
    "kind, body, status, text",
    [
        ("bounce", {"bell": 4}, 404, "no simulation"),
        ("static", {"bell": 99}, 422, "no bell 99"),
        ("static", {"bell": "4"}, 422, "bell"),
        ("static", {"bell": 4, "speed_m_s": 1.0}, 422, "speed_m_s"),
        ("sweep", {"bell": 4, "speed_m_s": 0.0}, 422, "speed_m_s"),
        ("free", {"bell": 4, "duration_s": 1e6}, 422, "duration_s"),
        ("strike", {"bell": 4, "forces_n": []}, 422, "forces_n"),
        ("static", {"bell": 4, "changes": {"bell": 5}}, 422, "renumber"),
        (
            "static",
            {"bell": 4, "changes": {"spring": {"kind": "sideways"}}},
            422,
            "bell 4: spring.kind",
        ),
        (
            "static",
            {"bell": 4, "changes": {"contacts": {"bell": {"stiffness": 1e13}}}},
            422,
            "too stiff",
        ),  # inside the physical range, past what the fixed step integrates
        (
            "static",
            {"bell": 4, "changes": {"contacts": {"bell": {"stiffness": 1e15}}}},
            422,
            "bell 4: contacts.bell.stiffness: Input should be less than or equal to",
        ),
        (
            "static",
            {"bell": 4, "changes": {"spring": {"preload_n": 1e300}}},
            422,
            "bell 4: spring.preload_n: Input should be less than or equal to 10000",
        ),
    ],
)
def test_simulation_refusals(
    api: Api, kind: str, body: dict[str, Any], status: int, text: str
) -> None:
    r = api.client.post(f"/api/profiles/canberra/simulate/{kind}", json=body, headers=api.editor)
    assert r.status_code == status, r.text
    assert text in r.json()["detail"]


def test_simulation_is_for_editors(api: Api) -> None:
    r = api.client.post(
        "/api/profiles/canberra/simulate/static", json={"bell": 4}, headers=api.listener
    )
    assert r.status_code == 403


def test_warm_up_reports_its_time() -> None:
    elapsed = api_profiles.warm_up()
    assert math.isfinite(elapsed) and elapsed > 0.0


# --- applying a profile to a room -------------------------------------------------------------


def test_apply_a_profile_to_a_room(forked: Api) -> None:
    r = forked.client.post(
        "/api/rooms/main/profile", json={"profile": "mine"}, headers=forked.editor
    )
    assert r.status_code == 200
    assert r.json() == {"room": "main", "profile": "mine", "applied": {"bells": 47}}
    [(room, instrument)] = forked.rooms.calls
    assert room == "main" and instrument.id == "mine" and len(instrument.bells) == 47


@pytest.mark.parametrize(
    "role, room, body, status, text",
    [
        ("listener", "main", {"profile": "canberra"}, 403, "listener"),
        ("editor", "other", {"profile": "canberra"}, 403, "room"),
        ("editor", "main", {"profile": "nothing"}, 404, "no profile"),
        ("editor", "main", {"name": "canberra"}, 422, "profile"),
    ],
)
def test_apply_refusals(
    api: Api, role: str, room: str, body: dict[str, Any], status: int, text: str
) -> None:
    r = api.client.post("/api/rooms/main/profile", json=body, headers=api.auth(role, room))
    assert r.status_code == status and text in r.json()["detail"]
    assert api.rooms.calls == []


def test_apply_to_an_unknown_room(api: Api) -> None:
    r = api.client.post(
        "/api/rooms/nowhere/profile",
        json={"profile": "canberra"},
        headers=api.auth("editor", "nowhere"),
    )
    assert r.status_code == 404 and r.json()["detail"] == "there is no room 'nowhere'"


def test_apply_refused_by_the_engine(api: Api) -> None:
    api.rooms.refusal = "a stroke is in progress"
    r = api.client.post("/api/rooms/main/profile", json={"profile": "canberra"}, headers=api.editor)
    assert r.status_code == 409 and "a stroke is in progress" in r.json()["detail"]


# --- fuzz -------------------------------------------------------------------------------------

_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=6)
)
_json = st.recursive(
    _leaf,
    lambda kids: (
        st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=6), kids, max_size=3)
    ),
    max_leaves=10,
)
_bell_field = st.sampled_from(
    [
        "spring",
        "friction",
        "clapper",
        "baton",
        "contacts",
        "sound",
        "weight_kg",
        "note",
        "bell",
        "resting_after_s",
    ]
)
_top_field = st.sampled_from(
    [
        "name",
        "place",
        "keyboard",
        "defaults",
        "acoustics",
        "notes",
        "calibration",
        "id",
        "schema_version",
        "bells",
    ]
)
_bell_change = st.dictionaries(
    _bell_field,
    _json
    | st.dictionaries(
        st.sampled_from(["preload_n", "kind", "stiffness_n_per_m", "breakaway_n", "ball_kg"]),
        _leaf,
        max_size=2,
    ),
    max_size=2,
)
_plausible = st.fixed_dictionaries(
    {
        "bells": st.fixed_dictionaries(
            {
                "5": st.fixed_dictionaries(
                    {
                        "spring": st.fixed_dictionaries({"preload_n": st.floats(-1.0, 60.0)}),
                        "friction": st.fixed_dictionaries(
                            {"breakaway_n": st.floats(-0.1, 3.0) | st.none()}
                        ),
                    }
                )
            }
        )
    },
    optional={"name": st.text(max_size=12), "place": st.text(max_size=12)},
)
_patch = (
    _json
    | _plausible
    | st.dictionaries(_top_field, _json, max_size=2)
    | st.fixed_dictionaries(
        {
            "bells": st.dictionaries(
                st.sampled_from(["1", "5", "47", "99", "x"]), _bell_change, max_size=2
            )
        }
    )
)


def test_patch_fuzz_never_fails_and_refusals_write_nothing(forked: Api) -> None:
    library = ProfileLibrary(forked.data)

    @settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(body=_patch)
    def patch(body: Any) -> None:
        before = forked.tree()
        r = forked.client.patch("/api/profiles/mine", json=body, headers=forked.editor)
        assert r.status_code in (200, 422), r.text
        if r.status_code == 422:
            assert forked.tree() == before and r.json()["errors"]
        else:
            assert library.instrument("mine").id == "mine"

    patch()


def test_an_error_whose_own_text_holds_a_semicolon_stays_one_error() -> None:
    from server.app.api_profiles import profile_errors

    errors = profile_errors(
        "x: bell 40: contacts.bell.stiffness: unstable at 20 µs for a "
        "3.0 m/s impact; at most 0.5); bell 3: clapper.ball_kg: must be > 0"
    )
    assert [e["loc"] for e in errors] == [
        ["bell", 40, "contacts", "bell", "stiffness"],
        ["bell", 3, "clapper", "ball_kg"],
    ]
    assert errors[0]["msg"].endswith("impact; at most 0.5)")
