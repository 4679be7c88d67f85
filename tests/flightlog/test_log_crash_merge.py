"""Crash safety (a real writer process killed with SIGKILL) and merging per-vehicle logs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from flightlog_helpers import MISSION, START_NS, circle_positions, static_flight
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, make_reader

from bridge.flightlog import FlightLogWriter, TopicTypeError
from bridge.flightlog import schemas as sch
from bridge.flightlog.cli import main
from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.merge import merge
from bridge.flightlog.reader import read_log

DT_S = 0.01
# The child writes one state per 10 ms of sim time as fast as it can (paced lightly so the
# file grows steadily), 0.1 s chunks; the parent kills it once enough chunks are on disk.
CHILD = f"""
import sys, time
from bridge.flightlog import FlightLogWriter
log = FlightLogWriter(sys.argv[1], {MISSION!r}, {START_NS}, chunk_duration_s=0.1)
k = 0
while True:
    log.vehicle_state(1, k * {DT_S}, north_m=float(k), east_m=0.0, down_m=-20.0)
    k += 1
    if k % 50 == 0:
        time.sleep(0.002)
"""


@pytest.fixture
def writer_child(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], Path]]:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stderr=subprocess.PIPE)
    try:
        yield proc, path
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        assert proc.stderr is not None
        proc.stderr.close()


def _count_readable(path: Path) -> int:
    try:
        return len(read_log(path).topic("/vehicle/1/state"))
    except LogFormatError:  # not created yet, or header not yet on disk
        return 0


def test_sigkill_mid_write_is_readable_up_to_last_chunk(
    writer_child: tuple[subprocess.Popen[bytes], Path], capsys: pytest.CaptureFixture[str]
) -> None:
    proc, path = writer_child
    deadline = time.monotonic() + 30.0
    while _count_readable(path) < 2000:
        assert proc.poll() is None, "writer died on its own"
        assert time.monotonic() < deadline, "writer produced too little in 30 s"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL

    # 1. the mcap library's own streaming reader: messages until the torn tail
    north = []
    with open(path, "rb") as fh:
        reader = NonSeekingReader(fh)
        try:
            for _schema, channel, msg in reader.iter_messages(log_time_order=False):
                if channel.topic == "/vehicle/1/state":
                    north.append(json.loads(msg.data)["north_m"])
        except EndOfFile:
            pass  # no footer: the file ends in (or right after) the last chunk
    assert len(north) >= 2000
    # a contiguous prefix: nothing lost before the last chunk
    assert north == [float(k) for k in range(len(north))]

    # 2. our tolerant reader agrees and flags the file
    log = read_log(path)
    assert log.truncated and log.stop_reason == "file ends before its footer"
    states = log.topic("/vehicle/1/state")
    assert [m.data["north_m"] for m in states] == north
    assert log.mission["radius_m"] == 50.0
    times = [m.log_time_ns for m in states]
    assert times == sorted(times)
    assert times[-1] - times[0] == pytest.approx((len(north) - 1) * DT_S * 1e9, abs=1)

    # 3. nf-log says so, and analyses what is there
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["truncated"] is True and info["messages"] == len(log.messages)

    # 4. the seeking reader refuses (no summary) - which is why read_log exists
    with open(path, "rb") as fh, pytest.raises(McapError):
        make_reader(fh).get_summary()


def test_merge_orders_by_log_time_and_keeps_everything(tmp_path: Path) -> None:
    q = circle_positions([0, 120, 240], [50.0] * 3)
    inputs = []
    for j in range(3):
        p = tmp_path / f"v{j + 1}.mcap"
        mission = dict(MISSION, n=3, vehicle_index=j)  # per-vehicle key, as nf-bridge logs
        # each vehicle sampled at its own phase so the merged order interleaves
        static_flight(
            p,
            q[j : j + 1],
            duration_s=2.0,
            sysids=[j + 1],
            time_offset_s=[0.03 * j],
            mission=mission,
        )
        inputs.append(p)
    with FlightLogWriter(tmp_path / "events.mcap", dict(MISSION, n=3), START_NS) as log:
        log.event(0.5, "info", None, "harness: all bridges up")
    inputs.append(tmp_path / "events.mcap")
    out = tmp_path / "flight.mcap"
    counts = merge(inputs, out)
    assert counts["/vehicle/1/state"] == counts["/vehicle/3/state"] == 21
    assert counts["/target/state"] == 63  # every bridge logged the target
    assert counts["/events"] == 1

    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        topics = [c.topic for c in summary.channels.values()]
        assert len(topics) == len(set(topics))  # one channel per topic
        names = [s.name for s in summary.schemas.values()]
        assert len(names) == len(set(names))  # one schema record per type
        file_order = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert file_order == sorted(file_order)
    assert len(file_order) == sum(counts.values())
    assert meta["mission"]["n"] == "3"
    assert "vehicle_index" not in meta["mission"]  # disagreeing keys leave the mission ...
    differs = json.loads(meta["merge"]["mission_differs"])
    assert differs == {
        "vehicle_index": [0, 1, 2, None]
    }  # ... and are kept per input    assert json.loads(meta["merge"]["truncated"]) == [False] * 4
    merged = read_log(out)
    v2 = [m for m in merged.messages if m.topic == "/vehicle/2/state"]
    assert [m.log_time_ns for m in v2] == [
        START_NS + round((0.1 * k + 0.03) * 1e9) for k in range(21)
    ]
    np.testing.assert_allclose([v2[0].data["north_m"], v2[0].data["east_m"]], q[1])


def test_merge_refuses_conflicting_topic_types(tmp_path: Path) -> None:
    for name, schema in (("a", sch.TARGET_STATE), ("b", sch.VEHICLE_STATE)):
        with FlightLogWriter(tmp_path / f"{name}.mcap", MISSION, START_NS) as log:
            log.write("/x", schema, 0.0, {"t_s": 0.0})
    with pytest.raises(TopicTypeError):
        merge([tmp_path / "a.mcap", tmp_path / "b.mcap"], tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_merge_accepts_a_truncated_input(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    static_flight(full, circle_positions([0], [50.0]), duration_s=3.0, sysids=[1])
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    static_flight(tmp_path / "v2.mcap", circle_positions([90], [50.0]), duration_s=3.0, sysids=[2])
    out = tmp_path / "flight.mcap"
    counts = merge([cut, tmp_path / "v2.mcap"], out)
    assert 0 < counts["/vehicle/1/state"] < 31
    assert counts["/vehicle/2/state"] == 31
    assert json.loads(dict(read_log(out).metadata)["merge"]["truncated"]) == [True, False]


SIGNAL_CHILD = f"""
import signal, sys, time
from bridge.flightlog import FlightLogWriter
log = FlightLogWriter(sys.argv[1], {MISSION!r}, {START_NS}, chunk_duration_s=0.1)
# the handler closes the writer directly, possibly in the middle of a write
signal.signal(signal.SIGTERM, lambda *_: log.close())
signal.signal(signal.SIGINT, lambda *_: log.close())
k = 0
while not log.closed:
    log.vehicle_state(1, k * {DT_S}, north_m=float(k), east_m=0.0, down_m=-20.0)
    log.event(k * {DT_S}, "info", 1, "tick")
    k += 1
    if k % 50 == 0:
        time.sleep(0.002)
print(log.dropped_after_close, flush=True)
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_handler_close_finalizes_the_file(tmp_path: Path, sig: signal.Signals) -> None:
    path = tmp_path / "signalled.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", SIGNAL_CHILD, str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30.0
        while _count_readable(path) < 1000:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline
            time.sleep(0.05)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 0, err.decode()
    # A close that lands inside a write completes at the end of that write; whatever the
    # loop body still writes after the close is dropped and counted. Each iteration writes
    # three messages (state, pose, event), so at most one iteration's worth is dropped.
    assert int(out.decode().strip()) <= 3
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()  # footer and summary present: finalized
        assert summary is not None and summary.statistics is not None
        count = summary.statistics.message_count
    log = read_log(path)
    assert not log.truncated
    assert len(log.messages) == count >= 1000
    north = [m.data["north_m"] for m in log.messages if m.topic == "/vehicle/1/state"]
    assert north == [float(k) for k in range(len(north))]
