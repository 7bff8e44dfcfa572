"""The server side of the Haptic Carillon: the app, its streams, the ``carillon`` command."""

from __future__ import annotations

__all__: list[str] = []
