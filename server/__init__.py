"""The server side of the Haptic Carillon: the app, its streams, and the ``carillon`` command line."""

from __future__ import annotations

__all__: list[str] = []
