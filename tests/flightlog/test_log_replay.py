"""Replay: the recorded raw MAVLink reaches a pymavlink listener on a real UDP socket,
byte for byte and in order (run through the real `nf-log replay` process)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from flightlog_helpers import MISSION, START_NS
from pymavlink.dialects.v20 import common as mavlink2

from bridge.flightlog import FlightLogWriter
from bridge.flightlog.errors import FlightLogError
from bridge.flightlog.reader import read_log
from bridge.flightlog.replay import parse_url, recorded_frames, schedule


def _recorded_flight(path: Path) -> list[tuple[int, int]]:
    """Two vehicles' telemetry ("in") plus our commands ("out"); returns the expected
    (sysid, time_boot_ms) of the "in" frames in log-time order."""
    codecs = {s: mavlink2.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2)}
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    expected = []
    with FlightLogWriter(path, MISSION, START_NS) as log:
        for k in range(40):
            for sysid, mav in codecs.items():
                t = 0.05 * k + 0.01 * sysid
                boot_ms = int(t * 1000)
                msg = mav.global_position_int_encode(
                    boot_ms, 473977420, 85455940, 0, 20000, 0, 0, 0, 0
                )
                log.mavlink(sysid, t, "in", msg.pack(mav))
                expected.append((sysid, boot_ms))
                if k % 10 == 0:
                    hb = mav.heartbeat_encode(2, 12, 129, 393216, 4)
                    log.mavlink(sysid, t, "in", hb.pack(mav))
                    expected.append((sysid, -1))
                cmd = gcs.set_position_target_local_ned_encode(
                    boot_ms, sysid, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
                )
                log.mavlink(sysid, t, "out", cmd.pack(gcs))
    return expected


@pytest.fixture
def listener() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    yield sock
    sock.close()


def _start(args: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.flightlog.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _stop(proc: subprocess.Popen[bytes]) -> tuple[bytes, bytes]:
    try:
        return proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def _receive(sock: socket.socket, count: int, deadline_s: float, poke: tuple | None = None):
    codec = mavlink2.MAVLink(None, srcSystem=254, srcComponent=1)
    codec.robust_parsing = True
    got: list[tuple[int, int]] = []
    raws: list[bytes] = []
    deadline = time.monotonic() + deadline_s
    while len(got) < count and time.monotonic() < deadline:
        if poke is not None and not got:
            sock.sendto(b"\xfe\x00", poke)  # a ground station's first datagram
        try:
            data, _ = sock.recvfrom(65535)
        except TimeoutError:
            continue
        raws.append(data)
        for msg in codec.parse_buffer(data) or []:
            boot = msg.time_boot_ms if msg.get_type() == "GLOBAL_POSITION_INT" else -1
            got.append((msg.get_srcSystem(), boot))
    return got, raws


def test_replay_udpout_delivers_in_order(tmp_path: Path, listener: socket.socket) -> None:
    path = tmp_path / "flight.mcap"
    expected = _recorded_flight(path)
    frames = recorded_frames(read_log(path))
    assert len(frames) == len(expected)
    port = listener.getsockname()[1]
    proc = _start(["replay", str(path), "--to", f"udpout:127.0.0.1:{port}", "--rate", "20"])
    try:
        got, raws = _receive(listener, len(expected), 30.0)
    finally:
        _, err = _stop(proc)
    assert proc.returncode == 0, err.decode()
    assert got == expected
    assert raws == [f.raw for f in frames]  # byte for byte


def test_replay_udpin_answers_the_ground_station(tmp_path: Path, listener: socket.socket) -> None:
    path = tmp_path / "flight.mcap"
    expected = _recorded_flight(path)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    proc = _start(["replay", str(path), "--to", f"udpin:127.0.0.1:{port}", "--rate", "0"])
    try:
        got, _ = _receive(listener, len(expected), 30.0, poke=("127.0.0.1", port))
    finally:
        _stop(proc)
    assert proc.returncode == 0
    assert got == expected


def test_schedule_and_url_parsing() -> None:
    from bridge.flightlog.replay import Frame

    frames = [Frame(10.0, 1, b"a"), Frame(10.5, 2, b"b"), Frame(12.0, 1, b"c")]
    assert schedule(frames, 2.0) == [(0.0, b"a"), (0.25, b"b"), (1.0, b"c")]
    assert [o for o, _ in schedule(frames, 0.0)] == [0.0, 0.0, 0.0]
    assert parse_url("udpout:127.0.0.1:14550").mode == "udpout"
    assert parse_url("udp:0.0.0.0:14550").mode == "udpin"
    with pytest.raises(FlightLogError, match="udpout:HOST:PORT"):
        parse_url("tcp:1.2.3.4:5760")
