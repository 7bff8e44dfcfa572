"""A client that goes away in the middle of its request body (its ``Content-Length`` promised
more than it sent) is not an error of the server's: no exception leaves the app, uvicorn logs no
traceback, and nothing is written. Over a real loopback socket to uvicorn, and at the ASGI level.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import threading
from collections.abc import Iterator, MutableMapping
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from .inprocess import ReadyServer
from .test_api_profiles import Api

PARTIAL = b'{"bells": {"5": {"spring": {"preload_n": 4'  # of a body said to be 4,000 bytes
DECLARED = 4000
ROUTES = [
    ("PATCH", "/api/profiles/mine"),
    ("PUT", "/api/profiles/mine"),
    ("POST", "/api/profiles/mine/fork"),
    ("POST", "/api/profiles/mine/simulate/static"),
    ("POST", "/api/rooms/main/profile"),
]


class Watched:
    """The app, wrapped to report each request's end and anything that left it."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.raised: list[BaseException] = []
        self.finished = threading.Event()

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        try:
            await self.app(scope, receive, send)
        except BaseException as e:
            self.raised.append(e)
            raise
        finally:
            if scope["type"] == "http":
                self.finished.set()


class Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture
def forked(tmp_path: Path) -> Api:
    api = Api(tmp_path)
    r = api.client.post("/api/profiles/loughborough/fork", json={"as": "mine"}, headers=api.editor)
    assert r.status_code == 201, r.text
    return api


@pytest.fixture
def gone_server(forked: Api) -> Iterator[tuple[Api, Watched, int, Records]]:
    watched = Watched(forked.app)
    records = Records()
    logger = logging.getLogger("uvicorn.error")
    logger.addHandler(records)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = ReadyServer(uvicorn.Config(watched, log_level="info", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    assert server.ready.wait(30.0), "uvicorn did not start"
    try:
        yield forked, watched, port, records
    finally:
        server.should_exit = True
        thread.join(30.0)
        logger.removeHandler(records)
        sock.close()


def _lying_request(method: str, path: str, token: str) -> bytes:
    head = (
        f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Authorization: Bearer {token}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {DECLARED}\r\n\r\n"
    )
    return head.encode("ascii") + PARTIAL


@pytest.mark.parametrize("method, path", ROUTES)
def test_a_client_gone_mid_body_over_a_real_socket(
    gone_server: tuple[Api, Watched, int, Records], method: str, path: str
) -> None:
    api, watched, port, records = gone_server
    before = api.tree()
    token = api.editor["Authorization"].removeprefix("Bearer ")
    with socket.create_connection(("127.0.0.1", port), timeout=30.0) as client:
        client.sendall(_lying_request(method, path, token))
        client.shutdown(socket.SHUT_WR)  # no more body will come: the client is gone
        answer = client.recv(65536)  # b"": the server closed without a word (nobody to hear)
    assert watched.finished.wait(30.0), "the request never ended"
    assert watched.raised == [], watched.raised
    complaints = [r for r in records.records if r.levelno >= logging.WARNING or r.exc_info]
    assert complaints == [], [r.getMessage() for r in complaints]
    assert b"500" not in answer.split(b"\r\n", 1)[0], answer
    assert api.tree() == before  # nothing written


def _scope(method: str, path: str, token: str) -> dict[str, Any]:
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"127.0.0.1"),
            (b"authorization", f"Bearer {token}".encode()),
            (b"content-type", b"application/json"),
            (b"content-length", str(DECLARED).encode()),
        ],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8000),
    }


@pytest.mark.parametrize("method, path", ROUTES)
def test_a_client_gone_mid_body_at_the_asgi_level(forked: Api, method: str, path: str) -> None:
    before = forked.tree()
    token = forked.editor["Authorization"].removeprefix("Bearer ")
    arrivals: list[dict[str, Any]] = [
        {"type": "http.request", "body": PARTIAL, "more_body": True},
        {"type": "http.disconnect"},
    ]
    sent: list[dict[str, Any]] = []

    async def receive() -> MutableMapping[str, Any]:
        return arrivals.pop(0) if arrivals else {"type": "http.disconnect"}

    async def send(message: MutableMapping[str, Any]) -> None:
        sent.append(dict(message))

    asyncio.run(forked.app(_scope(method, path, token), receive, send))  # raises nothing
    assert forked.tree() == before
    # what the server says, to nobody: a refusal of the request, not an error of its own
    assert [m["status"] for m in sent if m["type"] == "http.response.start"] == [400]
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    detail = json.loads(body)["detail"]
    assert detail.startswith(
        f"the client disconnected after {len(PARTIAL)} bytes of the {DECLARED}"
    ), detail
