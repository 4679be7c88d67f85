"""The bridge's tracking core (bridge/tracking.py) and its wire formats (bridge/mavlink/ranges.py).

Bridges are fed through real MAVLink bytes (encode, parse, decode), as the daemon does."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from bridge.estimation.ekf import ConstantVelocity, StaticTarget
from bridge.estimation.ranging import slant_range_m
from bridge.estimation.team_filter import FilterSpec
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import range_variance_m2
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.ranges import (
    RangeReading,
    decode_range,
    decode_report,
    encode_range,
    encode_report,
)
from bridge.tracking import (
    PENDING_MAX,
    TEAM_EPOCH_US,
    OnboardTracker,
    peer_report,
    team_seconds,
)

CFG = MissionConfig(radius_m=30.0)
UTC0_US = TEAM_EPOCH_US + 3_600_000_000  # the flight starts an hour into the epoch


def wire(msg, src: int = 1):  # type: ignore[no-untyped-def]
    """Encode under system id ``src`` and decode, as a receiver sees it."""
    tx, rx = MavlinkCodec(src, 191), MavlinkCodec(255, 0)
    (out,) = rx.parse_buffer(tx.encode(msg))
    return out


def test_distance_sensor_round_trip_and_what_is_not_a_target_range() -> None:
    mav = MavlinkCodec(1, 158).mav
    r = decode_range(wire(encode_range(mav, 123_456, 53.217)))
    assert r == RangeReading(123.456, 53.22)  # 1 cm steps
    assert decode_range(wire(encode_range(mav, 1, 700.0))) is None  # beyond 655.34 m
    rangefinder = mav.distance_sensor_encode(1, 10, 4000, 523, 0, 0, 25, 255)  # downward lidar
    assert decode_range(wire(rangefinder)) is None


def test_peer_report_round_trip_and_foreign_debug_arrays() -> None:
    mav = MavlinkCodec(7, 191).mav
    pr = decode_report(wire(encode_report(mav, UTC0_US + 5, 51.25, 3.5, (10.5, -20.25, -12.0)), 7))
    assert pr is not None
    assert (pr.sysid, pr.team_us, pr.range_m, pr.variance_m2) == (7, UTC0_US + 5, 51.25, 3.5)
    assert pr.vehicle_ned_m == (10.5, -20.25, -12.0)
    other = mav.debug_float_array_encode(1, b"OTHER", 1, [1.0] * 58)
    assert decode_report(wire(other)) is None


def _tracker(sysid: int, lag_s: float = 0.5) -> OnboardTracker:
    spec = FilterSpec(prior_sigma_m=20.0, model=StaticTarget())
    return OnboardTracker(sysid, spec, CFG, np.array([8.0, -6.0]), lag_s)


def test_a_range_needs_the_team_clock_and_a_position() -> None:
    tr = _tracker(1)
    assert tr.on_own_range(RangeReading(10.0, 40.0)) is None and tr.no_clock == 1
    tr.on_system_time(UTC0_US, 0)
    assert tr.on_own_range(RangeReading(10.0, 40.0)) is None and tr.no_position == 1
    tr.on_position(9.9, np.array([0.0, 0.0, -10.0]))
    tr.on_position(10.1, np.array([2.0, 4.0, -10.0]))
    done = tr.on_own_range(RangeReading(10.0, 40.0))
    assert done is not None
    report, us = done.report, done.team_us
    assert done.time_boot_s == 10.0
    assert us == UTC0_US + 10_000_000 and report.t_s == team_seconds(us)
    assert report.vehicle_ned_m == pytest.approx((1.0, 2.0, -10.0))  # interpolated
    assert report.variance_m2 == pytest.approx(float(range_variance_m2(np.asarray(40.0), CFG)))


def test_a_range_after_the_newest_position_waits_for_the_next_one() -> None:
    """A range source ahead of the position stream (a starved bridge reads a backlog of
    positions after the ranges): the range waits, and is placed between the two positions
    around it when the later one comes, not dropped."""
    tr = _tracker(1)
    tr.on_system_time(UTC0_US, 0)
    tr.on_position(9.9, np.array([0.0, 0.0, -10.0]))
    near = tr.on_own_range(RangeReading(10.1, 40.0))  # within POSITION_GAP_S: at once
    assert near is not None and near.report.vehicle_ned_m == (0.0, 0.0, -10.0)
    assert tr.on_own_range(RangeReading(10.5, 41.0)) is None  # 0.6 s ahead: waits
    assert tr.on_own_range(RangeReading(10.55, 42.0)) is None
    assert tr.on_position(10.0, np.array([1.0, 2.0, -10.0])) == []  # still ahead
    assert tr.on_position(9.95, np.array([9.0, 9.0, -10.0])) == []  # reordered: ignored
    assert tr.on_position(10.0, np.array([9.0, 9.0, -10.0])) == []  # duplicated: ignored
    placed = tr.on_position(10.6, np.array([7.0, 14.0, -10.0]))
    assert [p.time_boot_s for p in placed] == [10.5, 10.55]
    assert placed[0].report.vehicle_ned_m == pytest.approx((6.0, 12.0, -10.0))  # interpolated
    assert placed[0].team_us == UTC0_US + 10_500_000 and placed[1].report.range_m == 42.0
    assert tr.no_position == 0
    assert tr.update(team_seconds(UTC0_US + 11_100_000)) == 3  # all three fused


def test_a_waiting_range_is_dropped_over_a_gap_overflow_or_reboot() -> None:
    tr = _tracker(1)
    tr.on_system_time(UTC0_US, 0)
    tr.on_position(20.0, np.array([0.0, 0.0, -10.0]))
    assert tr.on_own_range(RangeReading(20.5, 40.0)) is None
    assert tr.on_position(21.5, np.array([5.0, 0.0, -10.0])) == []  # 1.5 s: a guess
    assert tr.no_position == 1
    for k in range(PENDING_MAX + 2):  # more than may wait: the oldest go
        assert tr.on_own_range(RangeReading(30.0 + k * 0.01, 40.0)) is None
    assert tr.no_position == 3
    tr.on_position(5.0, np.array([0.0, 0.0, -10.0]))  # the autopilot rebooted
    assert tr.no_position == 3 + PENDING_MAX
    tr.on_position(5.1, np.array([1.0, 0.0, -10.0]))
    after = tr.on_own_range(RangeReading(5.05, 40.0))  # placed on the new clock's samples
    assert after is not None and after.report.vehicle_ned_m == pytest.approx((0.5, 0.0, -10.0))


def test_two_boot_clocks_one_team_clock() -> None:
    """Vehicles booted at different times stamp one instant alike (UTC from SYSTEM_TIME)."""
    a, b = _tracker(1), _tracker(2)
    a.on_system_time(UTC0_US + 20_000_000, 20_000)  # booted at UTC0
    b.on_system_time(UTC0_US + 20_000_000, 7_500)  # booted 12.5 s later
    assert a.now_s(30.0) == b.now_s(17.5)
    assert a.now_s(30.0) != b.now_s(30.0)


def test_bridges_exchanging_reports_agree_bit_for_bit_and_find_the_target() -> None:
    """Three bridges on the circle, each hearing its own ranges and the others' through
    the wire: identical estimates, within 3 sigma of the truth, near the bound."""
    truth = np.array([3.0, -4.0])
    n, rate = 3, 10.0
    trackers = [_tracker(i + 1) for i in range(n)]
    boot_offset_s = [0.0, 4.2, 9.7]  # each autopilot booted at its own time
    for tr, off in zip(trackers, boot_offset_s, strict=True):
        tr.on_system_time(UTC0_US + round(off * 1e6), 0)
    rng = np.random.default_rng(5)
    mav = [MavlinkCodec(i + 1, 191).mav for i in range(n)]
    for k in range(int(60 * rate)):
        t = k / rate  # seconds since UTC0
        for i, (tr, off) in enumerate(zip(trackers, boot_offset_s, strict=True)):
            boot = t - off
            ang = 2 * math.pi * i / n + 0.01 * t
            q = np.array([30.0 * math.cos(ang), 30.0 * math.sin(ang), -10.0])
            tr.on_position(boot, q)
            s = float(slant_range_m(q[None, :], truth)[0])
            z = s + math.sqrt(float(range_variance_m2(np.asarray(s), CFG))) * rng.standard_normal()
            done = tr.on_own_range(RangeReading(round(boot * 1000) / 1000.0, round(z * 100) / 100))
            assert done is not None
            report, us = done.report, done.team_us
            pr = decode_report(
                wire(encode_report(mav[i], us, report.range_m, report.variance_m2,
                                   report.vehicle_ned_m), i + 1)
            )  # fmt: skip
            assert pr is not None
            for other in trackers:
                if other is not tr:
                    other.on_peer_report(
                        peer_report(pr.sysid, pr.team_us, pr.range_m, pr.variance_m2,
                                    pr.vehicle_ned_m)
                    )  # fmt: skip
        now = team_seconds(UTC0_US + round(t * 1e6))
        for tr in trackers:
            tr.update(now)
    ests = [tr.estimate() for tr in trackers]
    assert all(e is not None for e in ests)
    first = ests[0]
    assert first is not None
    for e in ests[1:]:
        assert e is not None
        assert np.array_equal(e.position_ne_m, first.position_ne_m)
        assert np.array_equal(e.cov_ne_m2, first.cov_ne_m2)
    err = float(np.linalg.norm(first.position_ne_m - truth))
    sigma = math.sqrt(float(np.trace(first.cov_ne_m2)))
    assert first.decided and err < 3.0 * sigma, (err, sigma)
    assert sigma < 0.5  # 1800 ranges of about 1 m each: well below the 20 m prior
    assert all(tr.exchange.late == 0 for tr in trackers)


def test_a_late_report_is_fused_for_a_fixed_target_and_dropped_for_a_moving_one() -> None:
    """A fixed target does not care when a range was taken: a report that comes after its
    time was released is fused at the next release (once, however often it is heard); a
    moving target's filter cannot go back, so there it is dropped and counted."""
    late = peer_report(2, UTC0_US + 1_200_000, 30.0, 1.0, (0.0, 30.0, -10.0))
    fused = []
    for model in (StaticTarget(), ConstantVelocity(1e-4)):
        spec = FilterSpec(prior_sigma_m=20.0, model=model)
        tr = OnboardTracker(1, spec, CFG, np.array([8.0, -6.0]), 0.5)
        tr.on_system_time(UTC0_US, 0)
        tr.on_position(1.0, np.array([30.0, 0.0, -10.0]))
        assert tr.on_own_range(RangeReading(1.0, 31.0)) is not None
        assert tr.update(team_seconds(UTC0_US + 2_000_000)) == 1
        accepted = tr.on_peer_report(late)
        assert not tr.on_peer_report(late)  # heard twice: a duplicate, or late again
        fused.append(tr.update(team_seconds(UTC0_US + 2_100_000)))
        x = tr.exchange
        assert (accepted, x.late_fused, x.late) == (
            (True, 1, 0) if model.dim == 2 else (False, 0, 2)
        )
    assert fused == [1, 0]


def test_team_clock_runs_at_the_autopilot_rate_when_its_utc_does_not() -> None:
    """PX4 SITL above real time: UTC (the host's wall clock) gains 0.25 s per boot second.
    The team clock must not step back at each SYSTEM_TIME, and a reboot re-latches it."""
    tr = _tracker(1)
    stamps = []
    for k in range(10):
        tr.on_system_time(UTC0_US + k * 250_000, k * 1000)
        stamps.append(tr.now_s(k + 0.9))
    assert all(b - a == pytest.approx(1.0) for a, b in itertools.pairwise(stamps))
    tr.on_system_time(UTC0_US + 20_000_000, 500)  # rebooted: boot time went back
    assert tr.now_s(0.5) == team_seconds(UTC0_US + 20_000_000)


def test_the_fusion_lag_defaults_to_a_tenth_of_a_wall_second_and_at_least_0_3_s() -> None:
    from bridge.config import BridgeConfig
    from bridge.errors import ConfigError

    base = {"connect": "udpin:0.0.0.0:14540", "target_lat_deg": 1.0, "target_lon_deg": 2.0}
    assert BridgeConfig(**base).fusion_lag_s == 0.3  # type: ignore[arg-type]
    assert BridgeConfig(**base, time_scale=4.0).fusion_lag_s == pytest.approx(0.4)  # type: ignore[arg-type]
    assert BridgeConfig(**base, time_scale=10.0, range_lag_s=0.5).fusion_lag_s == 0.5  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="range_lag_s"):
        BridgeConfig(**base, range_lag_s=0.0)  # type: ignore[arg-type]
