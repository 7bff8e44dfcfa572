"""``RoomManager``: the server's rooms by id."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any, Protocol

import profiles
from server.app.auth import Authority
from server.app.rooms.room import Room

ROOM_ID = r"^[a-z0-9][a-z0-9_-]{0,31}$"


class Sharing(Protocol):
    """Rooms shared with other server processes (``server.app.cluster.Cluster``): a room
    opened here starts its engine only when this process owns it."""

    async def attach(self, room: Room) -> None: ...

    async def detach(self, room: Room) -> None: ...


class RoomManager:
    """The server's rooms by id. Each room opened is a new instance of its name in the
    ``Authority`` (its invites name it), closed again when the room is deleted."""

    def __init__(
        self,
        make_room: Callable[[str, profiles.Instrument], Room],
        authority: Authority | None = None,
        sharing: Sharing | None = None,
    ) -> None:
        self._make = make_room
        self._authority = authority
        self._sharing = sharing
        self.rooms: dict[str, Room] = {}

    def get(self, room_id: str) -> Room | None:
        return self.rooms.get(room_id)

    async def create(
        self, room_id: str, instrument: profiles.Instrument, first: bool = False
    ) -> Room:
        """Open a room; ``first``: with the instance derived from the secret (the default
        room, whose invites outlive a restart)."""
        if room_id in self.rooms:
            raise ValueError(f"room {room_id!r} exists already")
        room = self._make(room_id, instrument)
        if self._authority is not None:
            room.instance = self._authority.open_room(room_id, first)
        self.rooms[room_id] = room
        try:
            await room.start(engine=self._sharing is None)
            if self._sharing is not None:
                await self._sharing.attach(room)
        except Exception:
            self._forget(room_id)
            with contextlib.suppress(Exception):
                if self._sharing is not None:
                    await self._sharing.detach(room)
                await room.stop()
            raise
        return room

    def _forget(self, room_id: str) -> None:
        del self.rooms[room_id]
        if self._authority is not None:
            self._authority.close_room(room_id)

    async def delete(self, room_id: str) -> None:
        room = self.rooms[room_id]
        self._forget(room_id)
        if self._sharing is not None:
            await self._sharing.detach(room)
        await room.stop()

    async def apply_profile(self, room_id: str, instrument: profiles.Instrument) -> dict[str, Any]:
        room = self.rooms.get(room_id)
        if room is None:
            raise KeyError(f"there is no room {room_id!r}")
        return await room.apply_profile(instrument)

    async def stop(self) -> None:
        for room_id in list(self.rooms):
            await self.delete(room_id)
