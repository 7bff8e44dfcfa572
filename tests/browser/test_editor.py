"""The editor page in real Chromium against a real server: fork a shipped profile, refuse a bad
value beside its field (nothing saved), show the server's refusal beside the field it names,
redraw the edited bell's curves for a good value, save it as a new version and apply it to a
running room. And schema_form.js's validation, run in the browser."""

from __future__ import annotations

import json
import re
import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, Page, WebSocketRoute, expect

from server.tools.serve_process import ServeProcess

from .conftest import OpenPage, PageErrors, new_context

BELL = 40  # a small bell: its simulations are among the quicker ones
GOOD = {"friction": {"growth_n_per_rad": 20}}  # a good value of a field the bell inherits
# Chromium logs every refused request as a console error: those the test provokes on purpose
# (a fork onto a taken name, a value the server refuses) are expected, nothing else is.
EXPECTED_REFUSAL = re.compile(
    r"console\.error: Failed to load resource: the server responded "
    r"with a status of (409|422) .*'url': 'http://[^/']+/api/profiles/"
)


def rest(
    served: ServeProcess, method: str, path: str, token: str | None = None, body: Any = None
) -> httpx.Response:
    headers = {"Authorization": f"Bearer {token or served.token('editor')}"}
    return httpx.request(method, f"{served.base_url}{path}", headers=headers, json=body, timeout=60)


def field(page: Page, key: str) -> Any:
    return page.locator(f'.field[data-path="{key}"]')


@pytest.fixture
def room(served: ServeProcess) -> Iterator[dict[str, Any]]:
    """A room of its own (canberra), so that applying a profile leaves `main` as it was."""
    room_id = f"ed-{uuid.uuid4().hex[:8]}"
    r = rest(served, "POST", "/api/rooms", body={"id": room_id, "profile": "canberra"})
    assert r.status_code == 201, r.text
    made = r.json()
    yield made
    token = _token(made["invites"]["editor"])
    assert rest(served, "DELETE", f"/api/rooms/{room_id}", token=token).status_code == 204


class EditorPage:
    """The page, and its WebSocket to the server as Playwright relays it (``to_page`` sends the
    page a message as if the server had)."""

    def __init__(self, page: Page) -> None:
        self.page = page
        self.sockets: list[WebSocketRoute] = []
        page.route_web_socket(re.compile(r"/ws/"), self._relay)

    def _relay(self, ws: WebSocketRoute) -> None:
        ws.connect_to_server()  # everything passes both ways, as without the route
        self.sockets.append(ws)

    def to_page(self, message: dict[str, Any]) -> None:
        self.sockets[-1].send(json.dumps(message))


@pytest.fixture
def editor_page(chromium: Browser, room: dict[str, Any]) -> Iterator[EditorPage]:
    """The editor page of the test's room; at the end, no console error but the refusals the
    test asked for."""
    context = new_context(chromium, 1280, 900)
    page = context.new_page()
    errors = PageErrors()
    errors.watch(page)
    editor = EditorPage(page)
    page.goto(room["invites"]["editor"])
    yield editor
    context.close()
    unexpected = [e for e in errors if not EXPECTED_REFUSAL.search(e)]
    assert not unexpected, "\n".join(unexpected)


def test_schema_form_validates_as_the_schema_says(
    open_page: OpenPage, served: ServeProcess
) -> None:
    page = open_page("editor")  # and the page loads without a console error
    page.wait_for_function("window.carillon && window.carillon.ready")
    schema = rest(served, "GET", "/api/profiles/schema").json()
    canberra = rest(served, "GET", "/api/profiles/canberra").json()
    result = page.evaluate(
        """async ([schema, doc]) => {
      const f = await import("/static/js/schema_form.js");
      const s = {
        type: "object", required: ["n", "kind"], additionalProperties: false,
        properties: {
          n: {type: "integer", minimum: 1, maximum: 9},
          x: {anyOf: [{type: "number", exclusiveMinimum: 0, exclusiveMaximum: 1}, {type: "null"}]},
          kind: {enum: ["forward", "return"], type: "string"},
          id: {type: "string", pattern: "^[a-z][a-z0-9-]*$"},
          pair: {type: "array", prefixItems: [{type: "number"}, {type: "number", minimum: 0}],
                 minItems: 2, maxItems: 2},
          ref: {$ref: "#/$defs/Pos"},
          map: {type: "object", additionalProperties: {type: "number", exclusiveMinimum: 0}},
        },
        $defs: {Pos: {type: "number", minimum: 0}},
      };
      const v = (value) => f.validate(s, s, value).map((e) => `${e.path.join(".")}: ${e.message}`);
      const bad = structuredClone(doc);
      bad.bells[3].clapper.ball_kg = -1;
      bad.defaults.spring.kind = "sideways";
      bad.acoustics.partials[0].ratio = "2";
      delete bad.name;
      const num = {type: "number", exclusiveMinimum: 0};
      const opt = {anyOf: [num, {type: "null"}]};
      return {
        ok: v({n: 3, kind: "forward"}),
        errors: v({n: 0, x: 1, kind: "sideways", id: "Bad Name", pair: [1, -2], ref: -1,
                   map: {a: 0}, extra: true}),
        missing: v({}),
        integer: v({n: 2.5, kind: "return"}),
        nulls: v({n: 1, kind: "return", x: null}),
        short: v({n: 1, kind: "return", pair: [1]}),
        profile: f.validate(schema, schema, doc).length,
        badProfile: f.validate(schema, schema, bad).map((e) => `${e.path.join(".")}: ${e.message}`),
        parsed: [
          f.parseText(s, num, "abc"), f.parseText(s, num, "-2"), f.parseText(s, num, " 1e3 "),
          f.parseText(s, opt, ""), f.parseText(s, num, "", {required: true}),
          f.parseText(s, {type: "integer"}, "2.5"), f.parseText(s, {type: "string"}, "F#3"),
          f.parseText(s, num, "Infinity"), f.parseText(s, num, "1e999"),
        ].map((r) => ("error" in r ? {error: r.error}
                                   : {value: r.value === undefined ? "unset" : r.value})),
        units: ["stiffness_n_per_m", "inertia_kg_m2", "tilt_rad", "preload_n", "t60_max_s",
                "damping_n_s_per_m", "exponent", "transposition_semitones"]
          .map((n) => f.unitOf(n).unit),
        labels: [f.labelOf("stiffness_n_per_m", {title: "Stiffness N Per M"}),
                 f.labelOf("t60_max_s", {title: "T60 Max S"}), f.labelOf("ball_kg", {})],
        server: f.errorsFromServer({status: 422, detail: "x",
          errors: [{loc: ["bell", 4, "spring", "preload_n"],
                    msg: "bell 4: spring.preload_n: Input should be greater than or equal to 0"},
                   {loc: ["acoustics", "partials", 0, "ratio"],
                    msg: "acoustics.partials.0.ratio: Input should be greater than 0"},
                   {loc: ["body", "as"], msg: "'as' is the new profile's name, a string"}]}),
        detailOnly: f.errorsFromServer({status: 422,
          detail: "p: bell 7: clapper.ball_kg: Input should be greater than 0; "
                  + "name: String should have at least 1 character; bell 8: note: missing; "
                  + "p: bell 9: contacts.bell.stiffness: too stiff (omega·dt = 5; at most 0.5)"}),
      };
    }""",
        [schema, canberra],
    )
    assert result["ok"] == []
    assert set(result["errors"]) == {
        "n: must be at least 1",
        "x: must be less than 1",
        'kind: must be one of "forward", "return"',
        "id: must match the pattern ^[a-z][a-z0-9-]*$",
        "pair.1: must be at least 0",
        "ref: must be at least 0",
        "map.a: must be greater than 0",
        'extra: "extra" is not a field here',
    }
    assert set(result["missing"]) == {"n: a value is required", "kind: a value is required"}
    assert result["integer"] == ["n: must be a whole number"]
    assert result["nulls"] == []
    assert result["short"] == ["pair: must have at least 2 items"]
    assert result["profile"] == 0  # the shipped profile is valid by its own schema
    assert set(result["badProfile"]) == {
        "bells.3.clapper.ball_kg: must be at least 0.01",
        'defaults.spring.kind: must be one of "forward", "return", "none"',
        "acoustics.partials.0.ratio: must be a number",
        "name: a value is required",
    }
    assert result["parsed"] == [
        {"error": '"abc" is not a number'},
        {"error": "must be greater than 0"},
        {"value": 1000},
        {"value": "unset"},
        {"error": "a value is required"},
        {"error": "must be a whole number"},
        {"value": "F#3"},
        {"error": '"Infinity" is not a number'},
        {"error": "1e999 is too large"},
    ]
    assert result["units"] == ["N/m", "kg·m²", "rad", "N", "s", "N·s/m", "", "semitones"]
    assert result["labels"] == ["Stiffness", "T60 max", "Ball"]
    assert result["server"] == [
        {
            "key": "bells.4.spring.preload_n",
            "message": "Input should be greater than or equal to 0",
        },
        {"key": "acoustics.partials.0.ratio", "message": "Input should be greater than 0"},
        {"key": "as", "message": "'as' is the new profile's name, a string"},
    ]
    assert result["detailOnly"] == [
        {"key": "bells.7.clapper.ball_kg", "message": "Input should be greater than 0"},
        {"key": "name", "message": "String should have at least 1 character"},
        {"key": "bells.8.note", "message": "missing"},
        {
            "key": "bells.9.contacts.bell.stiffness",
            "message": "too stiff (omega·dt = 5; at most 0.5)",
        },
    ]


def wait_curves(page: Page, after: int) -> None:
    page.wait_for_function(
        f"window.carillon.curveVersion > {after} && window.carillon.curves"
        f" && window.carillon.curves.bell === {BELL}"
    )


def test_editor_forks_refuses_saves_redraws_and_applies(
    editor_page: EditorPage, served: ServeProcess, room: dict[str, Any]
) -> None:
    name = f"ed-{uuid.uuid4().hex[:10]}"
    room_id = room["id"]
    page = editor_page.page
    page.wait_for_function("window.carillon && window.carillon.ready")
    simulated: list[tuple[str, dict[str, Any]]] = []  # (kind, body) of each simulation asked
    page.on(
        "request",
        lambda r: (
            simulated.append((r.url.rsplit("/", 1)[1], json.loads(r.post_data or "{}")))
            if "/simulate/" in r.url
            else None
        ),
    )
    expect(page.locator("#status")).to_contain_text(f"room {room_id}")
    assert page.evaluate("[carillon.profile, carillon.shipped]") == ["canberra", True]
    expect(page.locator("#save")).to_be_disabled()  # shipped: fork first

    # fork: names the server refuses are shown beside the name field
    for taken, message in (
        ("canberra", "already a shipped profile"),
        ("con", "not one of"),
        ("Bad Name", "lowercase letters, digits"),
    ):
        page.fill("#fork-as", taken)
        page.click("#fork")
        expect(page.locator("#fork-error")).to_contain_text(message)
    page.fill("#fork-as", name)
    page.fill("#fork-title", "Editor test carillon")
    page.click("#fork")
    page.wait_for_function(f"carillon.profile === {json.dumps(name)} && !carillon.shipped")
    assert rest(served, "GET", f"/api/profiles/{name}").json()["name"] == "Editor test carillon"

    version = page.evaluate("carillon.curveVersion")
    page.select_option("#bell-select", str(BELL))
    wait_curves(page, version)
    assert rest(served, "GET", f"/api/profiles/{name}/versions").json() == []

    # a bad value: its error beside its field, nothing saved
    mass = field(page, f"bells.{BELL}.clapper.ball_kg")
    expect(mass.locator("label")).to_have_text("Ball")  # the schema's title, less its unit
    expect(mass.locator(".unit")).to_have_text("kg")
    expect(field(page, f"bells.{BELL}.clapper.rod_kg").locator(".help")).to_have_text(
        "upper rod, uniform from the pivot to the ball"
    )  # the schema's description
    for text, message in (("-2", "must be at least 0.01"), ("abc", '"abc" is not a number')):
        mass.locator("input").fill(text)
        expect(mass.locator(".error-text")).to_have_text(message)
    assert (
        page.evaluate(f"carillon.errors['bells.{BELL}.clapper.ball_kg']") == '"abc" is not a number'
    )
    page.click("#save")
    expect(page.locator("#save-status")).to_contain_text("not saved: fix the 1 error first")
    assert rest(served, "GET", f"/api/profiles/{name}/versions").json() == []
    original_mass = rest(served, "GET", f"/api/profiles/{name}").json()["bells"][BELL - 1][
        "clapper"
    ]["ball_kg"]
    mass.locator("input").fill(str(original_mass))
    expect(mass.locator(".error-text")).to_have_text("")

    # values past their physical range (issue 18 item 1): refused where they are typed
    past = {
        "spring.stiffness_n_per_m": ("1e30", "must be at most 1000000"),
        "weight_kg": ("999999999999", "must be at most 40000"),
    }
    typed_before = {}
    for key, (text, message) in past.items():
        box = field(page, f"bells.{BELL}.{key}")
        typed_before[key] = box.locator("input").input_value()
        box.locator("input").fill(text)
        expect(box.locator(".error-text")).to_have_text(message)
    page.click("#save")
    expect(page.locator("#save-status")).to_contain_text("not saved: fix the 2 errors first")
    assert rest(served, "GET", f"/api/profiles/{name}/versions").json() == []
    for key, text in typed_before.items():
        box = field(page, f"bells.{BELL}.{key}")
        box.locator("input").fill(text)
        expect(box.locator(".error-text")).to_have_text("")

    # a value the schema allows and the server refuses: its message beside the field too
    stiff = field(page, f"bells.{BELL}.contacts.bell.stiffness")
    before = stiff.locator("input").input_value()
    stiff.locator("input").fill("1e13")  # in its physical range, too stiff for the step
    expect(stiff.locator(".error-text")).to_contain_text("too stiff for the fixed")
    page.click("#save")
    expect(page.locator("#save-status")).to_contain_text("not saved")
    expect(stiff.locator(".error-text")).to_contain_text("too stiff for the fixed")
    assert rest(served, "GET", f"/api/profiles/{name}/versions").json() == []
    version, strikes = page.evaluate("[carillon.curveVersion, carillon.strikeVersion]")
    stiff.locator("input").fill(before)
    stiff.locator("input").press("Tab")
    wait_curves(page, version)
    page.wait_for_function(f"carillon.strikeVersion > {strikes}")
    expect(stiff.locator(".error-text")).to_have_text("")
    assert page.evaluate("Object.keys(carillon.errors)") == []

    # a good value (an inherited one: the defaults' friction growth): the curves redraw
    growth = field(page, f"bells.{BELL}.friction.growth_n_per_rad")
    expect(growth).to_have_class("field inherited")
    version, strikes = page.evaluate("[carillon.curveVersion, carillon.strikeVersion]")
    growth.locator("input").fill("20")  # typed: the force curve and free motion only
    wait_curves(page, version)
    assert page.evaluate("carillon.strikeVersion") == strikes
    assert [k for k, body in simulated if body["changes"] == GOOD] == ["static", "free"]
    growth.locator("input").press("Tab")  # committed: now the strike simulation runs
    page.wait_for_function(f"carillon.strikeVersion > {strikes}")
    assert [k for k, body in simulated if body["changes"] == GOOD] == ["static", "free", "strike"]
    expect(growth).not_to_have_class("field inherited")
    differs = page.evaluate("""() => {
      const {edited, original} = carillon.curves.static;
      const free = carillon.curves.free;
      const gap = (a, b) => Math.max(...a.map((v, i) => Math.abs(v - b[i])));
      return [gap(edited.down_n, original.down_n), gap(edited.up_n, original.up_n),
              gap(free.edited.tip_m.slice(0, 50), free.original.tip_m.slice(0, 50))];
    }""")
    assert differs[0] > 0.5 and differs[1] > 0.5, differs  # friction widens the loop
    assert differs[2] > 0, differs
    sent = [body["changes"] for _, body in simulated if body.get("bell") == BELL]
    assert sent and sent[-1] == GOOD
    assert not any(
        bad in json.dumps(c)
        for c in sent  # never sent
        for bad in ("-2", "abc", "1e+30", "999999999999")
    )

    # save: the document before becomes version 1; the stored document has the value
    page.click("#save")
    page.wait_for_function("carillon.versions.length === 1 && !carillon.dirty")
    expect(page.locator("#save-status")).to_contain_text("saved at")
    expect(page.locator("#versions li[data-version='1']")).to_contain_text("version 1")
    versions = rest(served, "GET", f"/api/profiles/{name}/versions").json()
    assert [v["version"] for v in versions] == [1]
    now = rest(served, "GET", f"/api/profiles/{name}").json()
    assert now["bells"][BELL - 1]["friction"]["growth_n_per_rad"] == 20
    old = rest(served, "GET", f"/api/profiles/{name}/versions/1").json()
    assert "growth_n_per_rad" not in old["bells"][BELL - 1].get("friction", {})

    # apply to the room: the room's profile_applied message is shown
    page.click("#apply")
    page.wait_for_function(f"carillon.applied && carillon.applied.profile === {json.dumps(name)}")
    expect(page.locator("#apply-status")).to_contain_text(f"room {room_id} now plays {name}")
    expect(page.locator("#apply-status")).to_contain_text("live")
    assert (
        rest(
            served, "GET", f"/api/rooms/{room_id}", token=_token(room["invites"]["editor"])
        ).json()["profile"]
        == name
    )

    # a bell clicked in the 3D view: the server's select message opens it
    version = page.evaluate("carillon.curveVersion")
    editor_page.to_page({"type": "select", "bell": 12, "t": None})
    page.wait_for_function(
        f"carillon.bell === 12 && carillon.curveVersion > {version} && carillon.curves.bell === 12"
    )
    expect(page.locator("#bell-select")).to_have_value("12")
    expect(page.locator("#bell-note")).to_have_text("bell 12 selected in the 3D view")
    editor_page.to_page({"type": "select", "bell": 99, "t": None})
    expect(page.locator("#bell-note")).to_have_text(f"bell 99 is not in profile {name}")
    assert page.evaluate("carillon.bell") == 12
    assert rest(served, "DELETE", f"/api/profiles/{name}").status_code == 200


def _token(invite: str) -> str:
    return invite.split("token=", 1)[1]
