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


def _ranges_by_vehicle(feed: list[tuple[int, int]], seed: int) -> dict[int, list[float]]:
    """Feed (sysid, boot_ms) positions, 10 m south of the target, to a simulator with
    one bridge socket per vehicle; the ranges each bridge got, in order."""
    socks = {i: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for i in (2, 3)}
    try:
        for s in socks.values():
            s.bind(("127.0.0.1", 0))
            s.settimeout(2.0)
        sim = RangeSimulator(
            FlyEstimate(range_rate_hz=10.0), FRAME, MissionConfig(radius_m=30.0),
            {i: s.getsockname() for i, s in socks.items()}, seed=seed,
            target_at=lambda t: TARGET,
        )  # fmt: skip
        try:
            codecs = {i: MavlinkCodec(i, 1) for i in socks}
            for sysid, boot_ms in feed:
                sim.on_message(_position(codecs[sysid], boot_ms, 30.0))
            sent = sim.summary()
        finally:
            sim.close()
        rx = MavlinkCodec(255, 190)
        out: dict[int, list[float]] = {}
        for i, s in socks.items():
            got = [decode_range(m) for _ in range(sent[str(i)]["ranges"])
                   for m in rx.parse_buffer(s.recv(512))]  # fmt: skip
            out[i] = [r.range_m for r in got if r is not None]
        return out
    finally:
        for s in socks.values():
            s.close()


def test_a_vehicles_noise_depends_on_its_slot_not_on_the_order_heard() -> None:
    # The harness hears the vehicles in whatever order their links deliver, and loses a
    # position now and then. Each vehicle's noise is keyed by its own slot (as the mock
    # draws its k-th range from a stream of its own), so the same seed gives each
    # vehicle the same ranges whatever the interleaving: a flight's noise is its seed's.
    slots = range(20)
    interleaved = [(i, 1000 + 100 * k) for k in slots for i in (2, 3)]
    three_first = [(3, 1000 + 100 * k) for k in slots if k % 3] + [
        (2, 1000 + 100 * k) for k in slots
    ]
    a = _ranges_by_vehicle(interleaved, seed=5)
    b = _ranges_by_vehicle(three_first, seed=5)
    assert len(a[2]) == 20 and a[2] == b[2]
    # Vehicle 3's surviving slots carry the noise they had when none was lost.
    assert b[3] == [z for k, z in zip(slots, a[3], strict=True) if k % 3]
    # The two vehicles' noise differs, and so does another seed's.
    assert a[2] != a[3]
    assert _ranges_by_vehicle(interleaved, seed=6)[2] != a[2]


def test_after_a_reboot_a_slot_gets_new_noise() -> None:
    before = [(2, 1000 + 100 * k) for k in range(20)]  # 1.0 .. 2.9 s
    again = before + before[:10]  # rebooted: its clock at 1.0 s again
    got = _ranges_by_vehicle(again, seed=5)[2]
    assert len(got) == 30
    assert got[:20] == _ranges_by_vehicle(before, seed=5)[2]
    # Same slots, same positions, a new boot: not the same draws.
    assert sum(x == y for x, y in zip(got[:10], got[20:], strict=True)) <= 1
