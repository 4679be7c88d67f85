"""Errors of the mock autopilot, rooted in the project's :class:`bridge.errors.BridgeError`."""

from __future__ import annotations

from bridge.errors import BridgeError, ConfigError

__all__ = ["ConfigError", "MockError", "PortInUseError"]


class MockError(BridgeError):
    """Root of the mock autopilot's own errors."""


class PortInUseError(MockError, OSError):
    """A UDP port the mock must bind is taken by another process."""

    def __init__(self, host: str, port: int, instance: int, reason: str) -> None:
        self.host = host
        self.port = port
        self.instance = instance
        super().__init__(
            f"UDP port {host}:{port} (vehicle instance {instance}) is not available: {reason}"
            " (stop the other process or choose another --base-port)"
        )
