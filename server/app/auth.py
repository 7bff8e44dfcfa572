"""Roles, invite tokens and the checks every endpoint makes.

An invite token is signed with the server's secret by ``itsdangerous`` (HMAC-SHA256, with a
timestamp): ``{"role", "room", "inst", "id", "exp"}``. ``inst`` is the room's *instance*: a room
deleted and created again under the same name is another instance, and refuses the invites of
the one before (``Authority.open_room`` / ``close_room``). A server's default room opens with an
instance derived from the secret, so its invites outlive a restart with the same
``CARILLON_SECRET``; every room opened later gets a random one. ``Authority.verify`` refuses a
forged, altered, expired or revoked token, or one of an earlier instance of its room, naming
why. Every HTTP route and WebSocket also checks the request's ``Origin`` against the server's
own: a page from elsewhere cannot drive a room.

Revocations (``Authority.revoke``) name an invite of one room instance (``Principal.key``):
revoking by id through one room's route never touches another room's invites. They are kept in
``revoked.json`` in the data directory, written atomically (temporary file, fsync, rename), so a
restart with the same ``CARILLON_SECRET`` keeps them; entries are dropped once the token they
name has expired anyway. Open connections register with ``Authority.watching`` and are told
when their token is revoked or expires (they close 4401). With a Redis (``Settings.redis_url``)
the revocations are also shared with every other process of the cluster (``Authority.shared``,
``server.app.cluster.revocations``): a revocation made on one is written there before it is
answered, every process's ``Authority.confirm`` asks there on each connect and request, and
each closes its own connections of the token as soon as it hears of it (``revoked_elsewhere``).
Every REST route's ``require`` dependency also takes one request from the caller's bucket in
``server.app.ratelimit`` (429 with ``Retry-After`` past it).

Exceptions::

    Exception
     └── AuthError    refused: ``status`` is the HTTP status (401 who, 403 not allowed),
                      ``close_code`` the WebSocket close code, the message says why
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import json
import os
import secrets
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Protocol

from fastapi import Depends, HTTPException
from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer
from starlette.requests import HTTPConnection

from server.app.settings import Settings, get_settings

ROLES = ("performer", "teacher", "listener", "editor")
_SALT = "carillon-invite-v1"


class AuthError(Exception):
    def __init__(self, message: str, status: int = 401) -> None:
        super().__init__(message)
        self.status = status

    @property
    def close_code(self) -> int:
        return 4401 if self.status == 401 else 4403


@dataclass(frozen=True)
class Principal:
    """Who is asking: a role in one room, by the invite ``token_id``."""

    role: str
    room: str
    token_id: str
    expires_at: float  # Unix time, s
    instance: str = ""  # the room instance the invite was made for

    @property
    def key(self) -> str:
        """The invite's name among every room's: its room instance and its id."""
        return revocation_key(self.instance, self.token_id)


def revocation_key(instance: str, token_id: str) -> str:
    return f"{instance}:{token_id}"


class SharedRevocations(Protocol):
    """The revocations of every process of a cluster (``server.app.cluster.revocations``)."""

    async def revoke(self, key: str, expires_at: float | None) -> bool:
        """Refused on every process from now on; whether it was not revoked already."""
        ...

    async def is_revoked(self, key: str) -> bool | None:
        """Whether any process revoked it (None: the cluster could not be asked)."""
        ...


class Authority:
    """Issues and checks the invite tokens of one server (one secret)."""

    def __init__(self, secret: str, ttl_s: float, revoked_path: Path | None = None) -> None:
        self._signer = URLSafeTimedSerializer(secret, salt=_SALT)
        self._secret = secret.encode()
        self.ttl_s = ttl_s
        self._revoked: dict[str, float | None] = {}  # key: its expiry (None: not known)
        self._watchers: dict[str, set[Callable[[], None]]] = {}
        self._instances: dict[str, str] = {}  # open room: its instance
        self._path = revoked_path
        self.shared: SharedRevocations | None = None  # the cluster's (with a Redis)
        if revoked_path is not None and revoked_path.exists():
            self._revoked = _load_revoked(revoked_path)

    # -- room instances --------------------------------------------------------------------
    def first_instance(self, room: str) -> str:
        """The instance a room opens with the first time a server of this secret opens it
        (the default room): the same across restarts."""
        return hmac.new(self._secret, f"room:{room}".encode(), hashlib.sha256).hexdigest()[:16]

    def open_room(self, room: str, first: bool = False, instance: str | None = None) -> str:
        """A new instance of ``room`` (``first``: the one derived from the secret; ``instance``:
        this one, made by another process of the cluster); the invites of any earlier
        instance are refused from now on."""
        inst = instance or (self.first_instance(room) if first else secrets.token_hex(8))
        self._instances[room] = inst
        return inst

    def close_room(self, room: str) -> None:
        self._instances.pop(room, None)

    def instance(self, room: str) -> str:
        """The open instance of ``room``, or (not open here) its first instance."""
        return self._instances.get(room) or self.first_instance(room)

    # -- tokens ----------------------------------------------------------------------------
    def issue(
        self, role: str, room: str, ttl_s: float | None = None, instance: str | None = None
    ) -> str:
        if role not in ROLES:
            raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
        exp = time.time() + (self.ttl_s if ttl_s is None else ttl_s)
        token: str = self._signer.dumps(
            {
                "role": role,
                "room": room,
                "inst": instance or self.instance(room),
                "id": secrets.token_urlsafe(9),
                "exp": exp,
            }
        )
        return token

    def verify(self, token: str | None) -> Principal:
        who = self.claims(token)
        if who.expires_at < time.time():
            raise AuthError("the token has expired")
        if who.key in self._revoked:
            raise AuthError("the token has been revoked")
        current = self._instances.get(who.room)
        if current is not None and who.instance != current:
            raise AuthError(
                f"the token is for an earlier room {who.room!r}, closed since "
                f"(this one was opened again: ask for a new invite)"
            )
        return who

    def claims(self, token: str | None) -> Principal:
        """What a token this server signed says, expired or revoked as it may be."""
        if not token:
            raise AuthError("no token: open the invite link you were given")
        try:
            claims: Any = self._signer.loads(token, max_age=None)
        except SignatureExpired:
            raise AuthError("the token has expired") from None
        except BadSignature:
            raise AuthError("the token is not one this server signed") from None
        if not (
            isinstance(claims, dict)
            and claims.get("role") in ROLES
            and isinstance(claims.get("room"), str)
            and isinstance(claims.get("id"), str)
            and isinstance(claims.get("inst"), str)
            and isinstance(claims.get("exp"), int | float)
        ):
            raise AuthError("the token's claims are malformed")
        return Principal(
            claims["role"], claims["room"], claims["id"], float(claims["exp"]), claims["inst"]
        )

    def is_revoked(self, key: str) -> bool:
        return key in self._revoked

    async def confirm(self, who: Principal) -> None:
        """In a cluster, ``AuthError`` if another process has revoked ``who``'s invite (asked
        of the cluster itself, not of what this process has heard so far: refused at once).
        A cluster that cannot be asked leaves what this process knows."""
        if self.shared is None or who.key in self._revoked:
            return
        if await self.shared.is_revoked(who.key):
            self.revoked_elsewhere(who.key, who.expires_at)
            raise AuthError("the token has been revoked")

    async def revoke_everywhere(
        self, key: str, expires_at: float | None = None
    ) -> tuple[int, bool]:
        """``revoke``, first made in the cluster's (if any: an exception there and nothing is
        revoked); this process's connections closed, and whether it was revoked already."""
        already = key in self._revoked
        if self.shared is not None:
            already = not await self.shared.revoke(key, expires_at) or already
        return self.revoke(key, expires_at), already

    def revoked_elsewhere(self, key: str, expires_at: float | None) -> int:
        """Another process revoked ``key``: refused here too (in memory: the cluster keeps
        it), and this process's connections of it told; how many."""
        if key not in self._revoked:
            self._revoked[key] = expires_at
        watchers = list(self._watchers.get(key, ()))
        for tell in watchers:
            tell()
        return len(watchers)

    def revoke(self, key: str, expires_at: float | None = None) -> int:
        """Refuse the invite ``key`` (``Principal.key``) from now on (kept on disk first, so a
        revocation that was answered survives a crash), and tell its open connections; how
        many."""
        now = time.time()
        kept = {k: v for k, v in self._revoked.items() if v is None or v >= now}
        kept[key] = expires_at
        if self._path is not None:
            _save_revoked(self._path, kept)
        self._revoked = kept
        watchers = list(self._watchers.get(key, ()))
        for tell in watchers:
            tell()
        return len(watchers)

    @contextlib.contextmanager
    def watching(
        self, who: Principal, on_revoked: Callable[[], None], on_expired: Callable[[], None]
    ) -> Iterator[None]:
        """While the block runs (on the event loop), call ``on_revoked`` if ``who``'s invite
        is revoked, and ``on_expired`` when it expires."""
        self._watchers.setdefault(who.key, set()).add(on_revoked)
        expiry = asyncio.get_running_loop().call_later(
            max(0.0, who.expires_at - time.time()), on_expired
        )
        try:
            yield
        finally:
            expiry.cancel()
            mine = self._watchers.get(who.key, set())
            mine.discard(on_revoked)
            if not mine:
                self._watchers.pop(who.key, None)


class Ending:
    """Why an open connection's invite stopped holding (revoked or expired), once: give its
    ``revoked`` and ``expired`` to ``Authority.watching`` and await ``wait()``."""

    def __init__(self) -> None:
        self._why: asyncio.Future[str] = asyncio.get_running_loop().create_future()

    def revoked(self) -> None:
        self._end("the token has been revoked")

    def expired(self) -> None:
        self._end("the token has expired")

    def _end(self, why: str) -> None:
        if not self._why.done():
            self._why.set_result(why)

    async def wait(self) -> str:
        return await self._why


def _load_revoked(path: Path) -> dict[str, float | None]:
    """The revocation list; a file that is not one is an error naming it (it is written
    atomically, so this is damage: failing to start beats forgetting revocations)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        entries = doc["revoked"]
        if (
            doc.get("version") != 1
            or not isinstance(entries, dict)
            or not all(
                isinstance(k, str) and (v is None or isinstance(v, int | float))
                for k, v in entries.items()
            )
        ):
            raise ValueError("not a revocation list")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(
            f"{path}: cannot read the revoked tokens ({e}); restore or remove "
            f"it (removing it un-revokes them)"
        ) from None
    return {k: None if v is None else float(v) for k, v in entries.items()}


def _save_revoked(path: Path, revoked: dict[str, float | None]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump({"version": 1, "revoked": revoked}, f, indent=0, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_origin(conn: HTTPConnection, settings: Settings) -> None:
    """Refuse a request whose ``Origin`` is not this server's. Browsers always send it on
    WebSockets and on cross-origin requests; tools that send none are allowed (they are not
    pages that a visitor could be tricked into opening)."""
    origin = conn.headers.get("origin")
    if origin is not None and origin not in settings.origins:
        raise AuthError(f"origin {origin!r} may not use this server", 403)


def token_of(conn: HTTPConnection) -> str | None:
    """The token from ``Authorization: Bearer`` or the ``token`` query parameter (a browser's
    WebSocket cannot set headers)."""
    header = conn.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    return conn.query_params.get("token")


def authorize(
    conn: HTTPConnection,
    settings: Settings,
    authority: Authority,
    roles: Iterable[str],
    room: str | None = None,
) -> Principal:
    """Origin, token, role and (if given) room, in that order; ``AuthError`` names the first
    that fails."""
    check_origin(conn, settings)
    who = authority.verify(token_of(conn))
    allowed = tuple(roles)
    if who.role not in allowed:
        raise AuthError(f"a {who.role} may not do this (needs {' or '.join(allowed)})", 403)
    if room is not None and who.room != room:
        raise AuthError(f"the token is for room {who.room!r}, not {room!r}", 403)
    return who


def get_authority(conn: HTTPConnection) -> Authority:
    authority: Authority = conn.app.state.authority
    return authority


def require(*roles: str) -> Any:
    """A route dependency: the caller's ``Principal`` if it holds one of ``roles`` (for the
    route's ``room`` path parameter when it has one), else 401/403 with the reason."""
    allowed = roles or ROLES

    async def dependency(
        conn: HTTPConnection,
        settings: Annotated[Settings, Depends(get_settings)],
        authority: Annotated[Authority, Depends(get_authority)],
    ) -> Principal:
        try:
            who = authorize(conn, settings, authority, allowed, conn.path_params.get("room"))
            await authority.confirm(who)
        except AuthError as e:
            raise HTTPException(e.status, str(e)) from None
        rooms = getattr(conn.app.state, "rooms", None)
        if rooms is not None:  # (in a cluster: a room just made elsewhere, opened here first)
            await rooms.find(conn.path_params.get("room") or who.room)
        if "room" not in conn.path_params and rooms is not None and rooms.get(who.room) is None:
            # a deleted room's invites open nothing, not even the routes that name no room (a
            # route naming the room answers 404 for it)
            raise HTTPException(401, f"the token is for room {who.room!r}, which is closed")
        limiter = getattr(conn.app.state, "limiter", None)
        if limiter is not None:
            await limiter.acquire(who, conn)
        return who

    return Depends(dependency)
