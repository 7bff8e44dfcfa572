"""Trust (issue 6, part 4), against the whole app served in this process with its engine child
and viser (``tests/server/inprocess.py``): bad tokens refused on every route and stream (viser's
relay included), revocation (closing open streams, kept across a restart), roles that cannot
climb, other origins kept out, REST rate limits (on a stopped clock: a burst is refused by
count), loopback-only sockets. A real ``carillon serve`` where only a process shows it: the
restart's second server, asked for all interfaces (its warning, what it binds, the revocations it
read from disk). A damaged revocation list stops the command with status 2: ``main`` in this
process, as ``python -m server serve`` would run it.

Already elsewhere, not repeated here: the WebSocket token bucket and the flooding cut-off
(test_rooms_inprocess.py ``test_flooding_...``), a performer's new room carrying no editor
invite (test_rooms_inprocess.py ``test_a_second_room_...``), the relay dropping a share request
and closing on malformed or oversized frames (test_viser_relay.py).
"""

from __future__ import annotations

import gc
import json
import os
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from server.app import messages as M
from server.app.auth import Authority
from server.app.ratelimit import COSTLY, GENERAL, RestLimiter
from server.cli import main
from server.tools.serve_process import ServeProcess

from .inprocess import Site, serve, serve_with_engine
from .serving import SECRET, tracebacks
from .test_scene import VISER_SUBPROTOCOL
from .wsclient import Peer

Server = Site | ServeProcess  # the module's site, or the restart's real second server
# one client for the module's single requests: a client of its own per request costs tens of ms
# (its TLS setup); closed at the module's end (closing_the_client)
HTTP = httpx.Client(timeout=30)

SIGNER = Authority(SECRET, 3600)  # the server's own secret: tokens it will take as its own
PARAMS = {"room": "main", "name": "canberra", "n": "1", "kind": "static", "rec_id": "1"}
PUBLIC = {"/view/{room}/{asset}"}  # viser's own static files
PAGES = ["/play/{room}", "/teach/{room}", "/listen/{room}", "/edit/{room}"]
# every REST write, and who may make it (a new write route fails test_roles_... until added)
WRITERS = {
    ("POST", "/api/rooms"): {"performer", "editor"},
    ("DELETE", "/api/rooms/{room}"): {"performer", "editor"},
    ("POST", "/api/rooms/{room}/invites/revoke"): {"performer", "editor"},
    ("POST", "/api/rooms/{room}/profile"): {"editor"},
    ("POST", "/api/rooms/{room}/recording"): {"performer", "teacher"},
    ("POST", "/api/rooms/{room}/performances"): {"performer", "editor"},
    ("DELETE", "/api/rooms/{room}/performances"): {"performer", "editor"},
    ("PUT", "/api/profiles/{name}"): {"editor"},
    ("PATCH", "/api/profiles/{name}"): {"editor"},
    ("DELETE", "/api/profiles/{name}"): {"editor"},
    ("POST", "/api/profiles/{name}/fork"): {"editor"},
    ("POST", "/api/profiles/{name}/simulate/{kind}"): {"editor"},
    ("DELETE", "/api/recordings/{rec_id}"): {"performer", "teacher"},
    ("POST", "/api/recordings/{rec_id}/replay"): {"performer", "teacher"},
}


def bearer(token: str, origin: str | None = None) -> dict[str, str]:
    headers = {"Authorization": f"Bearer {token}"}
    if origin is not None:
        headers["Origin"] = origin
    return headers


@pytest.fixture(scope="module", autouse=True)
def closing_the_client() -> Iterator[None]:
    yield
    HTTP.close()


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    """The app in this process, as ``carillon serve --no-realtime`` runs it: the default room's
    engine child (ready before the first test), viser, this suite's secret. At the end it has
    logged no error and no traceback, and its engine never exited."""
    with serve_with_engine(tmp_path_factory.mktemp("trust"), secret=SECRET, viser=True) as s:
        yield s


def routes(s: Site) -> list[tuple[str, str]]:
    """(method, path template) of every route: the OpenAPI document's and the pages."""
    doc = HTTP.get(f"{s.base_url}/api/openapi.json").json()
    found = [(m.upper(), p) for p, ops in doc["paths"].items() for m in ops if p not in PUBLIC]
    return found + [("GET", p) for p in PAGES]


def fill(template: str) -> str:
    return template.format(**PARAMS)


def call(
    client: httpx.Client, method: str, template: str, headers: dict[str, str]
) -> httpx.Response:
    body: dict[str, object] | None = {} if method in ("POST", "PUT", "PATCH") else None
    return client.request(method, fill(template), json=body, headers=headers)


def revoke(s: Server, by: str, **body: str) -> httpx.Response:
    return HTTP.post(f"{s.base_url}/api/rooms/main/invites/revoke", json=body, headers=bearer(by))


class Stream:
    """One WebSocket (``/ws`` or viser's relay), read on demand until it closes."""

    def __init__(self, url: str, origin: str | None, viser: bool = False) -> None:
        self.ws: ClientConnection = connect(
            url,
            origin=origin,  # type: ignore[arg-type]
            open_timeout=10,
            max_size=None,
            subprotocols=[VISER_SUBPROTOCOL] if viser else None,
        )
        self.received = 0

    def closed(self, timeout_s: float = 10.0) -> tuple[int | None, str | None]:
        """Read until the server closes; its code and reason (None, None on time out)."""
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
                self.received += 1
        except ConnectionClosed:
            return self.ws.close_code, self.ws.close_reason
        except TimeoutError:
            pass
        return None, None

    def close(self) -> None:
        self.ws.close()


def ws_url(s: Server, token: str, relay: bool = False, room: str = "main") -> str:
    host = s.base_url.removeprefix("http://")
    path = f"/view/{room}/ws" if relay else f"/ws/{room}"
    return f"ws://{host}{path}?token={token}"


# -- tokens -------------------------------------------------------------------------------------


def bad_tokens(s: Site) -> dict[str, tuple[str, int, str]]:
    """Each kind of bad editor token of room main: (token, status, what the reason says)."""
    revoked = SIGNER.issue("editor", "main")
    r = revoke(s, s.token("editor"), token=revoked)
    assert r.status_code == 200, r.text
    return {
        "none": ("", 401, "no token"),
        "forged": (
            Authority("not-this-servers-secret", 3600).issue("editor", "main"),
            401,
            "not one this server signed",
        ),
        "expired": (SIGNER.issue("editor", "main", ttl_s=-1), 401, "expired"),
        "revoked": (revoked, 401, "revoked"),
    }


def test_bad_tokens_are_refused_on_every_route(site: Site) -> None:
    found = routes(site)
    assert len(found) >= 28 and ("GET", "/view/{room}/") in found
    tried = 0
    with httpx.Client(base_url=site.base_url) as client:
        for case, (token, status, why) in bad_tokens(site).items():
            for method, template in found:
                r = call(client, method, template, bearer(token) if token else {})
                tried += 1
                assert r.status_code == status, (case, method, template, r.text)
                assert why in r.json()["detail"], (case, method, template, r.text)
                # ?token= (a page's link) is refused just as the header is
                if token and method == "GET":
                    r = client.get(fill(template), params={"token": token})
                    assert r.status_code == status, (case, template, r.text)
    assert tried == 4 * len(found)
    # the server's own tokens still work: the refusals were for the tokens, not the routes
    ok = HTTP.get(f"{site.base_url}/api/rooms/main", headers=bearer(site.token("editor")))
    assert ok.status_code == 200


def test_another_rooms_token_is_refused_on_every_route_of_this_room(site: Site) -> None:
    scoped = [(m, p) for m, p in routes(site) if "{room}" in p]
    assert len(scoped) >= 12
    with httpx.Client(base_url=site.base_url) as client:
        for role in M.ROLES:
            token = SIGNER.issue(role, "elsewhere")
            for method, template in scoped:
                r = call(client, method, template, bearer(token))
                assert r.status_code == 403, (role, method, template, r.text)
                detail = r.json()["detail"]
                assert "room 'elsewhere'" in detail or f"a {role} may not" in detail, detail
        # with the right role, the reason is the room
        r = client.get("/api/rooms/main", headers=bearer(SIGNER.issue("listener", "elsewhere")))
        assert r.json()["detail"] == "the token is for room 'elsewhere', not 'main'"


@pytest.mark.parametrize("relay", [False, True], ids=["ws", "viser-relay"])
@pytest.mark.parametrize("case", ["forged", "expired", "revoked", "other_room"])
def test_bad_tokens_are_refused_by_the_streams(site: Site, case: str, relay: bool) -> None:
    if case == "revoked":
        token = SIGNER.issue("listener", "main")
        assert revoke(site, site.token("performer"), token=token).status_code == 200
        code, why = 4401, "revoked"
    else:
        token, code, why = {
            "forged": (
                Authority("not-this-servers-secret", 60).issue("listener", "main"),
                4401,
                "not one this server signed",
            ),
            "expired": (SIGNER.issue("listener", "main", ttl_s=-1), 4401, "expired"),
            "other_room": (SIGNER.issue("listener", "elsewhere"), 4403, "room 'elsewhere'"),
        }[case]
    stream = Stream(ws_url(site, token, relay), site.origin, viser=relay)
    try:
        got, reason = stream.closed()
        assert got == code and reason is not None and why in reason
        assert stream.received == 0  # not a byte of the room before the refusal
    finally:
        stream.close()


# -- revocation ---------------------------------------------------------------------------------


def test_revoking_an_invite_closes_its_streams_and_refuses_it_everywhere(
    site: Site,
) -> None:
    link = HTTP.get(
        f"{site.base_url}/api/rooms/main/invites/listener",
        headers=bearer(site.token("teacher")),
    ).json()["listener"]
    token = link.split("token=")[1]
    other = SIGNER.issue("listener", "main")  # another invite of the same room: untouched
    listener, bystander = (
        Peer(ws_url(site, token), site.origin),
        Peer(ws_url(site, other), site.origin),
    )
    view = Stream(ws_url(site, token, relay=True), site.origin, viser=True)
    try:
        listener.wait_for("welcome")
        bystander.wait_for("welcome")
        assert view.ws.recv(timeout=15)  # the relay is open: viser's first message came through
        r = revoke(site, site.token("performer"), token=token)
        assert r.status_code == 200, r.text
        answer = r.json()
        assert answer["role"] == "listener" and answer["closed"] == 2 and not answer["already"]
        assert listener.wait_closed() == 4401 and listener.close_reason is not None
        assert "revoked" in listener.close_reason
        assert view.closed(15.0) == (4401, "the token has been revoked")
        bystander.round_trip()  # the other invite plays on
        assert HTTP.get(link).status_code == 401
        assert (
            HTTP.get(f"{site.base_url}/api/rooms/main", headers=bearer(token)).json()["detail"]
            == "the token has been revoked"
        )
        again = Peer(ws_url(site, token), site.origin)
        assert again.wait_closed() == 4401 and again.messages == []
        again.close()
        # revoking again is harmless and says so
        assert revoke(site, site.token("performer"), token=token).json()["already"]
    finally:
        listener.close()
        bystander.close()
        view.close()


def test_who_may_revoke_what(site: Site, tmp_path: Path) -> None:
    data = Path(site.settings.data_dir)
    kept = data / "revoked.json"
    revoke(site, site.token("editor"), id="warm-up-entry")  # so the file exists
    before = kept.read_bytes()
    victim = SIGNER.issue("teacher", "main")
    refused = [
        (site.token("listener"), {"token": victim}, 403, "a listener may not"),
        (site.token("teacher"), {"token": victim}, 403, "a teacher may not"),
        (
            site.token("performer"),
            {"token": SIGNER.issue("editor", "main")},
            403,
            "may not revoke an editor's",
        ),
        (site.token("performer"), {"id": "abc"}, 403, "only an editor may revoke by id"),
        (
            site.token("editor"),
            {"token": SIGNER.issue("listener", "elsewhere")},
            403,
            "for room 'elsewhere'",
        ),
        (site.token("editor"), {"token": "not.a.token"}, 422, "token: the token is not one"),
        (site.token("editor"), {"token": victim, "id": "abc"}, 422, "one of them"),
        (site.token("editor"), {}, 422, "one of them"),
        (site.token("editor"), {"id": "../../etc"}, 422, "id"),
        (SIGNER.issue("performer", "elsewhere"), {"token": victim}, 403, "room 'elsewhere'"),
    ]
    for by, body, status, why in refused:
        r = revoke(site, by, **body)
        assert r.status_code == status, (body, r.text)
        assert why in json.dumps(r.json()), (body, r.text)
    assert kept.read_bytes() == before  # nothing written when refused
    # the victim still works; a performer may revoke it by its token, an editor by its id
    assert HTTP.get(f"{site.base_url}/api/rooms/main", headers=bearer(victim)).is_success
    victim_id = SIGNER.claims(victim).token_id
    r = revoke(site, site.token("editor"), id=victim_id)
    assert r.status_code == 200 and r.json() == {
        "revoked": victim_id,
        "role": None,
        "room": "main",
        "already": False,
        "closed": 0,
    }
    assert HTTP.get(f"{site.base_url}/api/rooms/main", headers=bearer(victim)).status_code == 401
    assert SIGNER.claims(victim).key in json.loads(kept.read_text())["revoked"]
    assert not [p for p in data.iterdir() if p.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def restarted(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[ServeProcess, str, str, Path]]:
    """A server (the app in this process, without an engine: a REST call is all it is asked)
    that revoked one of two invites and stopped, then the same data directory and secret served
    again by a real ``carillon serve``, this time asked for all interfaces (``--host 0.0.0.0``,
    viser on): the server, the revoked token, the other one, the data directory. A process,
    because what it prints and binds for ``--host`` is the command's; at the end its stderr
    holds no traceback."""
    data = tmp_path_factory.mktemp("restart")
    revoked, kept = SIGNER.issue("performer", "main"), SIGNER.issue("performer", "main")
    with serve(data, secret=SECRET) as first:
        assert revoke(first, first.token("editor"), token=revoked).status_code == 200
        assert not first.complaints(), first.complaints()
    with ServeProcess(data, "--no-realtime", "--host", "0.0.0.0", secret=SECRET) as again:
        yield again, revoked, kept, data
    assert not tracebacks(again), again.stderr_lines[-40:]


def test_revocations_survive_a_restart_with_the_same_secret(
    restarted: tuple[ServeProcess, str, str, Path],
) -> None:
    s, revoked, kept, data = restarted
    doc = json.loads((data / "revoked.json").read_text())
    assert doc["version"] == 1 and SIGNER.claims(revoked).key in doc["revoked"]
    r = HTTP.get(f"{s.base_url}/api/rooms/main", headers=bearer(revoked))
    assert r.status_code == 401 and r.json()["detail"] == "the token has been revoked"
    for relay in (False, True):
        stream = Stream(ws_url(s, revoked, relay), s.origin, viser=relay)
        try:
            assert stream.closed() == (4401, "the token has been revoked")
        finally:
            stream.close()
    assert HTTP.get(f"{s.base_url}/api/rooms/main", headers=bearer(kept)).is_success


def test_a_damaged_revocation_list_stops_the_server_saying_which_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Failing to start beats silently forgetting revocations. The command itself, in this
    process (``main``, as ``python -m server`` runs it): it stops before serving anything, and
    closes the socket it had bound (no ResourceWarning for it)."""
    (tmp_path / "revoked.json").write_text('{"version": 1, "revoked": [')
    monkeypatch.setenv("CARILLON_SECRET", SECRET)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        status = main(["serve", "--port", "0", "--no-viser", "--data-dir", str(tmp_path)])
        gc.collect()
    out, err = capsys.readouterr()
    assert status == 2, err
    assert "revoked.json: cannot read the revoked tokens" in err
    assert "Traceback" not in err and out == ""
    assert [str(w.message) for w in caught if issubclass(w.category, ResourceWarning)] == []


# -- roles --------------------------------------------------------------------------------------


def replying_to(kind: str) -> Callable[[dict[str, Any]], bool]:
    return lambda m: bool(m.get("in_reply_to") == kind)


def test_no_role_may_send_a_message_outside_its_permissions(site: Site) -> None:
    before = HTTP.get(
        f"{site.base_url}/api/rooms/main", headers=bearer(site.token("listener"))
    ).json()
    tried = 0
    for role in M.ROLES:
        p = site.peer(role)
        try:
            assert p.wait_for("welcome")["may_send"] == list(M.PERMISSIONS[role])
            for kind in M.CLIENT_TYPES:
                if kind in M.PERMISSIONS[role]:
                    continue
                # a well-formed message of the kind: refused for the role, not the shape
                p.send(
                    {
                        "type": kind,
                        "bell": 4,
                        "action": "start",
                        "force_n": 50.0,
                        "peak_n": 40.0,
                        "press_s": 0.1,
                        "key": 60,
                        "velocity": 100,
                        "kind": "tick",
                    }
                )
                err = p.wait_for("error", replying_to(kind))
                assert f"a {role} may not send '{kind}'" in err["message"]
                tried += 1
            p.round_trip()
        finally:
            p.close()
    assert tried == sum(len(M.CLIENT_TYPES) - len(M.PERMISSIONS[r]) for r in M.ROLES) >= 14
    after = HTTP.get(
        f"{site.base_url}/api/rooms/main", headers=bearer(site.token("listener"))
    ).json()
    assert after["strikes"] == before["strikes"] and after["recording"] is None


def test_roles_without_a_write_are_refused_it(site: Site) -> None:
    found = {(m, p) for m, p in routes(site) if m != "GET"}
    assert found == set(WRITERS), found ^ set(WRITERS)
    tried = 0
    with httpx.Client(base_url=site.base_url) as client:
        for (method, template), allowed in WRITERS.items():
            for role in set(M.ROLES) - allowed:
                r = call(client, method, template, bearer(SIGNER.issue(role, "main")))
                assert r.status_code == 403, (role, method, template, r.text)
                assert f"a {role} may not do this" in r.json()["detail"]
                tried += 1
        assert tried == sum(len(M.ROLES) - len(a) for a in WRITERS.values()) >= 25
        # a listener gets no invites at all; a teacher only a listener's
        for role, status in (("listener", 403), ("teacher", 200)):
            r = client.get("/api/rooms/main/invites/listener", headers=bearer(site.token(role)))
            assert r.status_code == status
        assert set(r.json()) == {"listener"}
        r = client.post(
            "/api/rooms",
            json={"id": "climb", "profile": "canberra"},
            headers=bearer(site.token("listener")),
        )
        assert r.status_code == 403
        rooms = client.get("/api/rooms", headers=bearer(site.token("listener"))).json()
        assert "climb" not in {room["id"] for room in rooms}


# -- other origins ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "origin",
    [
        "http://evil.example",
        "null",
        "http://127.0.0.1.evil.example",
        "https://127.0.0.1:{port}",
        "http://127.0.0.1:1",
    ],
)
def test_pages_of_other_origins_cannot_open_the_streams_nor_write(site: Site, origin: str) -> None:
    origin = origin.format(port=site.base_url.rsplit(":", 1)[1])
    for relay in (False, True):
        stream = Stream(ws_url(site, site.token("performer"), relay), origin, viser=relay)
        try:
            code, reason = stream.closed()
            assert code == 4403 and reason is not None and "origin" in reason
            assert stream.received == 0
        finally:
            stream.close()
    with httpx.Client(base_url=site.base_url) as client:
        for (method, template), allowed in WRITERS.items():
            role = sorted(allowed)[0]
            r = call(client, method, template, bearer(site.token(role), origin))
            assert r.status_code == 403, (method, template, r.text)
            assert f"origin {origin!r} may not use this server" == r.json()["detail"]
            assert "access-control-allow-origin" not in r.headers
        # nothing happened: no recording, no new room
        r = client.post(
            "/api/rooms/main/recording",
            json={"action": "start"},
            headers=bearer(site.token("performer"), origin),
        )
        assert r.status_code == 403
        room = client.get("/api/rooms/main", headers=bearer(site.token("listener"))).json()
        assert room["recording"] is None
        # a CORS preflight is granted nothing
        pre = client.options(
            "/api/rooms",
            headers={
                "Origin": origin,
                "Access-Control-Request-Method": "POST",
                "Access-Control-Request-Headers": "authorization,content-type",
            },
        )
        assert not any(h.startswith("access-control-allow") for h in pre.headers), pre.headers
        assert pre.status_code >= 400


def test_this_servers_own_origins_may(site: Site) -> None:
    port = site.base_url.rsplit(":", 1)[1]
    for origin in (site.origin, f"http://localhost:{port}"):
        p = Peer(site.ws_url(site.token("listener")), origin)
        try:
            p.wait_for("welcome")
        finally:
            p.close()
        r = HTTP.get(
            f"{site.base_url}/api/rooms/main", headers=bearer(site.token("listener"), origin)
        )
        assert r.status_code == 200


# -- rate limits --------------------------------------------------------------------------------


class StoppedClock:
    """The REST limiter's time, moved only by the test: what a burst is refused by is its count,
    not how fast this machine sent it."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def stopped(site: Site) -> Iterator[StoppedClock]:
    """The app's own limiter (its rates and bursts) on a stopped clock, for one test; then the
    one it had again."""
    clock = StoppedClock()
    before = site.app.state.limiter
    site.call(lambda: setattr(site.app.state, "limiter", RestLimiter(clock=clock)))
    yield clock
    site.call(lambda: setattr(site.app.state, "limiter", before))


def _hammer(
    client: httpx.Client, method: str, path: str, token: str, n: int
) -> list[httpx.Response]:
    return [
        client.request(method, path, headers=bearer(token), json={} if method == "POST" else None)
        for _ in range(n)
    ]


def test_rest_rate_limit_holds_per_token(site: Site, stopped: StoppedClock) -> None:
    rate, burst = GENERAL
    token, other = SIGNER.issue("listener", "main"), SIGNER.issue("listener", "main")
    with httpx.Client(base_url=site.base_url) as client:
        answers = _hammer(client, "GET", "/api/rooms/main", token, burst + 20)
        codes = [r.status_code for r in answers]
        assert codes == [200] * burst + [429] * 20, codes  # the burst, then nothing
        first = answers[burst]
        assert first.headers["retry-after"] == "1"  # 1/rate s, in whole seconds
        assert first.json()["detail"].startswith(f"rate limit: at most {rate:g} requests")
        # another token (another browser) is untouched
        assert client.get("/api/rooms/main", headers=bearer(other)).status_code == 200
        # the bucket refills at the rate: 1.5 tokens' time later, one more request and no more
        stopped.now += 1.5 / rate
        codes = [r.status_code for r in _hammer(client, "GET", "/api/rooms/main", token, 3)]
        assert codes == [200, 429, 429], codes
    assert site.alive()


def test_costly_routes_have_a_tighter_bucket(site: Site, stopped: StoppedClock) -> None:
    rate, burst = COSTLY
    token = SIGNER.issue("editor", "main")
    with httpx.Client(base_url=site.base_url) as client:
        # an unknown kind is refused quickly (404) after the bucket: the bucket is what is tested
        answers = _hammer(
            client, "POST", "/api/profiles/canberra/simulate/nonsense", token, burst + 20
        )
        codes = [r.status_code for r in answers]
        assert set(codes[:burst]) <= {404, 422} and codes[burst:] == [429] * 20, codes
        assert "costly requests" in answers[burst].json()["detail"]
        # the general bucket of the same token is not spent: reads go on
        assert client.get("/api/profiles", headers=bearer(token)).status_code == 200
        stopped.now += 1.5 / rate  # and the costly one refills at its own rate: one more
        again = _hammer(client, "POST", "/api/profiles/canberra/simulate/nonsense", token, 2)
        codes = [r.status_code for r in again]
        assert codes[0] in {404, 422} and codes[1] == 429, codes


def test_a_page_load_at_browser_pace_is_never_limited(site: Site) -> None:
    """What an editor's page does on opening and through a few edits (editor.js): nowhere
    near a limit."""
    token = SIGNER.issue("editor", "main")
    session = [
        "/edit/main",
        "/api/rooms/main",
        "/api/rooms/main/sound",
        "/api/profiles",
        "/api/profiles/schema",
        "/api/profiles/canberra",
        "/api/recordings",
        "/api/profiles/canberra/versions",
    ] * 3
    with httpx.Client(base_url=site.base_url, timeout=60) as client:
        for path in session:
            assert client.get(path, headers=bearer(token)).status_code == 200, path
        for _ in range(3):  # each edit: two curves and a strike
            for kind in ("static", "free", "strike"):
                r = client.post(
                    f"/api/profiles/canberra/simulate/{kind}",
                    json={"bell": 4, "changes": {}, "compare": True},
                    headers=bearer(token),
                )
                assert r.status_code == 200, r.text


# -- sockets ------------------------------------------------------------------------------------


def _family(pid: int) -> list[int]:
    """``pid`` and all its descendants (by the parent in each ``/proc/N/stat``)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        found.append(p)
        todo.extend(c for c, parent in parents.items() if parent == p)
    return found


def _decode(hex_addr: str) -> str:
    addr, port = hex_addr.split(":")
    raw = bytes.fromhex(addr)
    if len(raw) == 4:
        ip = ".".join(str(b) for b in reversed(raw))
    else:  # four little-endian 32-bit words
        words = [raw[i : i + 4][::-1] for i in range(0, 16, 4)]
        import ipaddress

        ip = str(ipaddress.IPv6Address(b"".join(words)))
    return f"{ip}:{int(port, 16)}"


def listening(pids: Iterable[int]) -> dict[int, set[str]]:
    """Each process's listening TCP sockets and bound-but-unconnected UDP ones, by address."""
    table: dict[str, str] = {}
    for name, wanted in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):
        with open(f"/proc/net/{name}") as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                remote_port = int(cols[2].split(":")[1], 16)
                if cols[3] == wanted and (name.startswith("tcp") or remote_port == 0):
                    table[cols[9]] = _decode(cols[1])
    found: dict[int, set[str]] = {}
    for p in pids:
        inodes = set()
        for fd in Path(f"/proc/{p}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        found[p] = {table[i] for i in inodes if i in table}
    return found


def _loopback(addr: str) -> bool:
    host = addr.rsplit(":", 1)[0]
    return host.startswith("127.") or host == "::1"


def test_nothing_listens_beyond_loopback(site: Site) -> None:
    """The app's process (this one: the app's socket is made by ``carillon serve``'s
    ``listening_socket`` for the default host) and its engine child's family."""
    port = int(site.base_url.rsplit(":", 1)[1])
    room = site.room()
    engine = room.engine_link.process
    assert engine is not None and engine.pid is not None
    sockets = listening([os.getpid(), *_family(engine.pid)])
    everything = set().union(*sockets.values())
    assert room.scene is not None
    own = {f"127.0.0.1:{p}" for p in (port, room.link.port, room.scene.port)}
    assert own <= everything, (own, sockets)  # the app, the engine's link, viser
    assert len(sockets) >= 2
    assert all(_loopback(a) for a in everything), sockets


def test_asked_for_all_interfaces_only_the_app_binds_there_with_a_warning(
    restarted: tuple[ServeProcess, str, str, Path],
) -> None:
    s = restarted[0]
    port = int(s.base_url.rsplit(":", 1)[1])
    sockets = listening(_family(s.proc.pid))
    everything = set().union(*sockets.values())
    assert {a for a in everything if not _loopback(a)} == {f"0.0.0.0:{port}"}, sockets
    assert len(everything) >= 3
    warned = [line for line in s.stderr_lines if "warning" in line]
    assert warned and "TLS" in warned[0] and "0.0.0.0" in warned[0]
