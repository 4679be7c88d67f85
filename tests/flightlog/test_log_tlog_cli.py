"""import-tlog round trip of a tlog written with a pymavlink codec, and the nf-log CLI."""

from __future__ import annotations

import base64
import csv
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from flightlog_helpers import circle_positions, static_flight
from pymavlink.dialects.v20 import common as mavlink2

from bridge.flightlog.cli import main
from bridge.flightlog.reader import read_log

T0_US = 1_765_432_100_000_000
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0


def _write_tlog(path: Path) -> list[bytes]:
    """Two PX4 vehicles (sysid 1, 2) and a ground station (255) as MAVProxy would log them:
    8-byte big-endian microseconds, then the packet. Returns every packet in order
    (times increase through the file, as in a real tlog)."""
    vehicles = {s: mavlink2.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2)}
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    packets: list[tuple[int, bytes]] = []
    for k in range(50):
        t_us = T0_US + k * 100_000
        for sysid, mav in vehicles.items():
            if k % 10 == 0:
                mode = 393216 if k >= 20 else 196608  # POSCTL, then OFFBOARD
                hb = mav.heartbeat_encode(2, 12, 129 if k >= 10 else 1, mode, 4)
                packets.append((t_us + 10 * sysid, hb.pack(mav)))
            lat = LAT0 + 1e-5 * k * sysid
            lon = LON0 - 2e-5 * k
            gpi = mav.global_position_int_encode(
                k * 100,
                round(lat * 1e7),
                round(lon * 1e7),
                round((ALT0 + 20) * 1000),
                20000,
                150 * sysid,
                -300,
                10,
                0,
            )
            packets.append((t_us + 10 * sysid + 1, gpi.pack(mav)))
        if k % 10 == 5:
            packets.append((t_us + 50, gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs)))
            cmd = gcs.set_position_target_local_ned_encode(
                k * 100, 2, 1, 1, 3527, 0, 0, 0, 1.0, 0.5, 0, 0, 0, 0, 0, 0
            )
            packets.append((t_us + 60, cmd.pack(gcs)))
    with open(path, "wb") as fh:
        for t_us, raw in packets:
            fh.write(struct.pack(">Q", t_us) + raw)
    return [raw for _, raw in packets]


def test_import_tlog_round_trip(tmp_path: Path) -> None:
    tlog = tmp_path / "flight.tlog"
    packets = _write_tlog(tmp_path / "flight.tlog")
    out = tmp_path / "flight.mcap"
    assert main(["import-tlog", str(tlog), "--out", str(out), "--set", "radius_m=50"]) == 0
    log = read_log(out)
    assert log.start_unix_ns == (T0_US + 10) * 1000  # the first record
    assert log.mission["radius_m"] == 50
    assert log.mission["origin_lat_deg"] == pytest.approx(LAT0 + 0.0, abs=1e-7)  # first fix
    # every packet comes back byte for byte, in order, with its direction
    frames = [m for m in log.messages if m.topic.endswith("/mavlink")]
    raw_back = [base64.b64decode(m.data["data_b64"]) for m in frames]
    gcs_heartbeats = [p for p in packets if p[5:7] == bytes([255, 190]) and p[7] == 0]
    assert len(gcs_heartbeats) == 5  # broadcast, addressed to nobody: skipped
    assert raw_back == [p for p in packets if p not in gcs_heartbeats]
    outs = [m for m in frames if m.data["direction"] == "out"]
    assert len(outs) == 5 and {m.topic for m in outs} == {"/vehicle/2/mavlink"}
    # vehicle state: NED about the first fix, velocities in m/s, mode from HEARTBEAT
    states = [m for m in log.messages if m.topic == "/vehicle/2/state"]
    assert len(states) == 50
    last = states[-1].data
    n, e, d = pymap3d.geodetic2ned(
        LAT0 + 1e-5 * 49 * 2, LON0 - 2e-5 * 49, ALT0 + 20, LAT0, LON0, ALT0 + 20
    )
    assert [last["north_m"], last["east_m"], last["down_m"]] == pytest.approx([n, e, d], abs=0.01)
    assert last["vn_m_s"] == pytest.approx(3.0) and last["ve_m_s"] == pytest.approx(-3.0)
    assert last["armed"] is True
    assert last["mode"] != states[0].data["mode"]
    assert log.t_s(states[-1]) == pytest.approx(4.9 + 11e-6)
    events = [m.data["message"] for m in log.messages if m.topic == "/events"]
    assert "vehicle seen" in events


def test_cli_info_analyze_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "flight.mcap"
    static_flight(path, circle_positions([0, 90, 180, 270], [50.0] * 4), duration_s=3.0)
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["topics"]["/vehicle/4/state"] == {"type": "nf.VehicleState", "count": 31}
    assert info["duration_s"] == pytest.approx(3.0)
    assert info["mission"]["n"] == 4 and not info["truncated"]
    assert main(["info", str(path)]) == 0
    assert "/target/scene" in capsys.readouterr().out

    png = tmp_path / "fig.png"
    assert main(["analyze", str(path), "--json", "--plot", str(png)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["eta_d"] == pytest.approx(1.0) and result["success"] is True
    for key in (
        "info_ratio",
        "radial_error",
        "spacing_error_deg",
        "min_distance_m",
        "collisions",
        "t_conv_s",
        "t_lb_s",
        "log",
        "sim_time_s",
    ):
        assert key in result
    assert png.read_bytes()[:4] == b"\x89PNG"

    out_dir = tmp_path / "csv"
    assert main(["export", str(path), "--csv", str(out_dir)]) == 0
    with open(out_dir / "vehicle_2_state.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 31
    assert float(rows[-1]["t_s"]) == pytest.approx(3.0)
    np.testing.assert_allclose(
        [float(rows[0]["north_m"]), float(rows[0]["east_m"])],
        circle_positions([90], [50.0])[0],
    )
    assert (out_dir / "target_scene.csv").exists()


def test_cli_errors_are_one_line_with_exit_code(tmp_path: Path) -> None:
    bad = tmp_path / "not.mcap"
    bad.write_bytes(b"hello world, not mcap")
    assert main(["replay", str(bad), "--to", "tcp:x:1"]) == 1
    with pytest.raises(SystemExit) as usage:
        main(["frobnicate"])
    assert usage.value.code == 2
    for args, code in (
        (["info", str(tmp_path / "missing.mcap")], 1),
        (["analyze", str(bad)], 1),
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "bridge.flightlog.cli", *args],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == code, (args, proc.stderr)
        if code == 1:
            assert proc.stderr.count("\n") == 1 and "error" in proc.stderr
            assert "Traceback" not in proc.stderr


def test_cli_names_a_missing_field(tmp_path: Path) -> None:
    from flightlog_helpers import MISSION, START_NS

    from bridge.flightlog import FlightLogWriter
    from bridge.flightlog import schemas as sch

    path = tmp_path / "bad.mcap"
    with FlightLogWriter(path, MISSION, START_NS) as log:
        log.write("/vehicle/1/state", sch.VEHICLE_STATE, 0.0, {"east_m": 1.0, "down_m": 0.0})
    proc = subprocess.run(
        [sys.executable, "-m", "bridge.flightlog.cli", "analyze", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert "/vehicle/1/state" in proc.stderr and "north_m" in proc.stderr
    assert proc.stderr.count("\n") == 1
