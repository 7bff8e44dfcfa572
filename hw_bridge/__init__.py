"""Link to the haptic baton's actuator controller: wire protocol, transports,
simulated device, safety.

``protocol`` is the sans-I/O wire format (``encode``, ``Decoder``); ``messages`` the typed
messages in SI units; ``errors`` the exception tree. ``docs/hardware.md`` is the device's side.
"""

from __future__ import annotations

from .errors import BridgeError, ChannelClosed, ChannelError, SafetyError
from .messages import (
    DEVICE_MESSAGES,
    HOST_MESSAGES,
    MAX_BATONS,
    PROTOCOL_VERSION,
    BatonCommand,
    BatonLimits,
    BatonState,
    Capabilities,
    Command,
    Fault,
    Hello,
    Limits,
    Message,
    State,
    Status,
)
from .protocol import Decoder, DecoderStats, SequenceTracker, encode

__all__ = [
    "DEVICE_MESSAGES",
    "HOST_MESSAGES",
    "MAX_BATONS",
    "PROTOCOL_VERSION",
    "BatonCommand",
    "BatonLimits",
    "BatonState",
    "BridgeError",
    "Capabilities",
    "ChannelClosed",
    "ChannelError",
    "Command",
    "Decoder",
    "DecoderStats",
    "Fault",
    "Hello",
    "Limits",
    "Message",
    "SafetyError",
    "SequenceTracker",
    "State",
    "Status",
    "encode",
]
