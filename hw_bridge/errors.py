"""The exceptions of ``hw_bridge``::

    Exception
     └── BridgeError            anything the bridge refuses or cannot do
          ├── ChannelError       a link cannot be opened, or broke
          │    └── ChannelClosed the link was closed (by us or the other end)
          └── SafetyError        a command that the safety layer refuses (bad limits, bad index)

The wire decoder raises nothing for bad bytes: it counts and skips them.
"""

from __future__ import annotations


class BridgeError(Exception):
    """Base of every error the hardware bridge raises."""


class ChannelError(BridgeError):
    """A link cannot be opened or has broken; the message names the URL."""


class ChannelClosed(ChannelError):
    """The link is closed."""


class SafetyError(BridgeError):
    """The safety layer refuses a command or a limit; the message names the baton."""
