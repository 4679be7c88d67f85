"""sitl.fly_estimate.RangeSimulator: the ranges real firmware's bridges get.

Fed GLOBAL_POSITION_INT as the harness hears them, it sends DISTANCE_SENSOR to each
vehicle's bridge over a real loopback socket, at most ``range_rate_hz`` on the vehicle's
clock, and counts per vehicle what it heard and sent (the flight summary's
``range_simulator``: a flight whose bridges got few ranges says where they were lost).
"""

from __future__ import annotations

import socket

import numpy as np
import pytest

from bridge.estimation.ranging import slant_range_m
from bridge.frames import MissionFrame
from bridge.guidance.config import MissionConfig
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.ranges import decode_range
from sitl.fly_estimate import FlyEstimate, RangeSimulator

FRAME = MissionFrame(47.3977, 8.5456, 488.0)
TARGET = np.array([40.0, 0.0])


def _position(codec: MavlinkCodec, boot_ms: int, north_m: float) -> object:
    lat, lon, alt = FRAME.to_geodetic(north_m, 0.0, -10.0)
    data = codec.encode(
        codec.mav.global_position_int_encode(
            boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 10_000, 0, 0, 0, 0
        )
    )
    (msg,) = MavlinkCodec(255, 190).parse_buffer(data)
    return msg


def test_ranges_at_the_rate_asked_to_the_vehicles_bridge_with_counts() -> None:
    cfg = MissionConfig(radius_m=30.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as bridge:
        bridge.bind(("127.0.0.1", 0))
        bridge.settimeout(2.0)
        sim = RangeSimulator(
            FlyEstimate(range_rate_hz=10.0), FRAME, cfg, {2: bridge.getsockname()}, seed=3,
            target_at=lambda t: TARGET,
        )  # fmt: skip
        try:
            vehicle2, vehicle7 = MavlinkCodec(2, 1), MavlinkCodec(7, 1)
            for k in range(40):  # 2 s of positions at 20 Hz, 10 m south of the target
                sim.on_message(_position(vehicle2, 1000 + 50 * k, 30.0))
                sim.on_message(_position(vehicle7, 1000 + 50 * k, 30.0))  # no bridge
            rx = MavlinkCodec(255, 190)
            got = [decode_range(m) for _ in range(20) for m in rx.parse_buffer(bridge.recv(512))]
        finally:
            sim.close()
    assert sim.summary() == {"2": {"positions": 40, "ranges": 20}}
    assert all(r is not None for r in got)
    stamps = [r.time_boot_s for r in got if r is not None]
    assert stamps == pytest.approx([1.0 + 0.1 * k for k in range(20)])
    # eq. 4's noise about the slant range (10 m horizontally, 10 m up): variance
    # b1 (b2 - r)^2 + sigma0 = 26 m^2 at r = 14.1 m, a standard deviation of 5.1 m.
    truth = float(slant_range_m(np.array([[30.0, 0.0, -10.0]]), TARGET)[0])
    errors = np.array([r.range_m - truth for r in got if r is not None])
    assert truth == pytest.approx(np.hypot(10.0, 10.0))
    assert 2.5 < float(np.std(errors)) < 10.0 and abs(float(np.mean(errors))) < 6.0


def test_positions_at_the_range_rate_with_jitter_each_give_a_range() -> None:
    # ArduPilot streams its position at 10 Hz of its clock with a few ms of jitter;
    # a minimum spacing of 100 ms dropped those that came early (809 of 850 sent in a
    # flight). One range per 100 ms slot sends all of them, and a repeat none.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as bridge:
        bridge.bind(("127.0.0.1", 0))
        sim = RangeSimulator(
            FlyEstimate(range_rate_hz=10.0), FRAME, MissionConfig(radius_m=30.0),
            {2: bridge.getsockname()}, seed=3, target_at=lambda t: TARGET,
        )  # fmt: skip
        try:
            v = MavlinkCodec(2, 1)
            jitter_ms = [0, 8, -7, 3, -9, 9, -2, 0, 6, -8]
            for k, j in enumerate(jitter_ms):
                sim.on_message(_position(v, 2050 + 100 * k + j, 30.0))
            sim.on_message(_position(v, 2050 + 100 * 9 - 8, 30.0))  # the last one again
            sim.on_message(_position(v, 2050 + 100 * 8, 30.0))  # reordered: an old slot
            sim.on_message(_position(v, 50, 30.0))  # rebooted: its clock starts again
        finally:
            sim.close()
    assert sim.summary() == {"2": {"positions": 13, "ranges": 11}}
