"""Link to the haptic baton's actuator controller: wire protocol, transports,
simulated device, safety. (Filled in by the engine issue.)"""

from __future__ import annotations

__all__: list[str] = []
