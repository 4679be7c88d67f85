"""Tolerant MCAP flight-log reader.

Reads records in file order with the mcap library's ``StreamReader``, so it needs neither
the summary section nor the footer: a file whose writer was killed (SIGKILL, power loss)
reads up to its last complete chunk and is flagged ``truncated``. Finalized files read the
same way. Messages are returned in log-time order (stable, so per-channel write order is
kept for equal times).
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.metadata import MISSION, decode_mission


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
        try:
            value = json.loads(self.raw)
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
        for name, values in self.metadata:
            if name == MISSION:
                return decode_mission(values)
        return {}

    @property
    def start_unix_ns(self) -> int:
        """Mission start from the metadata, else the first message's log time, else 0."""
        start = self.mission.get("start_unix_ns")
        if isinstance(start, int):
            return start
        return self.messages[0].log_time_ns if self.messages else 0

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


_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_payload(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        return bytes(zstandard.decompress(chunk.data, chunk.uncompressed_size))
    if chunk.compression == "lz4":
        return bytes(lz4.frame.decompress(chunk.data))
    if chunk.compression == "":
        return bytes(chunk.data)
    raise LogFormatError(f"unsupported chunk compression {chunk.compression!r}")


def _chunk_records(chunk: Chunk) -> Iterator[Any]:
    """The records inside a chunk. Messages are unpacked with one struct call each: the
    library's per-field reads cost ~15 us a message, which dominated merge and analyze."""
    buf = _chunk_payload(chunk)
    off, end_all = 0, len(buf)
    while off + _RECORD_HEAD.size <= end_all:
        opcode, length = _RECORD_HEAD.unpack_from(buf, off)
        body = off + _RECORD_HEAD.size
        end = body + length
        if end > end_all:
            raise LogFormatError("record overruns its chunk")
        if opcode == Opcode.MESSAGE:
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(buf, body)
            yield Message(
                channel_id=channel_id,
                sequence=sequence,
                log_time=log_time,
                publish_time=publish_time,
                data=buf[body + _MESSAGE_HEAD.size : end],
            )
        elif opcode == Opcode.SCHEMA:
            yield Schema.read(ReadDataStream(io.BytesIO(buf[body:end])))
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(ReadDataStream(io.BytesIO(buf[body:end])))
        off = end


def _records(stream: IO[bytes]) -> Iterator[Any]:
    for record in StreamReader(stream, emit_chunks=True, record_size_limit=1 << 30).records:
        if isinstance(record, Chunk):
            yield from _chunk_records(record)
        else:
            yield record


def read_log(source: str | Path | bytes | IO[bytes]) -> FlightLog:
    """Read a flight log from a path, bytes or a binary stream (see module docstring).

    Raises :class:`LogFormatError` if it is not an MCAP file at all, or is cut before its
    header.
    """
    if isinstance(source, (str, Path)):
        try:
            with open(source, "rb") as fh:
                return _read(fh, str(source))
        except OSError as exc:
            raise LogFormatError(f"{source}: cannot open: {exc.strerror or exc}") from exc
    if isinstance(source, (bytes, bytearray)):
        return _read(io.BytesIO(bytes(source)), "<bytes>")
    return _read(source, "<stream>")


def _read(stream: IO[bytes], name: str) -> FlightLog:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    infos: dict[str, ChannelInfo] = {}
    messages: list[LogMessage] = []
    metadata: list[tuple[str, dict[str, str]]] = []
    truncated = True
    stop_reason = ""
    profile = ""
    records = _records(stream)
    started = False
    try:
        for record in records:
            started = True
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                sc = schemas.get(record.schema_id)
                infos.setdefault(
                    record.topic,
                    ChannelInfo(
                        topic=record.topic,
                        message_encoding=record.message_encoding,
                        schema_name=sc.name if sc else "",
                        schema_encoding=sc.encoding if sc else "",
                        schema_data=bytes(sc.data) if sc else b"",
                        metadata=dict(record.metadata),
                    ),
                )
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None:
                    raise LogFormatError(f"{name}: message on unknown channel {record.channel_id}")
                info = infos[ch.topic]
                messages.append(
                    LogMessage(
                        topic=ch.topic,
                        schema_name=info.schema_name,
                        log_time_ns=record.log_time,
                        raw=bytes(record.data),
                        encoding=ch.message_encoding,
                    )
                )
            elif isinstance(record, Metadata):
                metadata.append((record.name, dict(record.metadata)))
            elif isinstance(record, Footer):
                truncated = False
                break
            elif hasattr(record, "profile"):
                profile = str(record.profile)
    except Exception as exc:
        # A partial last record ends the readable part (EndOfFile); so does a corrupt
        # record (struct/zstd/lz4 errors, a message on an unknown channel). Failing before
        # the first record means it was never an MCAP file.
        if not started or isinstance(exc, InvalidMagic):
            raise LogFormatError(f"{name}: not an MCAP file ({exc})") from exc
        truncated = True
        stop_reason = "file ends before its footer" if isinstance(exc, EndOfFile) else repr(exc)
    messages.sort(key=lambda m: m.log_time_ns)
    if truncated and not stop_reason:
        stop_reason = "no footer"
    return FlightLog(
        messages=messages,
        channels=infos,
        metadata=metadata,
        truncated=truncated,
        profile=profile,
        stop_reason=stop_reason,
    )


def decoded(messages: Iterable[LogMessage], topic: str) -> list[tuple[int, dict[str, Any]]]:
    """(log_time_ns, decoded dict) of every message on ``topic``, in order."""
    return [(m.log_time_ns, m.data) for m in messages if m.topic == topic]


def bad_message(msg: LogMessage, exc: Exception) -> LogFormatError:
    """The error for a message that lacks a field or holds a wrong type."""
    what = f"missing field {exc}" if isinstance(exc, KeyError) else str(exc)
    return LogFormatError(f"{msg.topic} at log time {msg.log_time_ns}: {what}")
