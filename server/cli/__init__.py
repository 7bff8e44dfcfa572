"""The ``carillon`` command: a module per verb."""

from server.cli.command import main

__all__ = ["main"]
