"""A room's 3D view: its viser scene (``server/app/scene.py``), when the server has one."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TYPE_CHECKING

import profiles
from server.app import messages as M
from server.link.protocol import StateFrame

if TYPE_CHECKING:
    from server.app.scene import RoomScene


class RoomView:
    """The scene made by ``factory`` at the room's start (none without one): it follows the
    state frames and strikes, and a bell clicked in it calls the room's ``select``."""

    def __init__(self, factory: Callable[[profiles.Instrument], RoomScene] | None) -> None:
        self.factory = factory
        self.scene: RoomScene | None = None

    async def start(self, instrument: profiles.Instrument, select: Callable[[int], None]) -> None:
        if self.factory is None:
            return
        self.scene = await asyncio.to_thread(self.factory, instrument)
        loop = asyncio.get_running_loop()

        def selected(bell: int) -> None:  # on viser's thread
            loop.call_soon_threadsafe(select, bell)

        self.scene.on_select = selected

    def strike(self, out: M.Strike) -> None:
        if self.scene is not None:
            self.scene.strike(int(out["bell"]), float(out["velocity_m_s"]))

    def update(self, frame: StateFrame) -> None:
        if self.scene is not None:
            self.scene.update(frame)

    async def set_instrument(self, instrument: profiles.Instrument) -> None:
        if self.scene is not None:
            await asyncio.to_thread(self.scene.set_instrument, instrument)

    async def close(self) -> None:
        if self.scene is not None:
            await asyncio.to_thread(self.scene.close)
