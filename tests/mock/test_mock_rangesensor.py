"""The simulated target and range sensor as pure code: times, noise, geometry, the core.

Whole-process tests with a pymavlink peer are in test_mock_range.py.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mock_helpers import CoreSim
from scipy import stats

from bridge.errors import ConfigError
from bridge.estimation.target import TargetMotion
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import range_variance_m2
from bridge.mavlink.ranges import decode_range
from mock_autopilot.cli import build_parser, config_from_args
from mock_autopilot.config import MockConfig
from mock_autopilot.rangesensor import RangeModel, RangeSensor, RangeSensorConfig, SimTarget

HOME = (47.397742, 8.545594, 488.0)


def _sensor(
    home_ned_m: tuple[float, float, float] = (-30.0, -40.0, 0.0),
    motion: TargetMotion | None = None,
    rate_hz: float = 10.0,
    model: RangeModel | None = None,
    seed: int = 0,
    instance: int = 0,
) -> RangeSensor:
    target = SimTarget(47.4, 8.5, 488.0, motion or TargetMotion())
    cfg = RangeSensorConfig(target, home_ned_m, rate_hz, model or RangeModel(), seed)
    return RangeSensor(cfg, instance)


def _hand_slant_m(q_ned_m: np.ndarray, x_ne_m: np.ndarray) -> float:
    """sqrt(horizontal^2 + height^2), written out (height = -down of the vehicle)."""
    horizontal = math.hypot(q_ned_m[0] - x_ne_m[0], q_ned_m[1] - x_ne_m[1])
    return math.sqrt(horizontal**2 + q_ned_m[2] ** 2)


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.floats(0.001, 0.7), min_size=1, max_size=40),
    rate_hz=st.sampled_from([1.0, 7.0, 10.0, 25.0, 50.0, 333.0]),
)
def test_measures_at_k_over_rate_whatever_the_steps(steps: list[float], rate_hz: float) -> None:
    # A vehicle flying a straight line: any split of the time into steps must give the
    # same instants, the same draws and the same ranges as one step over all of it.
    v = np.array([1.5, -0.5, -0.8])

    def at(t: float) -> tuple[float, float, float]:
        p = np.array([3.0, 4.0, -2.0]) + v * t
        return (float(p[0]), float(p[1]), float(p[2]))

    split = _sensor(rate_hz=rate_hz, seed=3)
    got = []
    t = 0.0
    for dt in steps:
        got += split.sample(t, at(t), t + dt, at(t + dt))
        t += dt
    whole = _sensor(rate_hz=rate_hz, seed=3).sample(0.0, at(0.0), t, at(t))
    times = [w.t_s for w in whole]
    k = len(times)
    assert [g.t_s for g in got] == times == [i / rate_hz for i in range(1, k + 1)]
    assert (k == 0 or times[-1] <= t + 1e-9) and (k + 1) / rate_hz > t  # all due, no more
    for g, w in zip(got, whole, strict=True):
        assert g.range_m == pytest.approx(w.range_m, abs=1e-6)
    assert split.next_s == (k + 1) / rate_hz


def test_residuals_are_standard_normal_about_the_slant_range() -> None:
    rng = np.random.default_rng(11)
    sensor = _sensor(home_ned_m=(0.0, 0.0, 0.0), rate_hz=1.0, seed=5)
    cfg = MissionConfig()  # the sensor's defaults are the mission's
    residuals = []
    for k in range(1, 4001):
        q = np.array([rng.uniform(-80, 80), rng.uniform(-80, 80), -rng.uniform(0, 30)])
        p = (float(q[0]), float(q[1]), float(q[2]))
        (m,) = sensor.sample(k - 0.5, p, k + 0.5, p)
        s = _hand_slant_m(q, np.zeros(2))
        var = float(range_variance_m2(np.float64(s), cfg))
        assert m.t_s == k
        assert m.true_range_m == pytest.approx(s, rel=1e-12)
        assert m.variance_m2 == pytest.approx(var, rel=1e-12)
        residuals.append((m.range_m - s) / math.sqrt(var))
    r = np.array(residuals)
    n = len(r)
    assert abs(r.mean()) < 4.0 / math.sqrt(n)
    lo, hi = stats.chi2.ppf([1e-4, 1 - 1e-4], n - 1) / (n - 1)
    assert lo < r.var(ddof=1) < hi
    assert stats.kstest(r, "norm").pvalue > 1e-4  # normal, not only the first two moments


def test_noise_is_seeded_by_seed_and_instance() -> None:
    def ranges(seed: int, instance: int) -> list[float]:
        s = _sensor(seed=seed, instance=instance)
        return [m.range_m for m in s.sample(0.0, (0.0, 0.0, -5.0), 5.0, (0.0, 0.0, -5.0))]

    a = ranges(7, 0)
    assert len(a) == 50
    assert a == ranges(7, 0)
    assert a != ranges(7, 1) and a != ranges(8, 0)
    assert ranges(7, 1) != ranges(8, 0)


def test_noise_free_ranges_follow_the_moving_target() -> None:
    motion = TargetMotion((2.0, -1.0), math.radians(6.0))
    sensor = _sensor(home_ned_m=(-40.0, 30.0, -0.5), motion=motion, model=RangeModel(50, 0, 0))
    local = (1.0, -2.0, -12.0)
    q = np.array([-39.0, 28.0, -12.5])
    got = sensor.sample(0.0, local, 30.0, local)
    assert len(got) == 300
    for m in got:
        x = motion.at(np.zeros(2), m.t_s)[0]
        assert m.range_m == m.true_range_m == pytest.approx(_hand_slant_m(q, x), abs=1e-9)
    spread = max(m.range_m for m in got) - min(m.range_m for m in got)
    assert spread > 10.0, "the target should have moved"


def test_positive_turn_rate_turns_clockwise_seen_from_above() -> None:
    # Heading north at 1 m/s turning at w > 0: after a quarter turn it is at (1/w, 1/w),
    # i.e. it curved from north towards east.
    w = 0.1
    target = SimTarget(47.0, 8.0, 400.0, TargetMotion((1.0, 0.0), w))
    assert target.position_ne_m(math.pi / 2 / w) == pytest.approx([1 / w, 1 / w], abs=1e-9)


def test_range_model_defaults_are_the_missions() -> None:
    m, c = RangeModel(), MissionConfig()
    assert (m.b2_m, m.b1, m.sigma0_m2) == (c.radius_m, c.b1, c.sigma0_m2)
    assert MockConfig().range_model == (c.radius_m, c.b1, c.sigma0_m2)
    for s in (0.0, 12.5, 50.0, 71.0, 300.0):
        assert m.variance_m2(s) == pytest.approx(float(range_variance_m2(np.float64(s), c)))


# ---------------------------------------------------------------- in the vehicle core


def _flight(dt_s: float, ranges: RangeSensorConfig | None) -> tuple[list[Any], list[Any]]:
    """Take off and fly a leg, stepped every ``dt_s``: (ranges sent, states sampled)."""
    sim = CoreSim(ekf_init_s=0.0, failsafe="hold", ranges=ranges)
    states = []
    for t in (2.0, 4.0, 9.0, 12.0):
        sim.run(t, dt_s=dt_s)
        s = sim.vehicle.state
        states.append((s.north_m, s.east_m, s.down_m))
        if t == 2.0:
            sim.command(400, 1)
            sim.command(22, *([math.nan] * 7))
        if t == 4.0:
            for k in range(30):
                sim.run(4.0 + 0.1 * k, dt_s=dt_s)
                sim.velocity(2.0, math.sin(0.3 * k), -0.5)
                if k == 5:
                    sim.set_mode("OFFBOARD")
    sent = [m for _, m in sim.out if m.get_type() == "DISTANCE_SENSOR"]
    return sent, states


def test_core_measures_inside_steps_and_leaves_the_flight_alone() -> None:
    cfg = MockConfig(
        target_lat_lon_deg=(47.3980, 8.5460), target_velocity_ne_m_s=(1.0, 0.5),
        range_rate_hz=7.0, range_seed=2,
    )  # fmt: skip
    ranges = cfg.vehicle_config(0).ranges
    assert ranges is not None
    fine, fine_states = _flight(0.02, ranges)
    coarse, coarse_states = _flight(0.23, ranges)  # ticks that straddle measurements
    none, none_states = _flight(0.02, None)
    assert none == []  # no --target, no sensor
    assert fine_states == none_states  # bit for bit: the sensor never touches the physics
    for a, b in zip(fine_states, coarse_states, strict=True):
        assert a == pytest.approx(b, abs=1e-6)
    assert -fine_states[-1][2] > 2.0 and fine_states[-1][0] > 5.0, "it should fly"
    readings = [decode_range(m) for m in fine]
    assert all(r is not None for r in readings)
    assert [m.time_boot_ms for m in fine] == [round(k / 7.0 * 1000) for k in range(1, 85)]
    assert [(m.time_boot_ms, m.current_distance) for m in coarse] == [
        (m.time_boot_ms, m.current_distance) for m in fine
    ]


def test_core_geometry_uses_the_home_placed_in_the_target_frame() -> None:
    # Two vehicles 10 m apart; a noise-free sensor; each range is the distance from that
    # vehicle's home (converted with pymap3d by the test) to the target start.
    target = pymap3d.ned2geodetic(35.0, -20.0, 0.0, *HOME)
    cfg = MockConfig(
        vehicles=2, target_lat_lon_deg=(float(target[0]), float(target[1])),
        range_model=(50.0, 0.0, 0.0),
    )  # fmt: skip
    for i in range(2):
        vc = cfg.vehicle_config(i)
        n, e, d = pymap3d.geodetic2ned(
            vc.home_lat_deg, vc.home_lon_deg, vc.home_alt_m, float(target[0]),
            float(target[1]), HOME[2],
        )  # fmt: skip
        sim = CoreSim(
            ranges=vc.ranges, sysid=vc.sysid, instance=i, home_lat_deg=vc.home_lat_deg,
            home_lon_deg=vc.home_lon_deg, home_alt_m=vc.home_alt_m,
        )  # fmt: skip
        got = [m for m in sim.run(1.0) if m.get_type() == "DISTANCE_SENSOR"]
        assert len(got) == 10
        expected = math.sqrt(n * n + e * e + d * d)
        assert expected == pytest.approx(math.hypot(35.0, 20.0 + 10.0 * i), abs=1e-3)
        assert all(abs(m.current_distance / 100.0 - expected) <= 0.005 for m in got)


def test_a_wandering_model_measures_from_where_it_reports_itself() -> None:
    """PX4 SIH's vehicle drifts and reports where it is: on its model the ranges are the
    distances from the reported positions (to their 7 mm of white noise), not from the
    physics' own, which the wander leaves metres away."""
    target = pymap3d.ned2geodetic(35.0, -20.0, 0.0, *HOME)
    cfg = MockConfig(
        target_lat_lon_deg=(float(target[0]), float(target[1])), range_model=(50.0, 0.0, 0.0),
        dynamics="px4-sih",
    )  # fmt: skip
    vc = cfg.vehicle_config(0)
    sim = CoreSim(ranges=vc.ranges, dynamics=vc.dynamics, home_lat_deg=vc.home_lat_deg,
                  home_lon_deg=vc.home_lon_deg, home_alt_m=vc.home_alt_m)  # fmt: skip
    msgs = sim.run(30.0)
    reported = {m.time_boot_ms: m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"}
    ranges = [m for m in msgs if m.get_type() == "DISTANCE_SENSOR" and m.time_boot_ms in reported]
    assert len(ranges) > 100

    def from_target(lat_deg: float, lon_deg: float, alt_m: float) -> float:
        n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, float(target[0]),
                                       float(target[1]), HOME[2])  # fmt: skip
        return math.sqrt(n * n + e * e + d * d)

    at_home = from_target(vc.home_lat_deg, vc.home_lon_deg, vc.home_alt_m)
    off = []
    for r in ranges:
        g = reported[r.time_boot_ms]
        there = from_target(g.lat * 1e-7, g.lon * 1e-7, g.alt / 1000.0)
        assert abs(r.current_distance / 100.0 - there) <= 0.04, (r.time_boot_ms, there)
        off.append(abs(r.current_distance / 100.0 - at_home))
    assert max(off) > 0.5  # the vehicle really moved: the physics alone would not say so


# ---------------------------------------------------------------- configuration


def test_cli_maps_the_target_flags_and_their_defaults() -> None:
    parse = build_parser().parse_args
    off = config_from_args(parse([]))
    assert off.target_lat_lon_deg is None and off.sim_target() is None
    assert off.vehicle_config(0).ranges is None
    on = config_from_args(parse(["--target", "47.1,8.2"]))
    assert on.target_lat_lon_deg == (47.1, 8.2)
    assert (on.target_velocity_ne_m_s, on.target_turn_rate_deg_s) == ((0.0, 0.0), 0.0)
    assert (on.range_rate_hz, on.range_model, on.range_seed) == (10.0, (50.0, 0.1, 1.0), 0)
    full = config_from_args(parse([
        "--target", "47.1,8.2", "--target-velocity", "1.5,-2", "--target-turn-rate", "-3",
        "--range-rate", "25", "--range-model", "40,0.2,0.5", "--range-seed", "9",
        "--home", "47.0,8.0,321",
    ]))  # fmt: skip
    target = full.sim_target()
    assert target is not None
    assert (target.lat_deg, target.lon_deg, target.alt_m) == (47.1, 8.2, 321.0)
    assert target.motion == TargetMotion((1.5, -2.0), math.radians(-3.0))
    ranges = full.vehicle_config(0).ranges
    assert ranges is not None
    assert (ranges.rate_hz, ranges.model, ranges.seed) == (25.0, RangeModel(40, 0.2, 0.5), 9)
    south = config_from_args(parse(["--target=-33.86,151.21", "--target-velocity=-1,0"]))
    assert south.target_lat_lon_deg == (-33.86, 151.21)
    assert south.target_velocity_ne_m_s == (-1.0, 0.0)
    with pytest.raises(ConfigError) as err:
        config_from_args(parse(["--range-seed", "3"]))
    assert err.value.field == "range_seed" and "--target" in err.value.fix


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("target", {"target_lat_lon_deg": (90.0, 8.0)}),
        ("target", {"target_lat_lon_deg": (47.0, math.nan)}),
        ("target_velocity", {"target_velocity_ne_m_s": (1.0, math.inf)}),
        ("target_turn_rate", {"target_turn_rate_deg_s": math.nan}),
        ("range_rate", {"range_rate_hz": 0.0}),
        ("range_rate", {"range_rate_hz": 5000.0}),
        ("range_model", {"range_model": (0.0, 0.1, 1.0)}),
        ("range_model", {"range_model": (50.0, -0.1, 1.0)}),
        ("range_model", {"range_model": (50.0, 0.1, math.nan)}),
        ("range_seed", {"range_seed": -1}),
    ],
)
def test_target_config_errors_name_the_field(field: str, kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError) as err:
        MockConfig(**kwargs)  # type: ignore[arg-type]
    assert err.value.field == field and err.value.fix
