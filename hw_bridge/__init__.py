"""Link to the haptic baton's actuator controller: wire protocol, transports,
simulated device, safety.

``protocol`` is the sans-I/O wire format (``encode``, ``Decoder``); ``messages`` the typed
messages in SI units; ``errors`` the exception tree; ``channel`` the transports chosen by URL
(``sim://``, ``serial://``, ``udp://``); ``actuator``, ``finger`` and ``device`` the simulated
actuator that speaks the same bytes; ``faults`` the fault injection. ``docs/hardware.md`` is the
device's side.
"""

from __future__ import annotations

from .actuator import Actuator, ActuatorSpec
from .channel import Channel, PtyMasterChannel, make_pty, open_channel, open_channels
from .device import SimulatedDevice
from .errors import BridgeError, ChannelClosed, ChannelError, SafetyError
from .faults import FaultyChannel
from .finger import Finger, Stroke, load_script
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
    "Actuator",
    "ActuatorSpec",
    "Channel",
    "FaultyChannel",
    "Finger",
    "PtyMasterChannel",
    "SimulatedDevice",
    "Stroke",
    "load_script",
    "make_pty",
    "open_channel",
    "open_channels",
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
