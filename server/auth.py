"""Roles, invite tokens and the checks every endpoint makes.

An invite token is signed with the server's secret by ``itsdangerous`` (HMAC-SHA256, with a
timestamp): ``{"role", "room", "id", "exp"}``. ``Authority.verify`` refuses a forged, altered,
expired or revoked token, naming why. Every HTTP route and WebSocket also checks the request's
``Origin`` against the server's own: a page from elsewhere cannot drive a room.

Exceptions::

    Exception
     └── AuthError    refused: ``status`` is the HTTP status (401 who, 403 not allowed),
                      ``close_code`` the WebSocket close code, the message says why
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException
from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer
from starlette.requests import HTTPConnection

from .settings import Settings, get_settings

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


class Authority:
    """Issues and checks the invite tokens of one server (one secret)."""

    def __init__(self, secret: str, ttl_s: float) -> None:
        self._signer = URLSafeTimedSerializer(secret, salt=_SALT)
        self.ttl_s = ttl_s
        self._revoked: set[str] = set()

    def issue(self, role: str, room: str, ttl_s: float | None = None) -> str:
        if role not in ROLES:
            raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
        exp = time.time() + (self.ttl_s if ttl_s is None else ttl_s)
        token: str = self._signer.dumps({"role": role, "room": room,
                                         "id": secrets.token_urlsafe(9), "exp": exp})
        return token

    def verify(self, token: str | None) -> Principal:
        if not token:
            raise AuthError("no token: open the invite link you were given")
        try:
            claims: Any = self._signer.loads(token, max_age=None)
        except SignatureExpired:
            raise AuthError("the token has expired") from None
        except BadSignature:
            raise AuthError("the token is not one this server signed") from None
        if not (isinstance(claims, dict) and claims.get("role") in ROLES
                and isinstance(claims.get("room"), str) and isinstance(claims.get("id"), str)
                and isinstance(claims.get("exp"), int | float)):
            raise AuthError("the token's claims are malformed")
        if claims["exp"] < time.time():
            raise AuthError("the token has expired")
        if claims["id"] in self._revoked:
            raise AuthError("the token has been revoked")
        return Principal(claims["role"], claims["room"], claims["id"], float(claims["exp"]))

    def revoke(self, token_id: str) -> None:
        self._revoked.add(token_id)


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


def authorize(conn: HTTPConnection, settings: Settings, authority: Authority,
              roles: Iterable[str], room: str | None = None) -> Principal:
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

    def dependency(conn: HTTPConnection, settings: Annotated[Settings, Depends(get_settings)],
                   authority: Annotated[Authority, Depends(get_authority)]) -> Principal:
        try:
            return authorize(conn, settings, authority, allowed, conn.path_params.get("room"))
        except AuthError as e:
            raise HTTPException(e.status, str(e)) from None

    return Depends(dependency)
