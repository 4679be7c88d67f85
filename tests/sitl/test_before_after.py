"""python -m sitl.before_after: reversals found where a logged flight turns back, the
figure written from real MCAP files, and bad arguments refused in one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bridge.flightlog import FlightLogWriter
from bridge.flightlog.analysis import analyze_log
from bridge.flightlog.reader import read_log
from sitl.before_after import COLUMNS, figure, reversal_points

MISSION = {
    "n": 2, "radius_m": 30.0, "collision_radius_m": 5.0, "max_speed_m_s": 5.0,
    "origin_lat_deg": 47.397742, "origin_lon_deg": 8.545594, "origin_alt_m": 488.0,
    "target_north_m": 0.0, "target_east_m": 0.0, "personality": "px4",
}  # fmt: skip


def _flight(path: Path, turn_at_s: float | None) -> Path:
    """Vehicle 1 flies north at 2 m/s, then (turn_at_s) south; vehicle 2 holds east."""
    with FlightLogWriter(path, MISSION, 1_765_000_000_000_000_000) as log:
        north = 0.0
        for k in range(101):
            t = k / 10.0
            v = 2.0 if turn_at_s is None or t < turn_at_s else -2.0
            log.target(t, 0.0, 0.0, 30.0)
            log.vehicle_state(1, t, north_m=north, east_m=-30.0, down_m=-10.0, vn_m_s=v)
            log.vehicle_state(2, t, north_m=0.0, east_m=30.0, down_m=-10.0)
            north += v / 10.0
    return path


def test_the_reversal_is_found_in_the_second_before_the_turn(tmp_path: Path) -> None:
    a = analyze_log(read_log(_flight(tmp_path / "turn.mcap", 5.0)))
    vehicles, samples = reversal_points(a)
    assert set(vehicles.tolist()) == {a.sysids.index(1)}
    t = a.t_s[samples]
    assert t.min() >= 4.0 - 1e-9 and t.max() < 5.0
    assert len(samples) == a.metrics["reversals"]
    straight = analyze_log(read_log(_flight(tmp_path / "straight.mcap", None)))
    assert reversal_points(straight)[0].size == 0


def test_the_figure_is_written_from_logs(tmp_path: Path) -> None:
    before = _flight(tmp_path / "before.mcap", 5.0)
    after = _flight(tmp_path / "after.mcap", None)
    out = tmp_path / "ba.png"
    p = subprocess.run(
        [sys.executable, "-m", "sitl.before_after", "--out", str(out),
         "mock", str(before), str(after)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert p.stdout.strip() == str(out)


def test_the_columns_are_titled_as_asked(tmp_path: Path) -> None:
    a = analyze_log(read_log(_flight(tmp_path / "f.mcap", None)))
    titles = [ax.get_title() for ax in figure([("PX4", a, a)]).axes]
    assert [t.splitlines()[0] for t in titles] == [f"PX4: {c}" for c in COLUMNS]
    asked = ("chord push (before)", "along the circle (after)")
    titles = [ax.get_title() for ax in figure([("PX4", a, a)], asked).axes]
    assert [t.splitlines()[0] for t in titles] == [f"PX4: {c}" for c in asked]


def test_bad_arguments_are_one_line_with_exit_2(tmp_path: Path) -> None:
    for args in (["only-a-name"], ["row", str(tmp_path / "missing.mcap"), "x.mcap"]):
        p = subprocess.run(
            [sys.executable, "-m", "sitl.before_after", "--out", str(tmp_path / "o.png"), *args],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and "error" in p.stderr, p.stderr
