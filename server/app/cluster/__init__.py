"""Rooms shared by several server processes through Redis (``carillon serve --redis URL``).

Without a Redis the server is one process and none of this runs. With one, every process has
every room and its own clients, and each room has one owner, the process that runs its engine
child and its link:

* ``keys.py``: the names of a room's keys, streams and channels in Redis, and this process's id.
* ``connect.py``: the connection, checked with a PING at start (unreachable: the server does not
  start, and says which URL it could not reach).
* ``lease.py``, ``Lease``: a room's ownership, a key that only its holder may renew or release.
* ``entries.py``: what goes through Redis, as bytes (pure: strikes of the stream, events of the
  pub/sub, commands to the owner).
* ``share.py``, ``RoomShare``: one room in the cluster. Its owner numbers each strike and adds
  it to the room's stream (only while it holds the lease); every process reads the stream and
  fans each strike out to its own clients, and keeps its resync ring as the stream is; state
  frames and the room's broadcasts go by pub/sub; a player on another process plays the owner's
  engine through the room's input list.
* ``cluster.py``, ``Cluster``: this process's connection and the rooms it shares.
* ``registry.py``, ``Registry``: the rooms created by REST on any process (id, instance,
  instrument), opened and closed on every process.
* ``revocations.py``, ``Revocations``: invite revocations, refused on every process at once,
  their connections closed everywhere.
* ``limits.py``, ``SharedLimiter``: the REST rate limit, one allowance per token across the
  processes.

``docs/scaling.md`` has the design as built and what is not done yet.
"""

from server.app.cluster.cluster import Cluster
from server.app.cluster.connect import RedisUnreachable, check, connect
from server.app.cluster.share import RoomShare

__all__ = ["Cluster", "RedisUnreachable", "RoomShare", "check", "connect"]
