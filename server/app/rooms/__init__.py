"""Rooms: one instrument, its engine, its clients, its recording and its 3D scene.

A ``Room`` (``room.py``) is a composition of small parts, each a module here:

* ``clients.py``, ``Clients``: the connections and the fan-out. A strike is numbered by the
  room (``seq`` runs on across engine restarts and replays, so a gap seen by a client always
  means a missed strike), serialised once and appended to every client's outbox; a state frame
  is offered to every client that wants it (the newest replaces an unsent older one). Nothing
  here awaits a client's socket.
* ``engine_link.py``, ``EngineLink``: the engine child process (``EngineProcess``), the
  ``LinkServer`` on a private loopback port it dials, and ``EngineClock``, the engine's time.
* ``recording.py``, ``Recorder``: the running recording and what goes into it, and replays.
* ``profile.py``, ``Profile``: the instrument (its document for the engine, hold forces, the
  clavier's keys, how pages see it) and another profile applied to the running engine.
* ``view.py``, ``RoomView``: the room's 3D view (its viser scene), when the server has one.

The room routes what arrives from the engine (its ``LinkSink``) and from its clients to them.
``RoomManager`` (``manager.py``) holds the rooms; with a ``Sharing`` (``server.app.cluster``)
a room's engine runs only on the process that owns it.
"""

from server.app.rooms.clients import Client, Clients
from server.app.rooms.engine_link import CLOCK_PINGS_S, EngineClock, EngineLink
from server.app.rooms.manager import ROOM_ID, RoomExists, RoomManager
from server.app.rooms.profile import PROFILE_APPLY_TIMEOUT_S, Profile, describe, hold_forces
from server.app.rooms.recording import Recorder
from server.app.rooms.room import Room
from server.app.rooms.view import RoomView

__all__ = [
    "CLOCK_PINGS_S",
    "PROFILE_APPLY_TIMEOUT_S",
    "ROOM_ID",
    "Client",
    "Clients",
    "EngineClock",
    "EngineLink",
    "Profile",
    "Recorder",
    "Room",
    "RoomExists",
    "RoomManager",
    "RoomView",
    "describe",
    "hold_forces",
]
