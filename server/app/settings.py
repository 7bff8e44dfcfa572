"""The server's settings: one frozen object, built once by ``carillon serve`` (or a test) and
handed to ``create_app``. Routes read it through the ``get_settings`` dependency, which tests
replace with ``app.dependency_overrides`` instead of touching the environment."""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from pathlib import Path

from starlette.requests import HTTPConnection


@dataclass(frozen=True)
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    data_dir: Path = Path("data")
    secret: str = field(default_factory=lambda: secrets.token_urlsafe(32), repr=False)
    token_ttl_s: float = 12 * 3600.0  # an invite lasts a lesson or a recital
    profile: str = "canberra"  # the default room's profile
    default_room: str = "main"
    device: str | None = None  # the default room's haptic device URL (sim://, serial://, udp://)
    device_bells: str = "1,4,28,55"
    spawn_engines: bool = True  # tests of the app alone turn it off
    realtime: bool = True  # let engines ask for SCHED_FIFO
    viser: bool = True
    extra_origins: tuple[str, ...] = ()  # pages served elsewhere that may open the streams
    max_message_bytes: int = 64 * 1024
    rate_per_s: float = 200.0  # messages a connection may send per second, sustained
    rate_burst: int = 400
    outbox_events: int = 4096  # events a client may fall behind before it is cut off
    outbox_bytes: int = 2 * 1024 * 1024  # and the bytes of text those events may hold
    recording_commit_s: float = 0.2  # a killed server loses at most about this much
    redis_url: str | None = None  # rooms shared with other processes through this Redis
    redis_lease_s: float = 3.0  # a room's owner that stops renewing loses it after this

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def origins(self) -> frozenset[str]:
        """Origins whose pages may call the API and open the streams: this server's own
        (by both loopback names) and any the user added."""
        own = {self.base_url}
        if self.host == "127.0.0.1":
            own.add(f"http://localhost:{self.port}")
        return frozenset(own | set(self.extra_origins))


def get_settings(conn: HTTPConnection) -> Settings:
    """The FastAPI dependency: the settings ``create_app`` put on the app."""
    settings: Settings = conn.app.state.settings
    return settings
