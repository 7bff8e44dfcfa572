"""Bad input over REST, against the whole app served in this process on a real socket, with its
engine child (``tests/server/inprocess.py``): schemathesis drives every operation of the app's
OpenAPI document with each role's token (and this server's Origin); no answer is a 500 and
every answer the document describes has its shape. Then the writing routes fed rubbish: a
refusal leaves the data folder as it was, byte for byte. At the end the server has logged no
error and no traceback.

(``tests/server/test_api_profiles.py`` fuzzes PATCH through the ASGI test client, the profiles'
routes alone; this is the whole app over uvicorn.)
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from server.app.app import create_app
from server.app.settings import Settings
from server.tools.serve_process import ROLES

from .inprocess import Site, serve_with_engine
from .serving import play

with tempfile.TemporaryDirectory() as _unused:  # the document only: nothing is started
    OPENAPI: dict[str, Any] = create_app(
        Settings(data_dir=Path(_unused), viser=False, spawn_engines=False)
    ).openapi()
SCHEMA = schemathesis.openapi.from_dict(OPENAPI)
OPERATIONS = [r.ok() for r in SCHEMA.get_all_operations()]  # type: ignore[union-attr]
KINDS = ("static", "sweep", "free", "strike")


class Served:
    def __init__(self, s: Site) -> None:
        self.s, self.data = s, Path(s.settings.data_dir)
        self.base = s.base_url
        self.tokens = {role: s.token(role) for role in ROLES}  # one invite per role, as served
        # one client for the module: a client of its own per request costs tens of ms (TLS setup)
        self.http = httpx.Client(timeout=60)
        r = self.http.post(
            f"{self.base}/api/profiles/canberra/fork",
            json={"as": "fuzzed"},
            headers=self.headers("editor"),
        )
        assert r.status_code == 201, r.text
        self.rec_id = self._record()

    def headers(self, role: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}", "Origin": self.s.origin}

    def _record(self) -> int:
        """A short recording with two strikes, so that the recordings' routes have one to
        read, export and replay."""
        performer = self.s.peer("performer")
        try:
            performer.send({"type": "recording", "action": "start", "title": "fuzz"})
            rec = performer.wait_for("recording", lambda m: m["state"] == "recording")
            for bell in (4, 10):
                play(performer, bell)

                def of_bell(m: dict[str, Any], b: int = bell) -> bool:
                    return bool(m["bell"] == b)

                performer.wait_for("strike", of_bell)
            performer.send({"type": "recording", "action": "stop"})
            performer.wait_for("recording", lambda m: m["state"] == "stopped")
        finally:
            performer.close()
        rec_id: int = rec["id"]
        return rec_id

    def tree(self) -> dict[str, str]:
        """Every file and folder of the data dir, hashed (SQLite's journal files aside: the
        recordings are compared through the API)."""
        return {
            str(p.relative_to(self.data)): hashlib.sha256(p.read_bytes()).hexdigest()
            if p.is_file()
            else "dir"
            for p in sorted(self.data.rglob("*"))
            if not p.name.startswith("recordings.sqlite3")
        }

    def recordings(self) -> Any:
        return self.http.get(f"{self.base}/api/recordings", headers=self.headers("teacher")).json()


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """The app with its default room's engine child (a recording needs strikes); at the end it
    has logged no error and no traceback, and its engine never exited."""
    with serve_with_engine(tmp_path_factory.mktemp("fuzz_rest")) as s:
        served = Served(s)
        try:
            yield served
        finally:
            served.http.close()


def _known(site: Served, case: Any, names: str) -> None:
    """Replace the path's random values with ones that exist, so that the fuzzed query and body
    reach the handler behind the 403s and 404s (never for DELETE: the fixtures would go)."""
    params = case.path_parameters or {}
    for key in params:
        if key == "room":
            params[key] = "main"
        elif key == "name":
            params[key] = names
        elif key == "rec_id":
            params[key] = site.rec_id
        elif key == "n":
            params[key] = "1"
        elif key == "kind":
            params[key] = KINDS[len(str(case.body)) % len(KINDS)]


@pytest.mark.parametrize("op", OPERATIONS, ids=[f"{o.method.upper()} {o.path}" for o in OPERATIONS])
def test_schemathesis_finds_no_server_error(site: Served, op: Any) -> None:
    seen: dict[int, int] = {}
    slow = "simulate" in op.path or "export.wav" in op.path

    @settings(
        max_examples=6 if slow else 12,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(
        case=op.as_strategy(),
        role=st.sampled_from(ROLES),
        known=st.sampled_from([None, "fuzzed", "canberra"]),
    )
    def run(case: Any, role: str, known: str | None) -> None:
        if known is not None and op.method.upper() != "DELETE":
            _known(site, case, known)
        response = case.call(base_url=site.base, headers=site.headers(role), timeout=60)
        seen[response.status_code] = seen.get(response.status_code, 0) + 1
        # every status, 422 included: the document declares the app's refusals as they are
        # ({detail: text, errors: [{loc, msg}]}, docs/api.md; server.app.app._document_refusals)
        case.validate_response(response, checks=[not_a_server_error, response_schema_conformance])
        if response.status_code >= 400 and "application/json" in str(
            response.headers.get("content-type")
        ):
            assert response.json()["detail"], response.text  # always says what was wrong

    run()
    assert sum(seen.values()) >= 1 and all(code < 500 for code in seen), seen


# --- refusals write nothing --------------------------------------------------------------------

_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(10**20), 10**20)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
_json = st.recursive(
    _leaf,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=12,
)
_name = st.sampled_from(
    [
        "fuzzed",
        "canberra",
        "../../etc/passwd",
        "..%2F..%2Fx",
        "con",
        "a%00b",
        "x" * 300,
        "Fuzzed",
        "schema",
        "nope",
    ]
)
_bad_room = st.sampled_from(["main", "../main", "Main", "x" * 40, "a b", "<script>"])  # none new
_profile_doc = st.fixed_dictionaries(
    {},
    optional={
        "id": _name,
        "name": _leaf,
        "schema_version": _leaf,
        "bells": _json,
        "defaults": _json,
        "acoustics": _json,
        "keyboard": _json,
        "extra": _json,
    },
)
_request = st.one_of(
    st.tuples(st.just("PUT"), _name.map(lambda n: f"/api/profiles/{n}"), _profile_doc | _json),
    st.tuples(
        st.just("POST"),
        _name.map(lambda n: f"/api/profiles/{n}/fork"),
        st.fixed_dictionaries({}, optional={"as": _name, "name": _leaf, "x": _leaf}) | _json,
    ),
    st.tuples(
        st.just("POST"),
        st.just("/api/rooms"),
        st.fixed_dictionaries({}, optional={"id": _bad_room, "profile": _name, "x": _leaf}) | _json,
    ),
    st.tuples(
        st.just("POST"),
        st.sampled_from(["/api/rooms/main/recording", "/api/rooms/nope/recording"]),
        st.fixed_dictionaries(
            {}, optional={"action": st.sampled_from(["stop", "go", ""]) | _leaf, "title": _leaf}
        )
        | _json,
    ),
    st.tuples(
        st.sampled_from(["DELETE", "POST"]),
        st.sampled_from(
            [
                "/api/recordings/0",
                "/api/recordings/-1",
                "/api/recordings/99999999999999999999999",
                "/api/recordings/x",
                "/api/recordings/424242/replay",
            ]
        ),
        st.none(),
    ),
)


def test_refused_writes_leave_the_data_dir_unchanged(site: Served) -> None:
    tried: dict[int, int] = {}
    site.http.post(
        f"{site.base}/api/rooms/main/recording",
        json={"action": "stop"},
        headers=site.headers("performer"),
    )  # one the schemathesis test left running

    @settings(
        max_examples=40, deadline=None, database=None, suppress_health_check=list(HealthCheck)
    )
    @given(req=_request, role=st.sampled_from(ROLES))
    def run(req: tuple[str, str, Any], role: str) -> None:
        method, path, body = req
        before, recs = site.tree(), site.recordings()
        kwargs: dict[str, Any] = {} if body is None else {"json": body}
        r = site.http.request(method, site.base + path, headers=site.headers(role), **kwargs)
        tried[r.status_code] = tried.get(r.status_code, 0) + 1
        assert r.status_code < 500, (method, path, r.text)
        if r.status_code >= 400:
            assert r.json()["detail"], r.text
            assert site.tree() == before, (method, path, body, r.text)
            assert site.recordings() == recs, (method, path, body)
        else:  # only a well-formed write gets through; undo it so the next example starts clean
            assert (method, path) in {
                ("PUT", "/api/profiles/fuzzed"),
                ("POST", "/api/profiles/fuzzed/fork"),
                ("POST", "/api/profiles/canberra/fork"),
                ("POST", "/api/rooms"),
            }, (method, path, r.text)

    run()
    assert tried.keys() & {401, 403, 404, 409, 413, 422}, tried
