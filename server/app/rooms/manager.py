"""``RoomManager``: the server's rooms by id."""

from __future__ import annotations

import asyncio
import contextlib
import secrets
from collections.abc import Callable
from typing import Any, Protocol

import profiles
from server.app.auth import Authority
from server.app.rooms.room import Room

ROOM_ID = r"^[a-z0-9][a-z0-9_-]{0,31}$"


class RoomExists(ValueError):
    """A room of this id is open already (here, or made by another process of the cluster)."""


class Sharing(Protocol):
    """Rooms shared with other server processes (``server.app.cluster.Cluster``): a room
    opened here starts its engine only when this process owns it."""

    async def attach(self, room: Room) -> None: ...

    async def detach(self, room: Room) -> None: ...


class Registry(Protocol):
    """The rooms of every process of a cluster (``server.app.cluster.registry.Registry``)."""

    async def claim(self, room_id: str, instance: str, instrument: profiles.Instrument) -> bool:
        """This instance of the room, made here: False if another process has the room."""
        ...

    async def announce(self, room_id: str) -> None: ...

    async def catch_up(self, room_id: str) -> None:
        """If the room is registered and not open here yet, open it now."""
        ...

    async def remove(self, room_id: str, instance: str) -> None: ...


class RoomManager:
    """The server's rooms by id. Each room opened is a new instance of its name in the
    ``Authority`` (its invites name it), closed again when the room is deleted. In a cluster
    (``registry``), a room created here is claimed in the registry first (one creator), and one
    deleted here leaves it; the registry opens and closes here what other processes created
    and deleted (``open_registered``, ``close_here``, under ``lock``)."""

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
        self.registry: Registry | None = None
        self.registered: set[str] = set()  # the rooms open here that are the registry's
        self.lock = asyncio.Lock()  # one change of the rooms at a time

    def get(self, room_id: str) -> Room | None:
        return self.rooms.get(room_id)

    async def find(self, room_id: str) -> Room | None:
        """``get``; in a cluster, a room another process has just created and this one has not
        heard of yet is opened from the registry first (a client given its invite is let in
        on any process at once)."""
        room = self.rooms.get(room_id)
        if room is None and self.registry is not None:
            await self.registry.catch_up(room_id)
            room = self.rooms.get(room_id)
        return room

    async def create(
        self, room_id: str, instrument: profiles.Instrument, first: bool = False
    ) -> Room:
        """Open a room; ``first``: with the instance derived from the secret (the default
        room, whose invites outlive a restart; every process's, never in the registry).
        ``RoomExists`` if it is open here or, in a cluster, on another process."""
        async with self.lock:
            if room_id in self.rooms:
                raise RoomExists(f"room {room_id!r} exists already")
            registry = None if first else self.registry
            if registry is None:
                return await self._open(room_id, instrument, first, None)
            instance = secrets.token_hex(8)
            if not await registry.claim(room_id, instance, instrument):
                raise RoomExists(f"room {room_id!r} exists already (made by another process)")
            try:
                room = await self._open(room_id, instrument, False, instance)
            except BaseException:
                with contextlib.suppress(Exception):
                    await registry.remove(room_id, instance)
                raise
            self.registered.add(room_id)
            with contextlib.suppress(Exception):  # (the others also rescan the registry)
                await registry.announce(room_id)
            return room

    async def open_registered(
        self, room_id: str, instrument: profiles.Instrument, instance: str
    ) -> Room:
        """A room another process created (this instance of it), opened here; under ``lock``."""
        room = await self._open(room_id, instrument, False, instance)
        self.registered.add(room_id)
        return room

    async def _open(
        self, room_id: str, instrument: profiles.Instrument, first: bool, instance: str | None
    ) -> Room:
        room = self._make(room_id, instrument)
        if self._authority is not None:
            room.instance = self._authority.open_room(room_id, first, instance)
        elif instance is not None:
            room.instance = instance
        try:  # (found by id only once started: a welcome says what the room is)
            await room.start(engine=self._sharing is None)
            if self._sharing is not None:
                await self._sharing.attach(room)
        except Exception:
            if self._authority is not None:
                self._authority.close_room(room_id)
            with contextlib.suppress(Exception):
                if self._sharing is not None:
                    await self._sharing.detach(room)
                await room.stop()
            raise
        self.rooms[room_id] = room
        return room

    def _forget(self, room_id: str) -> None:
        del self.rooms[room_id]
        self.registered.discard(room_id)
        if self._authority is not None:
            self._authority.close_room(room_id)

    async def delete(self, room_id: str) -> None:
        """Close the room here and, in a cluster, on every process (it leaves the registry)."""
        async with self.lock:
            room = self.rooms.get(room_id)
            if room is None:  # (closed meanwhile: deleted by another process)
                return
            registered = room_id in self.registered
            await self.close_here(room_id)
            if registered and self.registry is not None:
                await self.registry.remove(room_id, room.instance)

    async def close_here(self, room_id: str) -> None:
        """Close the room on this process only (the registry's part, and a stop)."""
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
        """Every room closed here (in a cluster they stay open on the other processes)."""
        async with self.lock:
            for room_id in list(self.rooms):
                await self.close_here(room_id)
