"""Streaming reads and the streaming merge agree with the in-memory ones, message for
message and byte for byte, on out-of-order and cut-short files."""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import IO

import pytest
from flightlog_helpers import circle_positions, static_flight

from bridge.flightlog import FlightLogWriter
from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.merge import merge, merge_logs
from bridge.flightlog.reader import LogMessage, read_log
from bridge.flightlog.stream import LogReader


def _flights(tmp_path: Path) -> list[Path]:
    """Three files: one vehicle, two vehicles whose clocks differ by 0.35 s (so file order
    is not log-time order across channels, with ties), and a copy cut at 2/3."""
    q = circle_positions([0, 90, 180], [50, 50, 50])
    one, two = tmp_path / "one.mcap", tmp_path / "two.mcap"
    static_flight(one, q[:1], duration_s=8.0, sysids=[1])
    static_flight(two, q[1:], duration_s=8.0, sysids=[2, 3], time_offset_s=[0.0, 0.35])
    data = two.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    return [one, two, cut]


def _key(m: LogMessage) -> tuple[str, str, int, bytes, str]:
    return (m.topic, m.schema_name, m.log_time_ns, m.raw, m.encoding)


def test_time_ordered_is_read_log_order_and_file_order_is_not(tmp_path: Path) -> None:
    for path in _flights(tmp_path):
        whole = read_log(path)
        reader = LogReader(path)
        ordered = list(reader.time_ordered())
        assert [_key(m) for m in ordered] == [_key(m) for m in whole.messages]
        assert reader.info.truncated == whole.truncated
        assert reader.info.stop_reason == whole.stop_reason
        assert reader.info.channels == whole.channels
        assert reader.info.metadata == whole.metadata
        assert reader.info.messages == len(whole.messages)
        assert reader.info.start_unix_ns == whole.start_unix_ns
    file_order = [m.log_time_ns for m in LogReader(tmp_path / "two.mcap").messages()]
    assert file_order != sorted(file_order)  # the ordering had work to do
    assert read_log(tmp_path / "cut.mcap").truncated


def test_streaming_merge_writes_the_bytes_of_the_in_memory_merge(tmp_path: Path) -> None:
    inputs = _flights(tmp_path)
    streamed, in_memory = tmp_path / "streamed.mcap", tmp_path / "in_memory.mcap"
    counts = merge(inputs, streamed)
    expected = merge_logs([read_log(p) for p in inputs], [str(p) for p in inputs], in_memory)
    assert counts == expected
    assert streamed.read_bytes() == in_memory.read_bytes()
    merged = read_log(streamed)
    assert not merged.truncated
    assert len(merged.messages) == sum(len(read_log(p).messages) for p in inputs)


def test_a_late_message_far_back_is_still_ordered(tmp_path: Path) -> None:
    """Nothing bounds how late a message may be logged: one stamped 5 s in the past, five
    chunks later, still comes out in its place."""
    path = tmp_path / "late.mcap"
    with FlightLogWriter(path, {"n": 1}, 0, chunk_duration_s=0.5) as log:
        for k in range(100):
            log.vehicle_state(1, k * 0.1, north_m=float(k), east_m=0.0, down_m=-20.0)
            if k == 80:
                log.event(3.0, "info", 1, "late")
    file_order = [m.log_time_ns for m in LogReader(path).messages()]
    assert file_order != sorted(file_order)
    ordered = [m.log_time_ns for m in LogReader(path).time_ordered()]
    assert ordered == sorted(file_order)
    assert ordered == [m.log_time_ns for m in read_log(path).messages]


def test_stream_sources_and_errors(tmp_path: Path) -> None:
    path = _flights(tmp_path)[0]
    data = path.read_bytes()
    n = len(read_log(path).messages)
    assert sum(1 for _ in LogReader(data).time_ordered()) == n
    assert sum(1 for _ in LogReader(io.BytesIO(data)).time_ordered()) == n  # seeks back
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        list(LogReader(b"not a log at all").messages())
    with pytest.raises(LogFormatError, match="cannot open"):
        list(LogReader(tmp_path / "missing.mcap").messages())


def test_the_merge_chunk_builder_writes_the_library_bytes() -> None:
    """merge packs each message record in one call; the file is the library's, byte for
    byte (chunks, message indexes, summary)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from bridge.flightlog.merge import _writer

    def write(make: Callable[[IO[bytes]], Writer]) -> bytes:
        buf = io.BytesIO()
        w = make(buf)
        w.start(profile="", library="test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        chans = [w.register_channel(f"/t{i}", "json", sid) for i in range(3)]
        for k in range(3000):  # several 1 MiB chunks, times going back across channels
            data = b'{"k":%d,"pad":"%s"}' % (k, b"x" * (k % 700))
            w.add_message(chans[k % 3], log_time=10**18 + k * 997 - (k % 3) * 5000,
                          data=data, publish_time=k, sequence=k % 7)  # fmt: skip
        w.finish()
        return buf.getvalue()

    library = write(lambda s: Writer(s, chunk_size=1 << 20, compression=CompressionType.ZSTD))
    summary = make_reader(io.BytesIO(library)).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.chunk_count >= 2
    assert write(_writer) == library


def test_info_streams_and_reports_what_the_whole_log_says(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bridge.flightlog.cli import main

    for path in _flights(tmp_path)[1:]:  # out of order, and cut short
        whole = read_log(path)
        assert main(["info", str(path), "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["messages"] == len(whole.messages)
        assert out["duration_s"] == whole.duration_s()
        assert out["truncated"] == whole.truncated and out["stop_reason"] == whole.stop_reason
        assert {t: v["count"] for t, v in out["topics"].items()} == whole.counts()
        assert out["mission"] == whole.mission


def test_time_ordered_reads_no_further_than_its_scan(tmp_path: Path) -> None:
    """A file still being written may grow between the scan and the second pass; the
    messages handed on are those the scan counted (merge wrote their channels)."""
    path = _flights(tmp_path)[0]
    data = path.read_bytes()
    grown = tmp_path / "grown.mcap"
    grown.write_bytes(data[: len(data) // 2])
    reader = LogReader(grown)
    scanned = reader.scan()
    assert scanned.truncated
    grown.write_bytes(data)  # the writer went on
    assert sum(1 for _ in reader.time_ordered()) == scanned.messages
    assert scanned.messages < len(read_log(path).messages)


def test_merge_falls_back_to_the_library_writer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """If the library's private names change, merge writes with the library's own writer:
    the same file, only slower."""
    from bridge.flightlog import merge as merge_module

    inputs = _flights(tmp_path)
    fast = tmp_path / "fast.mcap"
    merge(inputs, fast)

    class Renamed:
        def __init__(self, stream: IO[bytes]) -> None:
            raise AttributeError("_Writer__statistics")

    monkeypatch.setattr(merge_module, "_MergeWriter", Renamed)
    assert type(merge_module._writer(io.BytesIO())).__name__ == "Writer"
    plain = tmp_path / "plain.mcap"
    merge(inputs, plain)
    assert plain.read_bytes() != b"" and plain.read_bytes() == fast.read_bytes()
