"""``nf-log analyze`` streams (analysis.analyze_file): the same results, bit for bit, as
the analysis of the whole log in memory, on a flight written as the benchmark writes one
(bridges' files with raw MAVLink, ranges, lagged estimates, the harness's truth), merged,
unmerged and out of log-time order, and cut short."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from bridge.flightlog.analysis import FlightAnalysis, analyze_file, analyze_log, json_safe
from bridge.flightlog.cli import main
from bridge.flightlog.latency import command_latency, latency_from_series
from bridge.flightlog.merge import merge
from bridge.flightlog.reader import read_log
from bridge.flightlog.stream import LogReader

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_longlog.py"


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_longlog", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("flight")
    return list(_bench().write_flight(out, 3, 0.5))


def _concatenated(inputs: list[Path], mission: dict[str, str], out: Path) -> None:
    """All inputs' messages in one file, each input's after the previous one's: far from
    log-time order (the streaming analysis reads files in their own order)."""
    with open(out, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        w.add_metadata("mission", mission)
        channels: dict[str, int] = {}
        for path in inputs:
            reader = LogReader(path)
            for m in reader.messages():
                if m.topic not in channels:
                    info = reader_channel(path, m.topic)
                    sid = w.register_schema(info[0], "jsonschema", info[1])
                    channels[m.topic] = w.register_channel(m.topic, "json", sid)
                w.add_message(channels[m.topic], m.log_time_ns, m.raw, m.log_time_ns)
        w.finish()


def reader_channel(path: Path, topic: str) -> tuple[str, bytes]:
    info = read_log(path).channels[topic]
    return info.schema_name, info.schema_data


def _assert_same(a: FlightAnalysis, b: FlightAnalysis) -> None:
    assert json.dumps(json_safe(a.metrics)) == json.dumps(json_safe(b.metrics))
    for name in ("t_s", "q_ne_m", "speed_m_s", "target_ne_m", "vel_ne_m_s"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.sysids == b.sysids and a.cfg == b.cfg
    assert a.series.keys() == b.series.keys()
    for k in a.series:
        assert np.array_equal(a.series[k], b.series[k], equal_nan=True), k
    assert (a.tracking is None) == (b.tracking is None)
    if a.tracking is not None and b.tracking is not None:
        ta, tb = a.tracking, b.tracking
        assert np.array_equal(ta.pcrlb_m, tb.pcrlb_m, equal_nan=True)
        assert np.array_equal(ta.ranges.t_s, tb.ranges.t_s)
        assert np.array_equal(ta.ranges.vehicle_ned_m, tb.ranges.vehicle_ned_m)
        for sysid, est in ta.estimates.items():
            other = tb.estimates[sysid]
            assert np.array_equal(est.t_s, other.t_s) and np.array_equal(
                est.cov_ne_m2, other.cov_ne_m2
            )
            assert np.array_equal(ta.error_m[sysid], tb.error_m[sysid])


def _check(path: Path) -> dict[str, Any]:
    whole = read_log(path)
    in_memory = analyze_log(whole)
    streamed, series, info = analyze_file(path)
    _assert_same(streamed, in_memory)
    assert latency_from_series(series) == command_latency(whole)
    assert info.truncated == whole.truncated
    return json_safe(streamed.metrics)


def test_streamed_analysis_is_the_in_memory_one(flight: list[Path], tmp_path: Path) -> None:
    merged = tmp_path / "flight.mcap"
    merge(flight, merged)
    metrics = _check(merged)
    # the flight is one the metrics have something to say about
    assert metrics["pcrlb_m"] is not None and metrics["target_error_m"] is not None
    per, overall = command_latency(read_log(merged))
    assert overall is not None and sorted(per) == [1, 2, 3]
    assert overall.p50_s == pytest.approx(0.03, abs=2e-3)  # reports 30 ms after each step

    shuffled = tmp_path / "shuffled.mcap"
    _concatenated(flight, dict(read_log(merged).metadata[0][1]), shuffled)
    file_order = [m.log_time_ns for m in LogReader(shuffled).messages()]
    assert file_order != sorted(file_order)
    assert _check(shuffled) == metrics

    data = merged.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 3 // 5])
    cut_metrics = _check(cut)
    assert read_log(cut).truncated and cut_metrics != metrics


def test_analyze_cli_prints_the_in_memory_results(
    flight: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    merged = tmp_path / "flight.mcap"
    merge(flight, merged)
    assert main(["analyze", str(merged), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    whole = read_log(merged)
    a = analyze_log(whole)
    _, overall = command_latency(whole)
    assert overall is not None
    assert out["command_latency"] == overall.as_dict()
    assert out["samples"] == a.t_s.size and out["vehicles"] == [1, 2, 3]
    assert out["eta_d"] == a.metrics["eta_d"] and out["pcrlb_m"] == a.metrics["pcrlb_m"]


def test_the_bound_in_blocks_is_the_bound_in_one(
    flight: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fixed-target bound is summed in blocks (memory); the same additions in the same
    order as one cumulative sum, so the same numbers to the bit."""
    from bridge.flightlog import estimates

    merged = tmp_path / "flight.mcap"
    merge(flight, merged)
    whole = read_log(merged)
    one = analyze_log(whole).tracking
    monkeypatch.setattr(estimates, "_BOUND_BLOCK", 97)
    blocks = analyze_log(whole).tracking
    assert one is not None and blocks is not None
    assert one.ranges.t_s.size > 9 * 97  # many blocks
    assert np.array_equal(one.pcrlb_m, blocks.pcrlb_m, equal_nan=True)
    assert np.isfinite(one.pcrlb_m[-1])
