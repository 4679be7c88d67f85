"""Whole-process tests of the mock's simulated target and range sensor over real UDP.

A pymavlink-codec peer on a vehicle's offboard port receives the DISTANCE_SENSOR ranges
and judges them against the geometry it computes itself: the vehicle's position from its
GLOBAL_POSITION_INT, the target's from the flags and ``TargetMotion``, both converted
with pymap3d about the target's start. Every time here is simulated time.
"""

from __future__ import annotations

import math
import subprocess
import time
from typing import Any

import numpy as np
import pymap3d
import pytest
from mock_helpers import MOCK, Client, free_base_port
from scipy import stats

from bridge.estimation.target import TargetMotion
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import range_variance_m2
from bridge.mavlink.ranges import decode_range

HOME = (47.397742, 8.545594, 488.0)
ACCEPTED = 0


def _target_at(north_m: float, east_m: float) -> tuple[float, float]:
    lat, lon, _ = pymap3d.ned2geodetic(north_m, east_m, 0.0, *HOME)
    return float(lat), float(lon)


def _flag(lat_lon: tuple[float, float]) -> str:
    return f"{lat_lon[0]:.9f},{lat_lon[1]:.9f}"


def _collect(clients: list[Client], until_ms: int, timeout_s: float = 20.0) -> None:
    """Receive on every client, in turn, until each has a range stamped ``until_ms`` or
    later (into its log). In turn: a socket left unread for a second at --speed 10
    overflows its kernel buffer and loses seconds of stream."""
    end = time.monotonic() + timeout_s
    waiting = list(clients)
    while waiting and time.monotonic() < end:
        for c in list(waiting):
            got = c.poll(0.0)
            if any(m.get_type() == "DISTANCE_SENSOR" and m.time_boot_ms >= until_ms
                   for m in got):  # fmt: skip
                waiting.remove(c)
        for c in clients:
            if c not in waiting:
                c.poll(0.0)
    assert not waiting, f"no range stamped >= {until_ms} ms within {timeout_s} s"


def _of(c: Client, kind: str) -> list[Any]:
    return [m for _, m in c.log if m.get_type() == kind]


def _truth_ranges_m(
    c: Client, ranges: list[Any], target: tuple[float, float], motion: TargetMotion
) -> tuple[np.ndarray, np.ndarray]:
    """(inside, s): which ranges have GLOBAL_POSITION_INT on both sides, and for those
    the slant range from the vehicle (interpolated linearly between its reports) to the
    target on its truth path at the range's time_boot_ms."""
    gpi = _of(c, "GLOBAL_POSITION_INT")
    t_pos = np.array([m.time_boot_ms / 1000.0 for m in gpi])
    ned = np.array([
        pymap3d.geodetic2ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, *target, HOME[2])
        for m in gpi
    ])  # fmt: skip
    t_all = np.array([m.time_boot_ms / 1000.0 for m in ranges])
    inside = (t_all > t_pos[0]) & (t_all < t_pos[-1])
    t = t_all[inside]
    q = np.stack([np.interp(t, t_pos, ned[:, i]) for i in range(3)], axis=-1)
    x = np.array([motion.at(np.zeros(2), ti)[0] for ti in t])
    horizontal = np.hypot(q[:, 0] - x[:, 0], q[:, 1] - x[:, 1])
    return inside, np.sqrt(horizontal**2 + q[:, 2] ** 2)  # height above the target = -down


def test_ranges_arrive_at_the_rate_and_agree_with_the_geometry(
    mock_process: Any, client_factory: Any
) -> None:
    # Target 50 m from home; the vehicle takes off to 15 m, so the slant range differs
    # from the horizontal distance by 2.2 m (over two standard deviations) once up.
    rate_hz = 25.0
    target = _target_at(40.0, 30.0)
    base = free_base_port(1)
    mock_process(
        "--base-port", str(base), "--gcs-port", "0", "--speed", "10", "--ekf-init-s", "0",
        "--param", "MIS_TAKEOFF_ALT=15", "--target", _flag(target),
        "--range-rate", str(rate_hz),
    )  # fmt: skip
    c = client_factory(base)
    c.wait_for("SYS_STATUS", lambda m: m.onboard_control_sensors_health & 1 << 28, timeout_s=10)
    assert c.command(400, 1).result == ACCEPTED
    assert c.command(22, *([math.nan] * 7)).result == ACCEPTED
    t_a = _of(c, "GLOBAL_POSITION_INT")[0].time_boot_ms / 1000.0 + 1.0
    t_b = t_a + 20.0  # the known interval: 10 s climbing, then hovering at 15 m
    _collect([c], round((t_b + 0.5) * 1000))

    ranges = _of(c, "DISTANCE_SENSOR")
    assert {m.get_srcSystem() for m in ranges} == {1}
    readings = [decode_range(m) for m in ranges]
    assert all(r is not None for r in readings)
    assert [r.time_boot_s for r in readings if r] == [m.time_boot_ms / 1000 for m in ranges]
    n = sum(t_a <= m.time_boot_ms / 1000.0 <= t_b for m in ranges)
    assert abs(n - rate_hz * (t_b - t_a)) <= 1, n  # one range per 1/rate s, none lost
    assert np.median(np.diff([m.time_boot_ms for m in ranges])) == 1000.0 / rate_hz

    inside, s = _truth_ranges_m(c, ranges, target, TargetMotion())
    z = np.array([r.range_m if r else math.nan for r in readings])[inside]
    heights = -np.array([
        pymap3d.geodetic2ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, *target, HOME[2])[2]
        for m in _of(c, "GLOBAL_POSITION_INT")
    ])  # fmt: skip
    assert heights.max() > 14.9, "the vehicle should have climbed to 15 m"
    var = range_variance_m2(s, MissionConfig())  # the sensor's default model is the mission's
    r = (z - s) / np.sqrt(var)
    k = len(r)
    assert k >= 200
    assert abs(r.mean()) < 4.0 / math.sqrt(k), r.mean()
    lo, hi = stats.chi2.ppf([1e-4, 1 - 1e-4], k - 1) / (k - 1)
    assert lo < r.var(ddof=1) < hi, r.var(ddof=1)


def test_moving_target_ranges_follow_its_truth_path(mock_process: Any, client_factory: Any) -> None:
    # Nearly noise-free (sigma 2 cm): each range must be the distance to where the target
    # was at that message's time_boot_ms, for both vehicles, on the ground.
    target = _target_at(30.0, -10.0)
    motion = TargetMotion((2.0, -1.0), math.radians(6.0))
    base = free_base_port(2)
    mock_process(
        "--vehicles", "2", "--base-port", str(base), "--gcs-port", "0", "--speed", "10",
        "--target", _flag(target), "--target-velocity", "2,-1", "--target-turn-rate", "6",
        "--range-model", "50,0,0.0004",
    )  # fmt: skip
    clients = [client_factory(base + i) for i in range(2)]
    for c in clients:
        c.wait_for("GLOBAL_POSITION_INT", timeout_s=10)
    first = max(_of(c, "GLOBAL_POSITION_INT")[0].time_boot_ms for c in clients)
    _collect(clients, first + 15_000)
    for i, c in enumerate(clients):
        ranges = _of(c, "DISTANCE_SENSOR")
        assert {m.get_srcSystem() for m in ranges} == {i + 1}
        inside, s = _truth_ranges_m(c, ranges, target, motion)
        z = np.array([m.current_distance / 100.0 for m in ranges])[inside]
        assert len(z) >= 140
        assert np.abs(z - s).max() < 5 * 0.02 + 0.01  # 5 sigma and the 1 cm wire step
        assert s.max() - s.min() > 10.0, "the target should have moved"
        # The test can tell the direction of the turn: the mirror path is metres off.
        mirror = TargetMotion((2.0, -1.0), -motion.turn_rate_rad_s)
        _, s_mirror = _truth_ranges_m(c, ranges, target, mirror)
        assert np.abs(z - s_mirror).max() > 1.0


def test_same_range_seed_gives_the_same_ranges(mock_process: Any, client_factory: Any) -> None:
    target = _target_at(45.0, 0.0)

    def run() -> dict[tuple[int, int], int]:
        base = free_base_port(2)
        mock = mock_process(
            "--vehicles", "2", "--base-port", str(base), "--gcs-port", "0", "--speed", "20",
            "--target", _flag(target), "--range-seed", "7", "--range-rate", "20",
        )  # fmt: skip
        clients = [client_factory(base + i) for i in range(2)]
        _collect(clients, 15_000)  # 0.75 s of wall time
        mock.stop()
        for c in clients:
            c.close()
        return {
            (m.get_srcSystem(), m.time_boot_ms): m.current_distance
            for c in clients for m in _of(c, "DISTANCE_SENSOR")
        }  # fmt: skip

    a, b = run(), run()
    common = a.keys() & b.keys()
    assert {sysid for sysid, _ in common} == {1, 2}
    assert len(common) >= 40
    assert all(a[key] == b[key] for key in common)
    # Each vehicle has its own stream of draws. Their true ranges differ by a constant
    # 1.1 m (45 m and 46.1 m) and the noise is 1.9 m: the same draws would leave a
    # near-constant difference, independent ones a different one nearly every time.
    stamps = sorted(t for sysid, t in common if sysid == 1 and (2, t) in common)
    diffs = {a[(1, t)] - a[(2, t)] for t in stamps}
    assert len(diffs) > len(stamps) // 2


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--target", "47.4"], "target"),
        (["--target", "95,8"], "target"),
        (["--target", "47.4,x"], "target"),
        (["--target", "47.4,8.5", "--target-velocity", "1,nan"], "target_velocity"),
        (["--target", "47.4,8.5", "--target-velocity", "1"], "target_velocity"),
        (["--target", "47.4,8.5", "--target-turn-rate", "fast"], "target_turn_rate"),
        (["--target", "47.4,8.5", "--range-rate", "0"], "range_rate"),
        (["--target", "47.4,8.5", "--range-model", "50,0.1"], "range_model"),
        (["--target", "47.4,8.5", "--range-model=-50,0.1,1"], "range_model"),
        (["--target", "47.4,8.5", "--range-seed", "-1"], "range_seed"),
        (["--target", "47.4,8.5", "--range-seed", "1.5"], "range_seed"),
        (["--range-rate", "5"], "range_rate"),
    ],
)
def test_bad_target_flags_give_one_line_and_exit_code_2(args: list[str], field: str) -> None:
    bad = subprocess.run([*MOCK, *args], capture_output=True, text=True, timeout=30)
    lines = bad.stderr.strip().splitlines()
    assert bad.returncode == 2 and len(lines) == 1, bad.stderr
    assert lines[0].startswith(f"mock-autopilot: error: {field}=")
    value = args[-1].rpartition("=")[2] if args[-1].startswith("--") else args[-1]
    assert value.split(",")[0] in lines[0]  # names the value
    assert "--" in lines[0]  # says which flag to give
