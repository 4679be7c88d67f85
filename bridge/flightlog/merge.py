"""Merge per-vehicle flight logs into one flight file.

Each bridge logs its own vehicle (``nf-bridge --log``); the harness merges the files when
the flight ends. Inputs are read with the tolerant reader, so a bridge that was killed
still contributes everything up to its last chunk.

:func:`merge` streams: a first pass over each input (:meth:`LogReader.scan`) reads its
channels, metadata and whether it was cut short, which go into the output before any
message; then a k-way merge (``heapq.merge``) of every input's messages in log-time order
(:meth:`LogReader.time_ordered`) writes them. Memory is the chunks being read and the one
being written, not the flight. :func:`merge_logs` merges logs already in memory and
writes the same bytes.

Rules:

* Messages of all inputs are written in log-time order; equal times keep input order,
  then per-input order (stable), so per-channel order is preserved.
* One channel per topic. A topic that appears in several inputs (``/events``,
  ``/target/state``) becomes one channel; a topic whose schema name differs between inputs
  raises :class:`TopicTypeError`. Schemas are deduplicated by (name, encoding, data).
* Metadata: identical records are kept once. The merged ``mission`` record holds every
  key on which all inputs that carry it agree (per-vehicle keys such as
  ``vehicle_index`` or ``connect`` drop out); the ``merge`` record lists the inputs, which
  were truncated, and under ``mission_differs`` each disagreeing key's value per input.
* The output is written to a temporary file beside it and renamed into place.
"""

from __future__ import annotations

import heapq
import json
import logging
import os
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Protocol

from mcap._chunk_builder import ChunkBuilder
from mcap.opcode import Opcode
from mcap.records import Message, MessageIndex, Statistics
from mcap.writer import CompressionType, Writer

from bridge.flightlog.errors import LogFormatError, TopicTypeError
from bridge.flightlog.message import ChannelInfo, LogMessage
from bridge.flightlog.metadata import LOG_FORMAT, MISSION, REQUIRED_MISSION_KEYS, encode_mission
from bridge.flightlog.reader import FlightLog
from bridge.flightlog.stream import LogReader

log = logging.getLogger(__name__)

_CHUNK_NS = 1_000_000_000


_MESSAGE_RECORD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, times
_MESSAGE_FIELDS = 2 + 4 + 8 + 8


class _ChunkBuilder(ChunkBuilder):
    """The library's chunk builder, packing a message record in one call: the bytes of
    ``Message.write`` (which makes seven calls and seeks back for the length) at about a
    third of its cost; a long merge writes millions of messages."""

    def add_message(self, message: Message) -> None:
        self.add(message.channel_id, message.log_time, message.data, message.publish_time,
                 message.sequence)  # fmt: skip

    def add(self, cid: int, t: int, data: bytes, publish_time: int, sequence: int) -> None:
        self.message_start_time = t if self.num_messages == 0 else min(self.message_start_time, t)
        self.message_end_time = max(self.message_end_time, t)
        index = self.message_indices.get(cid)
        if index is None:
            index = self.message_indices[cid] = MessageIndex(channel_id=cid, records=[])
        records = self.record_writer
        index.records.append((t, records.count))
        self.num_messages += 1
        size = _MESSAGE_FIELDS + len(data)
        head = _MESSAGE_RECORD.pack(Opcode.MESSAGE, size, cid, sequence, t, publish_time)
        records.write(head + data)


class _MergeWriter(Writer):
    """The library's writer with :class:`_ChunkBuilder` and an ``add_message`` that does
    what the library's does (statistics, the chunk, closing a full one) without building
    a ``Message`` per call. Written against mcap 1.x's private names, and tested to write
    the library's bytes."""

    def __init__(self, stream: IO[bytes]) -> None:
        super().__init__(stream, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self._builder = _ChunkBuilder()
        self._Writer__chunk_builder = self._builder
        # mcap 1.x's private names (mypy does not see name-mangled attributes)
        self._stats: Statistics = self._Writer__statistics  # type: ignore[attr-defined]
        self._limit: int = self._Writer__chunk_size  # type: ignore[attr-defined]
        self._finalize: Callable[[], None] = self._Writer__finalize_chunk  # type: ignore[attr-defined]

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        stats = self._stats
        if stats.message_count == 0:
            stats.message_start_time = log_time
        else:
            stats.message_start_time = min(log_time, stats.message_start_time)
        stats.message_end_time = max(log_time, stats.message_end_time)
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        builder = self._builder
        builder.add(channel_id, log_time, data, publish_time, sequence)
        if builder.count > self._limit:
            self._finalize()


def _writer(stream: IO[bytes]) -> Writer:
    """The merge's writer: zstd chunks of up to 1 MiB, written fast (:class:`_MergeWriter`),
    or by the library's own writer (the same bytes, slower) if its private names changed."""
    try:
        return _MergeWriter(stream)
    except AttributeError:
        return Writer(stream, chunk_size=1 << 20, compression=CompressionType.ZSTD)


class _Input(Protocol):
    """What merging needs of an input besides its messages (a FlightLog or a LogInfo)."""

    @property
    def channels(self) -> Mapping[str, ChannelInfo]: ...
    @property
    def metadata(self) -> Sequence[tuple[str, dict[str, str]]]: ...
    @property
    def truncated(self) -> bool: ...
    @property
    def mission(self) -> dict[str, Any]: ...


def merge_logs(logs: Sequence[FlightLog], names: Sequence[str], out: Path) -> dict[str, int]:
    """Write ``logs`` (in memory) merged into ``out``; returns message counts per topic."""
    tagged: list[tuple[int, int, LogMessage]] = []
    for i, lg in enumerate(logs):
        tagged.extend((m.log_time_ns, i, m) for m in lg.messages)
    tagged.sort(key=lambda x: (x[0], x[1]))
    return _write_merged(logs, names, (m for _, _, m in tagged), out)


def _log_time(m: LogMessage) -> int:
    return m.log_time_ns


def _write_merged(
    inputs: Sequence[_Input], names: Sequence[str], messages: Iterable[LogMessage], out: Path
) -> dict[str, int]:
    """Write the metadata and channels of ``inputs``, then ``messages`` (merged, in log-time
    order), to a temporary file renamed to ``out``; returns message counts per topic."""
    if not inputs:
        raise LogFormatError("merge needs at least one input")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    counts: dict[str, int] = {}
    try:
        with open(tmp, "wb") as fh:
            writer = _writer(fh)
            writer.start(profile="", library=f"{LOG_FORMAT} merge (mcap-python)")
            _write_metadata(writer, inputs, names)
            channels = _register(writer, inputs, names)
            chunk_start: int | None = None
            for m in messages:
                t_ns = m.log_time_ns
                writer.add_message(channels[m.topic], log_time=t_ns, data=m.raw, publish_time=t_ns)
                counts[m.topic] = counts.get(m.topic, 0) + 1
                if chunk_start is None:
                    chunk_start = t_ns
                elif t_ns - chunk_start >= _CHUNK_NS:
                    writer.flush()
                    chunk_start = None
            writer.finish()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return counts


def _register(writer: Writer, logs: Sequence[_Input], names: Sequence[str]) -> dict[str, int]:
    schema_ids: dict[tuple[str, str, bytes], int] = {}
    channel_ids: dict[str, int] = {}
    channel_schema: dict[str, tuple[str, str]] = {}
    for lg, name in zip(logs, names, strict=True):
        for topic, info in lg.channels.items():
            if topic in channel_schema:
                first_name, first_file = channel_schema[topic]
                if first_name != info.schema_name:
                    raise TopicTypeError(topic, f"{first_name} (in {first_file})", info.schema_name)
                continue
            key = (info.schema_name, info.schema_encoding, info.schema_data)
            sid = 0
            if info.schema_name or info.schema_data:
                sid = schema_ids.get(key, 0)
                if sid == 0:
                    sid = writer.register_schema(
                        info.schema_name, info.schema_encoding, info.schema_data
                    )
                    schema_ids[key] = sid
            channel_ids[topic] = writer.register_channel(
                topic, info.message_encoding, sid, info.metadata
            )
            channel_schema[topic] = (info.schema_name, name)
    return channel_ids


def merged_mission(
    missions: Sequence[dict[str, Any]],
) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """(mission, differing): every key on whose value all inputs that have it agree, and
    for the other keys the value of each input (None where absent)."""
    keys: dict[str, None] = {}
    for m in missions:
        keys.update(dict.fromkeys(m))
    agreed: dict[str, Any] = {}
    differing: dict[str, list[Any]] = {}
    for key in keys:
        values = [m[key] for m in missions if key in m]
        if all(v == values[0] for v in values):
            agreed[key] = values[0]
        else:
            differing[key] = [m.get(key) for m in missions]
    return agreed, differing


def _write_metadata(writer: Writer, logs: Sequence[_Input], names: Sequence[str]) -> None:
    seen: list[tuple[str, dict[str, str]]] = []
    missions = [lg.mission for lg in logs if any(n == MISSION for n, _ in lg.metadata)]
    differing: dict[str, list[Any]] = {}
    if missions:
        mission, differing = merged_mission(missions)
        important = sorted(set(differing) & set(REQUIRED_MISSION_KEYS))
        if important:
            log.warning("merge: inputs disagree on %s; analysis will lack them", important)
        writer.add_metadata(MISSION, encode_mission(mission))
    for lg in logs:
        for rec_name, values in lg.metadata:
            if rec_name == MISSION or (rec_name, values) in seen:
                continue
            seen.append((rec_name, values))
            writer.add_metadata(rec_name, values)
    writer.add_metadata(
        "merge",
        {
            "inputs": json.dumps(list(names)),
            "truncated": json.dumps([lg.truncated for lg in logs]),
            "mission_differs": json.dumps(differing, sort_keys=True),
        },
    )


def merge(inputs: Sequence[str | Path], output: str | Path) -> dict[str, int]:
    """Merge the MCAP files ``inputs`` into ``output`` (see module docstring)."""
    paths = [Path(p) for p in inputs]
    readers = [LogReader(p) for p in paths]
    infos = [r.scan() for r in readers]
    # heapq.merge is stable: equal times come in input order, then each input's order.
    merged = heapq.merge(*(r.time_ordered() for r in readers), key=_log_time)
    return _write_merged(infos, [str(p) for p in paths], merged, Path(output))
