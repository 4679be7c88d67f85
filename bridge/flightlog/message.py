"""The message and channel types the flight-log readers return."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from bridge.flightlog.errors import LogFormatError

_DECODE = json.JSONDecoder().decode


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One message: topic, schema name, log time (Unix ns), encoding and raw bytes.

    ``data`` decodes the JSON on every access (not cached: a flight holds ~10^5 messages
    and keeping every decoded dict would triple the memory); bind it once per message.
    """

    topic: str
    schema_name: str
    log_time_ns: int
    raw: bytes
    encoding: str = "json"

    @property
    def data(self) -> dict[str, Any]:
        """The decoded JSON object."""
        if self.encoding != "json":
            raise LogFormatError(f"{self.topic}: message encoding {self.encoding!r} is not json")
        raw = self.raw
        try:
            # What json.loads does with bytes, without its encoding detection when the
            # bytes start like UTF-8 JSON (our writer's): a fifth of the decode.
            if raw[:1] == b"{" and raw[1:2] != b"\x00":
                value = _DECODE(raw.decode("utf-8", "surrogatepass"))
            else:
                value = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise LogFormatError(f"{self.topic}: message is not JSON: {exc}") from exc
        if not isinstance(value, dict):
            raise LogFormatError(f"{self.topic}: message is not a JSON object")
        return value


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str]


def bad_message(msg: LogMessage, exc: Exception) -> LogFormatError:
    """The error for a message that lacks a field or holds a wrong type."""
    what = f"missing field {exc}" if isinstance(exc, KeyError) else str(exc)
    return LogFormatError(f"{msg.topic} at log time {msg.log_time_ns}: {what}")
