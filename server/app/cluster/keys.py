"""The names a room goes by in Redis, and the id a process goes by (its lease's value)."""

from __future__ import annotations

import os
import secrets
import socket
from dataclasses import dataclass

PREFIX = "carillon:room"


@dataclass(frozen=True)
class RoomKeys:
    """A room's keys: ``owner`` (the lease), ``strikes`` (the stream of its numbered strikes
    and their ends), ``state`` and ``events`` (pub/sub channels: the engine's state frames, the
    room's broadcasts), ``input`` (a list: players' commands for the owner's engine) and
    ``engine`` (the owner's account of its engine, for the welcome of other processes)."""

    room: str

    def _key(self, what: str) -> str:
        # the room's id as a hash tag: in a Redis Cluster all of a room's keys share a slot,
        # so its fenced script (lease and stream) runs on one shard
        return f"{PREFIX}:{{{self.room}}}:{what}"

    @property
    def owner(self) -> str:
        return self._key("owner")

    @property
    def strikes(self) -> str:
        return self._key("strikes")

    @property
    def state(self) -> str:
        return self._key("state")

    @property
    def events(self) -> str:
        return self._key("events")

    @property
    def input(self) -> str:
        return self._key("input")

    @property
    def engine(self) -> str:
        return self._key("engine")

    @property
    def recording(self) -> str:
        """A hash: the room's running recording, for a new owner to record on into it."""
        return self._key("recording")

    @property
    def numbered(self) -> str:
        """The highest strike number added to the stream (the fence of ``share.PUBLISH``)."""
        return self._key("numbered")


def process_id() -> str:
    """This server process among all of the cluster's: host, pid and a random part (two apps
    in one test process, or a pid reused after a restart, are two owners)."""
    return f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(4)}"
