"""Errors of the flight-log package (all rooted in :class:`bridge.errors.BridgeError`)."""

from __future__ import annotations

from bridge.errors import BridgeError


class FlightLogError(BridgeError):
    """A flight log cannot be written, read or analysed as asked."""


class TopicTypeError(FlightLogError, TypeError):
    """A topic already registered with one schema was given another."""

    def __init__(self, topic: str, registered: str, given: str) -> None:
        self.topic = topic
        self.registered = registered
        self.given = given
        super().__init__(
            f"topic {topic!r} is registered as {registered!r}; refusing {given!r} "
            "(one type per topic: use another topic name)"
        )


class LogFormatError(FlightLogError, ValueError):
    """The file is not a readable MCAP flight log, or lacks what the operation needs."""
