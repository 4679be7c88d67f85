"""Tolerant MCAP flight-log reader: a whole log in memory.

Reads records in file order with the mcap library's ``StreamReader`` (through
:class:`bridge.flightlog.stream.LogReader`), so it needs neither the summary section nor
the footer: a file whose writer was killed (SIGKILL, power loss) reads up to its last
complete chunk and is flagged ``truncated``. Finalized files read the same way. Messages
are returned in log-time order (stable, so per-channel write order is kept for equal
times). For logs too long to hold, iterate with :class:`~bridge.flightlog.stream.LogReader`
instead.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from bridge.flightlog.message import ChannelInfo, LogMessage, bad_message
from bridge.flightlog.metadata import find_mission, mission_start_unix_ns
from bridge.flightlog.stream import LogReader, Source

__all__ = ["ChannelInfo", "FlightLog", "LogMessage", "bad_message", "decoded", "read_log"]


@dataclass
class FlightLog:
    """A whole log in memory. ``truncated``: reading stopped before the footer, for the
    reason in ``stop_reason`` (a killed writer leaves "file ends before its footer")."""

    messages: list[LogMessage]
    channels: dict[str, ChannelInfo]
    metadata: list[tuple[str, dict[str, str]]]
    truncated: bool = False
    profile: str = ""
    stop_reason: str = ""

    @property
    def mission(self) -> dict[str, Any]:
        """The first ``mission`` metadata record, decoded (empty dict if none)."""
        return find_mission(self.metadata)

    @property
    def start_unix_ns(self) -> int:
        """Mission start from the metadata, else the first message's log time, else 0."""
        first = self.messages[0].log_time_ns if self.messages else None
        return mission_start_unix_ns(self.mission, first)

    def t_s(self, msg: LogMessage) -> float:
        """Seconds since mission start of a message."""
        return (msg.log_time_ns - self.start_unix_ns) / 1e9

    def topic(self, name: str) -> list[LogMessage]:
        return [m for m in self.messages if m.topic == name]

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(self.channels, 0)
        for m in self.messages:
            out[m.topic] = out.get(m.topic, 0) + 1
        return out

    def duration_s(self) -> float:
        if not self.messages:
            return 0.0
        return (self.messages[-1].log_time_ns - self.messages[0].log_time_ns) / 1e9


def read_log(source: Source) -> FlightLog:
    """Read a flight log from a path, bytes or a binary stream (see module docstring).

    Raises :class:`LogFormatError` if it is not an MCAP file at all, or is cut before its
    header.
    """
    reader = LogReader(source)
    messages = list(reader.messages())
    messages.sort(key=lambda m: m.log_time_ns)
    info = reader.info
    return FlightLog(
        messages=messages,
        channels=info.channels,
        metadata=info.metadata,
        truncated=info.truncated,
        profile=info.profile,
        stop_reason=info.stop_reason,
    )


def decoded(messages: Iterable[LogMessage], topic: str) -> list[tuple[int, dict[str, Any]]]:
    """(log_time_ns, decoded dict) of every message on ``topic``, in order."""
    return [(m.log_time_ns, m.data) for m in messages if m.topic == topic]
