"""Streaming flight-log reading: records one chunk at a time, never the whole file.

A pass reads the file in file order with the mcap library's ``StreamReader`` (so it needs
neither summary nor footer: a file cut short reads up to its last complete chunk, exactly
as :func:`bridge.flightlog.reader.read_log` does, which is built on it). Memory is one
chunk at a time.

Two orders:

* :meth:`LogReader.messages`: file order, one pass. Per channel that is log-time order
  for our writer (it clamps each channel's times to be monotonic), but not across
  channels: a bridge logs a setpoint at the instant its step began and an estimate at the
  filter's time, after messages stamped later.
* :meth:`LogReader.time_ordered`: log-time order, stable (equal times keep file order),
  the order of ``read_log(...).messages``. A first pass (:meth:`LogReader.scan`) notes the
  earliest log time in every chunk; the second holds the messages read so far and hands
  on those no later than the earliest time of any chunk still to come. No assumption on
  how late a message may be: what is held is the messages of chunks that overlap in time,
  for a bridge's file about one chunk (1 s of log time, at most 256 KiB).
"""

from __future__ import annotations

import io
import struct
from bisect import bisect_right
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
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
from bridge.flightlog.message import ChannelInfo, LogMessage
from bridge.flightlog.metadata import find_mission, mission_start_unix_ns

__all__ = ["LogInfo", "LogReader", "Source"]

Source = str | Path | bytes | IO[bytes]

_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


@dataclass
class LogInfo:
    """What a pass learned besides the messages (complete once the pass has ended).

    ``truncated``: reading stopped before the footer, for the reason in ``stop_reason``.
    ``group_min_ns``: the earliest log time of each chunk (or top-level message) that
    holds messages, in file order; ``first_log_time_ns`` the earliest of all."""

    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    truncated: bool = True
    profile: str = ""
    stop_reason: str = ""
    group_min_ns: list[int] = field(default_factory=list)
    messages: int = 0

    @property
    def mission(self) -> dict[str, Any]:
        """The first ``mission`` metadata record, decoded (empty dict if none)."""
        return find_mission(self.metadata)

    @property
    def first_log_time_ns(self) -> int | None:
        return min(self.group_min_ns) if self.group_min_ns else None

    @property
    def start_unix_ns(self) -> int:
        """Mission start from the metadata, else the earliest log time, else 0."""
        return mission_start_unix_ns(self.mission, self.first_log_time_ns)


@dataclass
class _PassState:
    """The schemas and channels seen so far in one pass, by id."""

    info: LogInfo
    name: str
    schemas: dict[int, Schema] = field(default_factory=dict)
    # channel id -> (topic, schema name of the topic's first channel, message encoding,
    # whether its messages are wanted)
    channels: dict[int, tuple[str, str, str, bool]] = field(default_factory=dict)
    wanted: Callable[[str], bool] | None = None

    def add_schema(self, record: Schema) -> None:
        self.schemas[record.id] = record

    def add_channel(self, record: Channel) -> None:
        sc = self.schemas.get(record.schema_id)
        info = self.info.channels.setdefault(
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
        keep = self.wanted is None or self.wanted(record.topic)
        self.channels[record.id] = (record.topic, info.schema_name, record.message_encoding, keep)

    def channel(self, channel_id: int) -> tuple[str, str, str, bool]:
        ch = self.channels.get(channel_id)
        if ch is None:
            raise LogFormatError(f"{self.name}: message on unknown channel {channel_id}")
        return ch


class _StreamReader(StreamReader):
    """The library's reader, skipping message index records: a pass in file order has no
    use for them, and parsing them field by field took a fifth of a merge."""

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode == Opcode.MESSAGE_INDEX:
            return None  # the caller skips the record's unread bytes
        return super()._read_record(opcode, length)


def _chunk_payload(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        return bytes(zstandard.decompress(chunk.data, chunk.uncompressed_size))
    if chunk.compression == "lz4":
        return bytes(lz4.frame.decompress(chunk.data))
    if chunk.compression == "":
        return bytes(chunk.data)
    raise LogFormatError(f"unsupported chunk compression {chunk.compression!r}")


def _read_chunk(
    chunk: Chunk, state: _PassState, out: list[LogMessage] | None
) -> tuple[int | None, Exception | None]:
    """Walk the records of a chunk: schemas and channels into ``state``, messages into
    ``out`` (None: only their earliest log time is wanted). Messages are unpacked with one
    struct call each (the library's per-field reads cost ~15 us a message). Returns the
    earliest log time (None: no message) and the error that ended the chunk early, if any:
    the messages before it count, as in a file cut short."""
    first: int | None = None
    try:
        buf = _chunk_payload(chunk)
        off, end_all = 0, len(buf)
        channels = state.channels
        while off + _RECORD_HEAD.size <= end_all:
            opcode, length = _RECORD_HEAD.unpack_from(buf, off)
            body = off + _RECORD_HEAD.size
            end = body + length
            if end > end_all:
                raise LogFormatError("record overruns its chunk")
            if opcode == Opcode.MESSAGE:
                channel_id, _, t, _ = _MESSAGE_HEAD.unpack_from(buf, body)
                ch = channels.get(channel_id)
                topic, schema_name, encoding, keep = ch or state.channel(channel_id)
                if out is not None and keep:
                    raw = buf[body + _MESSAGE_HEAD.size : end]
                    out.append(LogMessage(topic, schema_name, t, raw, encoding))
                if first is None or t < first:
                    first = t
                state.info.messages += 1
            elif opcode == Opcode.SCHEMA:
                state.add_schema(Schema.read(ReadDataStream(io.BytesIO(buf[body:end]))))
            elif opcode == Opcode.CHANNEL:
                state.add_channel(Channel.read(ReadDataStream(io.BytesIO(buf[body:end]))))
            off = end
    except Exception as exc:  # the caller ends the pass with it
        return first, exc
    return first, None


def _groups(
    stream: IO[bytes], name: str, info: LogInfo, build: bool, wanted: Callable[[str], bool] | None
) -> Iterator[list[LogMessage]]:
    """One pass over ``stream``: fills ``info``; yields the messages of each chunk (or
    top-level message) that holds any, in file order (``build`` False: yields nothing,
    ``info`` still gets every chunk's earliest log time; ``wanted``: only the messages of
    the topics it accepts are built). Tolerant as described in
    :mod:`bridge.flightlog.reader`."""
    state = _PassState(info, name, wanted=wanted)
    started = False
    try:
        for record in _StreamReader(stream, emit_chunks=True, record_size_limit=1 << 30).records:
            started = True
            if isinstance(record, Chunk):
                out: list[LogMessage] | None = [] if build else None
                first, err = _read_chunk(record, state, out)
                if first is not None:
                    info.group_min_ns.append(first)
                if out:
                    yield out
                if err is not None:
                    raise err
            elif isinstance(record, Schema):
                state.add_schema(record)
            elif isinstance(record, Channel):
                state.add_channel(record)
            elif isinstance(record, Message):
                topic, schema_name, encoding, keep = state.channel(record.channel_id)
                info.group_min_ns.append(record.log_time)
                info.messages += 1
                if build and keep:
                    yield [
                        LogMessage(
                            topic, schema_name, record.log_time, bytes(record.data), encoding
                        )
                    ]
            elif isinstance(record, Metadata):
                info.metadata.append((record.name, dict(record.metadata)))
            elif isinstance(record, Footer):
                info.truncated = False
                break
            elif hasattr(record, "profile"):
                info.profile = str(record.profile)
    except Exception as exc:
        # A partial last record ends the readable part (EndOfFile); so does a corrupt
        # record (struct/zstd/lz4 errors, a message on an unknown channel). Failing before
        # the first record means it was never an MCAP file.
        if not started or isinstance(exc, InvalidMagic):
            raise LogFormatError(f"{name}: not an MCAP file ({exc})") from exc
        info.truncated = True
        info.stop_reason = (
            "file ends before its footer" if isinstance(exc, EndOfFile) else repr(exc)
        )
    if info.truncated and not info.stop_reason:
        info.stop_reason = "no footer"


def _log_time(m: LogMessage) -> int:
    return m.log_time_ns


class LogReader:
    """A flight log read in passes, each from the file's start (see the module docstring).

    ``source``: a path, bytes, or a binary stream (a stream must be seekable for more than
    one pass). ``info`` describes the last completed pass; :meth:`scan` fills it without
    building messages.
    """

    def __init__(self, source: Source) -> None:
        self.source = source
        self.name = str(source) if isinstance(source, (str, Path)) else "<bytes>"
        self._origin: int | None = None  # where a stream's passes start
        if not isinstance(source, (str, Path, bytes, bytearray)):
            self.name = "<stream>"
            self._origin = source.tell() if source.seekable() else None
        self.info = LogInfo()
        self._scanned: LogInfo | None = None
        self._passes = 0

    def _open(self) -> IO[bytes]:
        src = self.source
        if isinstance(src, (str, Path)):
            try:
                return open(src, "rb")  # closed by the pass
            except OSError as exc:
                raise LogFormatError(f"{src}: cannot open: {exc.strerror or exc}") from exc
        if isinstance(src, (bytes, bytearray)):
            return io.BytesIO(bytes(src))
        if self._passes and self._origin is None:
            raise LogFormatError(f"{self.name}: a second pass needs a seekable stream")
        if self._origin is not None:
            src.seek(self._origin)
        return src

    def _pass(
        self, build: bool, wanted: Callable[[str], bool] | None = None
    ) -> Iterator[list[LogMessage]]:
        stream = self._open()
        self._passes += 1
        info = LogInfo()
        try:
            yield from _groups(stream, self.name, info, build, wanted)
        finally:
            if stream is not self.source:
                stream.close()
        self.info = info

    def messages(self, wanted: Callable[[str], bool] | None = None) -> Iterator[LogMessage]:
        """Every message in file order (one pass); ``info`` is complete at the end (it
        counts every message). ``wanted``: only the topics it accepts (the others are
        skipped without a copy of their bytes)."""
        for group in self._pass(build=True, wanted=wanted):
            yield from group

    def scan(self) -> LogInfo:
        """A pass that reads channels, metadata, truncation and each chunk's earliest log
        time, without building messages (the first half of :meth:`time_ordered`)."""
        for _ in self._pass(build=False):
            pass
        self._scanned = self.info
        return self.info

    def time_ordered(self) -> Iterator[LogMessage]:
        """Every message in log-time order, stable (see the module docstring). Scans first
        unless :meth:`scan` was called."""
        scanned = self._scanned if self._scanned is not None else self.scan()
        # later[g]: the earliest log time of any chunk after chunk g (None: no more)
        later: list[int | None] = [None] * len(scanned.group_min_ns)
        nxt: int | None = None
        for g in range(len(later) - 1, -1, -1):
            later[g] = nxt
            t = scanned.group_min_ns[g]
            nxt = t if nxt is None else min(nxt, t)
        held: list[LogMessage] = []
        for g, group in enumerate(self._pass(build=True)):
            if g == len(later):
                break  # no further than the scan read (a file being written may have grown)
            held.extend(group)
            held.sort(key=_log_time)  # stable: what was held comes first on ties
            bound = later[g]
            if bound is None:
                continue
            k = bisect_right(held, bound, key=_log_time)
            if k:
                yield from held[:k]
                del held[:k]
        yield from held
