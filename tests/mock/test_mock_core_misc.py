"""Physics, streams, speed independence, input robustness, configuration, shared tables."""

from __future__ import annotations

import math
import random
from typing import Any

import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mock_helpers import CoreSim

from bridge.errors import ConfigError
from bridge.mavlink.autopilots import (
    AUTOPILOTS,
    TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW,
    TYPE_MASK_VELOCITY_YAW_RATE,
    SetpointKind,
    autopilot_for_heartbeat,
    classify_type_mask,
)
from bridge.mavlink.codec import MavlinkCodec
from mock_autopilot import physics
from mock_autopilot.config import MockConfig
from mock_autopilot.dynamics import PRESETS
from mock_autopilot.streams import StreamScheduler

# ---------------------------------------------------------------- shared tables


def test_autopilot_tables_match_the_contract() -> None:
    px4, apm = AUTOPILOTS["px4"], AUTOPILOTS["ardupilot"]
    assert {m: px4.custom_mode(m) for m in ["POSCTL", "OFFBOARD", "AUTO.TAKEOFF"]} == {
        "POSCTL": 196608,
        "OFFBOARD": 393216,
        "AUTO.TAKEOFF": 33816576,
    }
    assert px4.custom_mode("AUTO.LOITER") == 50593792
    assert px4.custom_mode("AUTO.LAND") == 100925440
    assert [apm.custom_mode(m) for m in ["GUIDED", "LOITER", "RTL", "LAND"]] == [4, 5, 6, 9]
    assert (TYPE_MASK_VELOCITY, TYPE_MASK_VELOCITY_YAW, TYPE_MASK_VELOCITY_YAW_RATE) == (
        3527,
        2503,
        1479,
    )
    for mask in (3527, 2503, 1479):
        assert classify_type_mask(mask) == SetpointKind.VELOCITY
    for ap in (px4, apm):
        for mode in ap.modes:
            p = ap.set_mode_params(mode)
            assert ap.mode_from_set_mode(p[0], p[1], p[2]) == mode
            assert ap.mode_name(ap.custom_mode(mode), 1) == mode
    assert px4.set_mode_params("AUTO.LAND")[:3] == (1.0, 4.0, 6.0)
    assert apm.set_mode_params("GUIDED")[:3] == (1.0, 4.0, 0)
    assert autopilot_for_heartbeat(12) is px4 and autopilot_for_heartbeat(3) is apm
    assert autopilot_for_heartbeat(8) is None
    assert px4.mode_name(393216, 0) is None  # custom-mode flag clear
    assert px4.mode_from_set_mode(math.nan, 6, 0) is None


# ---------------------------------------------------------------- physics


def test_first_order_response_and_exact_composition() -> None:
    cmd = physics.Command(vn_m_s=2.0)
    a = physics.VehicleState(on_ground=False, down_m=-5.0)
    physics.advance(a, cmd, 1.0, tau_s=1.0)
    assert a.vn_m_s == pytest.approx(2.0 * (1 - math.exp(-1.0)))
    b = physics.VehicleState(on_ground=False, down_m=-5.0)
    for _ in range(100):
        physics.advance(b, cmd, 0.01, tau_s=1.0)
    assert (b.north_m, b.vn_m_s) == pytest.approx((a.north_m, a.vn_m_s), abs=1e-12)


def test_saturation_keeps_direction_and_wind_drifts() -> None:
    s = physics.VehicleState(on_ground=False, down_m=-5.0)
    physics.advance(s, physics.Command(30.0, 40.0, v_max_xy_m_s=5.0), 1.0, wind_ne_m_s=(0.5, 0))
    assert (s.vn_m_s, s.ve_m_s) == pytest.approx((3.0, 4.0))
    assert (s.north_m, s.east_m) == pytest.approx((3.5, 4.0))


def test_reported_velocity_is_ground_velocity_with_the_wind() -> None:
    """What an autopilot's estimator reports is the ground velocity: drift included, in
    both position messages, only while airborne (on the ground it is 0)."""
    sim = CoreSim(wind_ne_m_s=(0.3, -0.2))
    grounded = [m for m in sim.run(1.0) if m.get_type() == "GLOBAL_POSITION_INT"]
    assert grounded and all((m.vx, m.vy) == (0, 0) for m in grounded)
    sim.command(400, 1)
    sim.command(22, *([math.nan] * 7))
    sim.run(12.0)
    sim.run(13.0, stream=(2.0, 1.0, 0.0))
    sim.set_mode("OFFBOARD")
    msgs = sim.run(16.0, stream=(2.0, 1.0, 0.0))
    gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    lpn = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert (gpi.vx, gpi.vy) == (230, 80)  # cm/s: (2.0 + 0.3, 1.0 - 0.2)
    assert (lpn.vx, lpn.vy) == pytest.approx((2.3, 0.8), abs=1e-6)


def test_ground_holds_vehicle_at_rest() -> None:
    s = physics.VehicleState()
    physics.advance(s, physics.Command(5.0, 0.0, 1.0), 1.0)
    assert (s.north_m, s.down_m, s.on_ground) == (0.0, 0.0, True)


# ---------------------------------------------------------------- streams


def test_stream_scheduler_keeps_phase_and_does_not_burst() -> None:
    sch = StreamScheduler({"A": 10.0, "B": 0.0}, now_s=0.0)
    times = [t / 100 for t in range(0, 101) if "A" in sch.due(t / 100)]
    assert len(times) == 11 and "B" not in sch.due(5.0)
    sch = StreamScheduler({"A": 50.0}, now_s=0.0)
    sch.due(0.0)
    assert sch.due(1.0) == ["A"]  # late tick: one message, not 50
    assert sch.due(1.001) == []


# ---------------------------------------------------------------- speed independence


def _scripted_flight(dt_s: float, personality: str, **cfg: object) -> list[tuple[float, ...]]:
    """Same commands at the same simulated times, stepped every ``dt_s``."""
    sim = CoreSim(personality, **cfg)
    samples: list[tuple[float, ...]] = []

    def at(t: float) -> None:
        sim.run(t, dt_s=dt_s)
        s = sim.vehicle.state
        samples.append((t, s.north_m, s.east_m, s.down_m, s.vn_m_s, s.ve_m_s))

    at(6.0)
    if personality == "px4":
        sim.command(400, 1)
        sim.command(22, *([math.nan] * 7))
    else:
        sim.set_mode("GUIDED")
        sim.command(400, 1)
        sim.command(22, 0, 0, 0, 0, 0, 0, 8.0)
    at(12.0)
    for k in range(40):  # 4 s of setpoints at 10 Hz, fed at exact times
        at(12.0 + 0.1 * k)
        sim.velocity(2.0, math.sin(0.3 * k), 0.0)
        if personality == "px4" and k == 5:
            sim.set_mode("OFFBOARD")
    for t in (16.5, 17.0, 18.0, 25.0):  # offboard loss / GUID_TIMEOUT, then hold
        at(t)
    return samples


@pytest.mark.parametrize(
    ("personality", "model"),
    [(p, {"tau_s": tau}) for p in ("px4", "ardupilot") for tau in (0.0, 0.5)]
    + [("px4", {"dynamics": PRESETS["px4-sih"]}),
       ("ardupilot", {"dynamics": PRESETS["arducopter-sitl"]})],
)  # fmt: skip
def test_trajectory_independent_of_step_pattern(personality: str, model: dict[str, Any]) -> None:
    cfg = {**model, "wind_ne_m_s": (0.3, -0.2)}
    fine = _scripted_flight(0.02, personality, **cfg)  # --speed 1 at 50 Hz ticks
    coarse = _scripted_flight(0.2, personality, **cfg)  # --speed 10 at 50 Hz ticks
    assert len(fine) == len(coarse)
    moved = max(abs(s[1]) for s in fine)
    assert moved > 5.0, "the script should actually fly"
    for a, b in zip(fine, coarse, strict=True):
        assert a == pytest.approx(b, abs=1e-6)


def test_position_noise_is_seeded() -> None:
    def reported(seed: int) -> list[float]:
        sim = CoreSim(pos_noise_m=0.5, seed=seed)
        return [m.x for m in sim.run(1.0) if m.get_type() == "LOCAL_POSITION_NED"]

    a, b, c = reported(1), reported(1), reported(2)
    assert a == b and a != c
    assert 0.2 < (sum(x * x for x in a) / len(a)) ** 0.5 < 0.9

    # A function of simulated time: the same report times give the same noise whatever
    # the tick pattern (--speed) and however many ticks were skipped.
    def by_time(dt_s: float) -> dict[int, float]:
        sim = CoreSim(pos_noise_m=0.5, seed=4)
        return {
            m.time_boot_ms: m.x for m in sim.run(2.0, dt_s=dt_s)
            if m.get_type() == "LOCAL_POSITION_NED"
        }  # fmt: skip

    fine, coarse = by_time(0.02), by_time(0.1)
    common = fine.keys() & coarse.keys()
    assert len(common) >= 15 and all(fine[t] == coarse[t] for t in common)


# ---------------------------------------------------------------- robust input


def _state(sim: CoreSim) -> tuple[object, ...]:
    v = sim.vehicle
    return (v.armed, v.mode, v.landed, v.setpoint, dict(v.params.values))


def test_garbage_crc_mavlink1_and_other_systems_change_nothing() -> None:
    sim = CoreSim()
    sim.run(1.5)
    before = _state(sim)
    arm = sim.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    good = bytearray(sim.client.encode(arm))
    bad_crc = bytes(good[:-1]) + bytes([good[-1] ^ 0xFF])
    v1 = arm.pack(sim.mav, force_mavlink1=True)
    other = MavlinkCodec(255, 190).encode(
        sim.mav.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    )
    for data in [b"", b"\x00" * 300, b"\xfd" * 40, bad_crc, v1, other, bytes(good[:7])]:
        assert sim.feed_bytes(data) == []
    assert _state(sim) == before
    assert sim.rx.rx_errors >= 4
    # The parser recovers: the good frame still works afterwards.
    replies = sim.feed_bytes(bytes(good))
    assert [r.result for r in replies if r.get_type() == "COMMAND_ACK"] == [0]
    assert sim.vehicle.armed


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_fuzzed_datagrams_never_crash_or_change_state(data: bytes) -> None:
    sim = CoreSim()
    before = _state(sim)
    sim.feed_bytes(data)
    assert _state(sim) == before


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_bitflipped_valid_frames_never_crash(seed: int) -> None:
    rng = random.Random(seed)
    sim = CoreSim()
    sim.run(1.5)
    frames = [
        sim.client.encode(sim.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
        sim.client.encode(sim.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 5.0, 9)),
        sim.client.encode(
            sim.mav.set_position_target_local_ned_encode(
                0, 1, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
            )
        ),
    ]
    data = bytearray(rng.choice(frames))
    pos = rng.randrange(1, len(data))  # keep the magic byte, corrupt the rest
    data[pos] ^= 1 << rng.randrange(8)
    before = _state(sim)
    sim.feed_bytes(bytes(data))
    # A flip in the payload or header fails the CRC; the state must not change.
    assert _state(sim) == before


def test_flood_of_valid_setpoints_is_handled() -> None:
    sim = CoreSim()
    frame = sim.client.encode(
        sim.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
        )
    )
    sim.feed_bytes(frame * 50)  # 50 frames in one datagram
    assert sim.vehicle.counters.setpoints == 50
    assert not sim.vehicle.armed


# ---------------------------------------------------------------- configuration


def test_homes_on_a_line_are_spacing_apart() -> None:
    cfg = MockConfig(vehicles=4, spacing_m=12.0)
    v0 = cfg.vehicle_config(0)
    for i in range(4):
        vi = cfg.vehicle_config(i)
        n, e, d = pymap3d.geodetic2ned(
            vi.home_lat_deg, vi.home_lon_deg, vi.home_alt_m,
            v0.home_lat_deg, v0.home_lon_deg, v0.home_alt_m,
        )  # fmt: skip
        assert (n, e, d) == pytest.approx((0.0, 12.0 * i, 0.0), abs=1e-6)
        assert vi.sysid == i + 1
    grid = MockConfig(vehicles=4, layout="grid", spacing_m=5.0)
    assert [grid.home_offset_ne_m(i) for i in range(4)] == [(0, 0), (0, 5), (5, 0), (5, 5)]


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("vehicles", {"vehicles": 0}),
        ("vehicles", {"vehicles": 251}),
        ("base_port", {"vehicles": 41, "base_port": 65535 - 250 - 40}),
        ("personality", {"personality": "inav"}),
        ("speed", {"speed": 0.0}),
        ("gcs_port", {"gcs_port": 14540}),
        ("gcs_port", {"vehicles": 12, "gcs_port": 14550}),
        ("tau_s", {"tau_s": -1.0}),
        ("failsafe", {"failsafe": "rtl"}),
        ("param", {"param_overrides": (("NOPE", 1.0),)}),
    ],
)
def test_config_errors_name_the_field(field: str, kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError) as err:
        MockConfig(**kwargs)  # type: ignore[arg-type]
    assert err.value.field == field


def test_port_scheme_keeps_px4s_offset_to_40_and_never_overlaps_up_to_250() -> None:
    small = MockConfig(vehicles=40, base_port=20000)
    assert [small.local_port(i) for i in (0, 39)] == [20040, 20079]  # PX4 SITL's 14580 + i
    for n in (41, 64, 250):
        cfg = MockConfig(vehicles=n, base_port=20000, gcs_port=0)
        offboard = {cfg.offboard_port(i) for i in range(n)}
        local = {cfg.local_port(i) for i in range(n)}
        assert len(offboard) == len(local) == n and not offboard & local
        assert max(local) == 20000 + 250 + n - 1
    # The default GCS port 14550 lies among the vehicle ports above 10 vehicles.
    with pytest.raises(ConfigError, match="collides"):
        MockConfig(vehicles=64, gcs_port=14550)


def test_fast_geodesy_matches_pymap3d_below_wire_resolution() -> None:
    from mock_autopilot.geodesy import NedToGeodetic

    conv = NedToGeodetic(47.397742, 8.545594, 488.0)
    rng = random.Random(3)
    point = [0.0, 0.0, -10.0]
    for _ in range(2000):  # a random walk over ~km scales, re-anchoring on the way
        point = [point[0] + rng.uniform(-5, 5), point[1] + rng.uniform(-5, 5), -10.0]
        lat, lon, alt = conv.convert(*point)
        exact = pymap3d.ned2geodetic(*point, 47.397742, 8.545594, 488.0)
        assert abs(lat - exact[0]) * 1.11e5 < 0.002  # metres, vs 1e-7 deg ~ 1.1 cm
        assert abs(lon - exact[1]) * 1.11e5 * math.cos(math.radians(lat)) < 0.002
        assert abs(alt - exact[2]) < 0.001


def test_cli_defaults_turn_gcs_off_only_when_it_collides() -> None:
    from mock_autopilot.cli import build_parser, config_from_args

    parse = build_parser().parse_args
    assert config_from_args(parse([])).gcs_port == 14550
    assert config_from_args(parse(["--vehicles", "32"])).gcs_port == 0
    with pytest.raises(ConfigError):
        config_from_args(parse(["--vehicles", "32", "--gcs-port", "14550"]))
    cfg = config_from_args(parse(["--signing-key", "ab" * 32, "--home", "1,2,3"]))
    assert cfg.signing_key == bytes([0xAB] * 32)
    assert (cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m) == (1.0, 2.0, 3.0)
    with pytest.raises(ConfigError):
        config_from_args(parse(["--wind", "1"]))


_floats32 = st.one_of(
    st.floats(width=32, allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1.0, -1.0, 21196.0, 148.0, 242.0, 32.0, 1e9, -1e9]),
)


@settings(max_examples=150, deadline=None)
@given(
    personality=st.sampled_from(["px4", "ardupilot"]),
    command=st.one_of(
        st.sampled_from([20, 21, 22, 176, 400, 510, 511, 512, 520]), st.integers(0, 65535)
    ),
    params=st.lists(_floats32, min_size=7, max_size=7),
    frame=st.integers(0, 255),
    mask=st.integers(0, 65535),
    values=st.lists(_floats32, min_size=11, max_size=11),
)
def test_valid_frames_with_random_fields_never_raise(
    personality: str,
    command: int,
    params: list[float],
    frame: int,
    mask: int,
    values: list[float],
) -> None:
    sim = CoreSim(personality, ekf_init_s=0.0)
    sim.run(0.1)
    acks = [
        r
        for r in sim.send(sim.mav.command_long_encode(1, 1, command, 0, *params))
        if r.get_type() == "COMMAND_ACK"
    ]
    assert len(acks) == 1 and acks[0].command == command
    sim.send(sim.mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, *values))
    sim.send(sim.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", values[0], 9))
    sim.send(sim.mav.param_set_encode(1, 1, b"DISARM_DELAY", values[1], 4))
    sim.send(sim.mav.param_request_read_encode(1, 1, b"", int(mask) - 32768))
    sim.send(sim.mav.set_mode_encode(1, int(mask) & 0xFF, int(frame) << 16))
    sim.run(sim.t + 1.5, dt_s=0.1)
    s = sim.vehicle.state
    assert all(math.isfinite(x) for x in (s.north_m, s.east_m, s.down_m, s.vn_m_s))
