"""What a cluster's processes share besides the rooms' strikes (``server.app.cluster``:
``revocations``, ``registry``, ``limits``), with a real ``redis-server`` and two apps in this
process (``tests/server/inprocess.py``): an invite revoked on one process is refused on the
other at once, and the other's connections of it are closed as the first's are; a room created
by REST on one opens on the other (its invites verify there, its strikes are heard there) and
closes there when it is deleted; the REST rate limit is one allowance across the processes."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
import redis.asyncio as aioredis
from fastapi import HTTPException
from starlette.requests import Request

from server.app.auth import Authority, Principal
from server.app.cluster.keys import RoomKeys
from server.app.cluster.limits import SharedLimiter
from server.app.cluster.registry import ROOMS
from server.app.cluster.revocations import REVOKED
from server.app.ratelimit import GENERAL
from server.tools.serve_process import ServeProcess

from .inprocess import Site, engine_strike, serve
from .redis_server import free_port
from .serving import SECRET, tracebacks
from .test_cluster import eventually, shared, strike_seqs
from .wsclient import Peer

HTTP = httpx.Client(timeout=30)


@pytest.fixture(scope="module", autouse=True)
def closing_the_client() -> Iterator[None]:
    yield
    HTTP.close()


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def revoke(site: Site, by: str, room: str = "main", **body: str) -> httpx.Response:
    return HTTP.post(
        f"{site.base_url}/api/rooms/{room}/invites/revoke", json=body, headers=bearer(by)
    )


def test_a_token_revoked_on_one_process_is_refused_on_the_other(
    tmp_path: Path, redis_url: str
) -> None:
    with (
        serve(tmp_path / "a", **shared(redis_url)) as a,
        serve(tmp_path / "b", **shared(redis_url)) as b,
    ):
        token, other = a.token("listener"), a.token("listener")  # a's invites, good on b too
        on_a, on_b, bystander = (
            a.peer("listener", token=token),
            b.peer("listener", token=token),
            b.peer("listener", token=other),
        )
        try:
            for p in (on_a, on_b, bystander):
                p.wait_for("welcome")
            r = revoke(a, a.token("performer"), token=token)
            assert r.status_code == 200, r.text
            assert r.json()["closed"] == 1 and not r.json()["already"]  # a's own connection
            # b's connection of it is closed as a's was (before anything asks b of the token)
            assert on_a.wait_closed() == 4401 and on_b.wait_closed() == 4401
            assert on_a.close_reason == on_b.close_reason == "the token has been revoked"
            # refused on b at once: its next request and its next connection, as on a
            for site in (b, a):
                got = HTTP.get(f"{site.base_url}/api/rooms/main", headers=bearer(token))
                assert got.status_code == 401, got.text
                assert got.json()["detail"] == "the token has been revoked"
                again = site.peer("listener", token=token)
                assert again.wait_closed() == 4401 and again.messages == []
                assert again.close_reason == "the token has been revoked"
                again.close()
            bystander.round_trip()  # another invite plays on
            # revoking it again on b is harmless and says so; by id on b, refused on a
            assert revoke(b, b.token("performer"), token=token).json()["already"]
            victim = b.token("teacher")
            victim_id = b.authority.claims(victim).token_id
            assert revoke(b, b.token("editor"), id=victim_id).status_code == 200
            got = HTTP.get(f"{a.base_url}/api/rooms/main", headers=bearer(victim))
            assert got.status_code == 401 and "revoked" in got.json()["detail"]
            with redis.Redis.from_url(redis_url) as client:
                assert client.hexists(REVOKED, a.authority.claims(token).key)
                # b asks the cluster on each use, not only what it has heard: an entry that
                # was never published (a process that died between the two) is refused too
                unheard = a.token("listener")
                client.hset(REVOKED, a.authority.claims(unheard).key, "")
            got = HTTP.get(f"{b.base_url}/api/rooms/main", headers=bearer(unheard))
            assert got.status_code == 401 and got.json()["detail"] == "the token has been revoked"
            refused = b.peer("listener", token=unheard)
            assert refused.wait_closed() == 4401 and refused.messages == []
            refused.close()
            # a process started later refuses them too
            with serve(tmp_path / "c", **shared(redis_url)) as c:
                for t in (token, victim):
                    got = HTTP.get(f"{c.base_url}/api/rooms/main", headers=bearer(t))
                    assert got.status_code == 401, got.text
                assert (
                    HTTP.get(f"{c.base_url}/api/rooms/main", headers=bearer(other)).status_code
                    == 200
                )
        finally:
            for p in (on_a, on_b, bystander):
                p.close()


def publish_in(site: Site, room_id: str, first: int, n: int) -> None:
    def go() -> None:
        room = site.room(room_id)
        for i in range(first, first + n):
            room.publish_strike(engine_strike(1 + i % 20, 0.01 * i, i), "engine")

    site.call(go)


def heard(peer: Peer, seqs: list[int]) -> Callable[[], bool]:
    return lambda: strike_seqs(peer) == seqs


def has_room(site: Site, room_id: str) -> Callable[[], bool]:
    return lambda: site.call(lambda: site.app.state.rooms.get(room_id) is not None)


def test_a_room_created_on_one_process_opens_and_closes_on_the_other(
    tmp_path: Path, redis_url: str
) -> None:
    with (
        serve(tmp_path / "a", **shared(redis_url)) as a,
        serve(tmp_path / "b", **shared(redis_url)) as b,
    ):
        editor = a.token("editor")
        made = HTTP.post(
            f"{a.base_url}/api/rooms",
            json={"id": "second", "profile": a.settings.profile},
            headers=bearer(editor),
        )
        assert made.status_code == 201, made.text
        token = made.json()["invites"]["listener"].split("token=")[1]
        editor = made.json()["invites"]["editor"].split("token=")[1]
        # a's invite, at once on b (which opens the room from the registry if it has not
        # heard of it yet): welcomed, the owner a
        on_b = b.peer("listener", "second", token=token)
        on_a = a.peer("listener", "second", token=token)
        try:
            owner = a.call(lambda: a.room("second").owner)
            assert owner is not None and b.call(lambda: b.room("second").owner) is None
            welcome = on_b.wait_for("welcome")
            assert welcome["engine"].get("owner") == owner, welcome
            instance = a.call(lambda: a.room("second").instance)
            assert b.call(lambda: b.room("second").instance) == instance
            # the same id again, on either: refused
            again = HTTP.post(
                f"{b.base_url}/api/rooms",
                json={"id": "second", "profile": b.settings.profile},
                headers=bearer(b.token("editor")),
            )
            assert again.status_code == 409, again.text
            # a's invite verifies on b's REST too; b's listener hears a's strikes
            got = HTTP.get(f"{b.base_url}/api/rooms/second", headers=bearer(token))
            assert got.status_code == 200 and got.json()["profile"] == a.settings.profile
            on_a.wait_for("welcome")
            publish_in(a, "second", 1, 3)
            for p in (on_a, on_b):
                assert p.wait(heard(p, [1, 2, 3])), strike_seqs(p)
            # deleted on a: closed on b as on a
            gone = HTTP.delete(f"{a.base_url}/api/rooms/second", headers=bearer(editor))
            assert gone.status_code == 204, gone.text
            assert on_a.wait_closed() == on_b.wait_closed() == 1001
            assert on_a.close_reason == on_b.close_reason == "the room was closed"
            eventually(lambda: not has_room(b, "second")())
            got = HTTP.get(f"{b.base_url}/api/rooms/second", headers=bearer(token))
            assert got.status_code == 404, got.text
            with redis.Redis.from_url(redis_url) as client:
                assert not client.hexists(ROOMS, "second")
                gone_keys = RoomKeys("second")
                assert not client.exists(gone_keys.strikes, gone_keys.owner, gone_keys.numbered)
            # made again under the same name (on b now): a new instance, empty, on both
            made = HTTP.post(
                f"{b.base_url}/api/rooms",
                json={"id": "second", "profile": b.settings.profile},
                headers=bearer(b.token("editor")),
            )
            assert made.status_code == 201, made.text
            fresh = made.json()["invites"]["listener"].split("token=")[1]
            late = a.peer("listener", "second", token=fresh)  # at once on a too
            try:
                assert late.wait_for("welcome")["last_seq"] == 0
                publish_in(b, "second", 1, 2)  # its owner, b, numbers from 1 again
                assert late.wait(heard(late, [1, 2])), strike_seqs(late)
            finally:
                late.close()
            assert a.call(lambda: a.room("second").instance) not in ("", instance)
            old = a.peer("listener", "second", token=token)  # the earlier instance's invite
            assert old.wait_closed() == 4401 and "earlier room" in (old.close_reason or "")
            old.close()
            # a Redis that lost everything (restarted empty): the rooms are registered again
            # by the processes that have them, not closed
            with redis.Redis.from_url(redis_url) as client:
                client.flushall()
                for site in (a, b):
                    site.run(site.app.state.rooms.registry.reconcile)
                    assert has_room(site, "second")()
                assert client.hexists(ROOMS, "second")
        finally:
            on_a.close()
            on_b.close()


def test_the_rest_rate_limit_is_one_allowance_across_the_processes(
    tmp_path: Path, redis_url: str
) -> None:
    rate, burst = GENERAL
    with (
        serve(tmp_path / "a", **shared(redis_url)) as a,
        serve(tmp_path / "b", **shared(redis_url)) as b,
    ):
        now = [1000.0]  # a stopped clock, given to Redis by both: a burst is refused by count

        def stopped() -> float:
            return now[0]

        for site in (a, b):
            limiter: Any = site.app.state.limiter
            assert isinstance(limiter, SharedLimiter)
            site.call(partial(setattr, limiter, "shared_clock", stopped))

        def codes(token: str, sites: list[Site], n: int) -> list[int]:
            return [
                HTTP.get(
                    f"{sites[i % len(sites)].base_url}/api/rooms/main", headers=bearer(token)
                ).status_code
                for i in range(n)
            ]

        alone, spread = a.token("listener"), a.token("listener")
        on_one = codes(alone, [a], burst + 10)
        assert on_one == [200] * burst + [429] * 10, on_one
        on_two = codes(spread, [a, b], burst + 10)
        assert on_two == on_one, on_two  # alternated: the limit at the same count
        refused = HTTP.get(f"{b.base_url}/api/rooms/main", headers=bearer(spread))
        assert refused.headers["retry-after"] == "1"
        assert refused.json()["detail"].startswith(f"rate limit: at most {rate:g} requests")
        now[0] += 1.5 / rate  # one token and a half later: one more request, on either
        assert codes(spread, [b, a], 3) == [200, 429, 429]
        assert (
            HTTP.get(
                f"{b.base_url}/api/rooms/main", headers=bearer(b.token("listener"))
            ).status_code
            == 200
        )


def _get(path: str) -> Request:
    return Request(
        {
            "type": "http",
            "method": "GET",
            "path": path,
            "query_string": b"",
            "headers": [],
            "scheme": "http",
            "server": ("test", 80),
            "root_path": "",
        }
    )


def test_shared_buckets_on_redis_own_clock_and_each_process_its_own_without_redis(
    redis_url: str,
) -> None:
    """Two limiters (two processes) on Redis's clock (``TIME``, as served): one bucket for a
    token between them; a Redis gone, each counts on its own (no request is refused for it)."""
    who = Principal("editor", "main", "tok", expires_at=1e12)
    get = _get("/api/rooms/main")

    async def go() -> tuple[list[int], list[int]]:
        client = aioredis.Redis.from_url(redis_url)
        gone = aioredis.Redis.from_url(f"redis://127.0.0.1:{free_port()}/0")
        try:
            one, two = (SharedLimiter(client, general=(0.001, 3)) for _ in range(2))
            shared_codes = []
            for i in range(6):
                try:
                    await (one if i % 2 else two).acquire(who, get)
                    shared_codes.append(200)
                except HTTPException as e:
                    shared_codes.append(e.status_code)
                    assert e.headers == {"Retry-After": "1000"}  # 1/0.001 s
            alone = SharedLimiter(gone, general=(0.001, 3))
            local_codes = []
            for _ in range(4):
                try:
                    await alone.acquire(who, get)
                    local_codes.append(200)
                except HTTPException as e:
                    local_codes.append(e.status_code)
            return shared_codes, local_codes
        finally:
            await client.aclose()
            await gone.aclose()

    shared_codes, local_codes = asyncio.run(go())
    assert shared_codes == [200, 200, 200, 429, 429, 429], shared_codes
    assert local_codes == [200, 200, 200, 429], local_codes


def test_two_real_servers_share_revocations_and_rooms(tmp_path: Path, redis_url: str) -> None:
    """Two real ``carillon serve --redis``: a revocation on a closes b's connection of the token
    and b refuses it; a room created on a is joined on b with a's invite and closed there when
    a deletes it."""
    flags = ("--no-realtime", "--no-viser", "--redis", redis_url, "--redis-lease-s", "2")
    signer = Authority(SECRET, 3600)
    with (
        ServeProcess(tmp_path / "a", *flags, secret=SECRET) as a,
        ServeProcess(tmp_path / "b", *flags, secret=SECRET) as b,
    ):
        token = signer.issue("listener", "main")
        on_b = Peer(f"ws://{b.base_url.removeprefix('http://')}/ws/main?token={token}", b.origin)
        try:
            on_b.wait_for("welcome")
            r = HTTP.post(
                f"{a.base_url}/api/rooms/main/invites/revoke",
                json={"token": token},
                headers=bearer(a.token("performer")),
            )
            assert r.status_code == 200, r.text
            assert on_b.wait_closed() == 4401 and on_b.close_reason == "the token has been revoked"
            got = HTTP.get(f"{b.base_url}/api/rooms/main", headers=bearer(token))
            assert got.status_code == 401 and got.json()["detail"] == "the token has been revoked"
        finally:
            on_b.close()
        made = HTTP.post(
            f"{a.base_url}/api/rooms",
            json={"id": "lesson", "profile": "canberra"},
            headers=bearer(a.token("editor")),
        )
        assert made.status_code == 201, made.text
        invites = made.json()["invites"]
        listener = invites["listener"].split("token=")[1]
        in_b = Peer(
            f"ws://{b.base_url.removeprefix('http://')}/ws/lesson?token={listener}", b.origin
        )
        try:
            assert in_b.wait_for("welcome", timeout_s=30.0)["room"] == "lesson"
            gone = HTTP.delete(
                f"{a.base_url}/api/rooms/lesson",
                headers=bearer(invites["editor"].split("token=")[1]),
            )
            assert gone.status_code == 204, gone.text
            assert in_b.wait_closed(30.0) == 1001
        finally:
            in_b.close()
    assert not tracebacks(a) and not tracebacks(b), (a.stderr_lines[-20:], b.stderr_lines[-20:])
