"""``--drift-source``: the daemon measures the drift from the velocity its autopilot
reports, or from the velocity of the position it reports, fed real MAVLink frames as its
socket would feed them (``ControlPath.on_link_data``)."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.cli import build_parser, config_from_args
from bridge.daemon import Daemon
from bridge.mavlink.codec import MavlinkCodec

AUTOPILOT = ("127.0.0.1", 14540)
LAT, LON = 47.397742, 8.545594
# 1e-7 deg of latitude in metres (WGS84, at LAT): the fixes below move 27 of them north.
DEG7_M = 0.0111319


def _daemon(*flags: str) -> Daemon:
    args = build_parser().parse_args(
        ["--connect", f"udpin:{AUTOPILOT[0]}:{AUTOPILOT[1]}", "--target", f"{LAT},{LON}",
         "--drift-compensation", *flags]
    )  # fmt: skip
    return Daemon(config_from_args(args), clock=lambda: 100.0)


def _feed(d: Daemon, fixes: list[tuple[int, int]]) -> None:
    """HEARTBEAT, then one GLOBAL_POSITION_INT per (time_boot_ms, latitude step in 1e-7
    deg) whose reported velocity is zero: a vehicle that drifts without knowing it."""
    c = MavlinkCodec(1, 1)
    d.path.on_link_data(c.encode(c.mav.heartbeat_encode(2, 12, 157, 393216, 4)), AUTOPILOT)
    lat, lon = int(LAT * 1e7), int(LON * 1e7)
    for t_ms, dlat in fixes:
        msg = c.mav.global_position_int_encode(t_ms, lat + dlat, lon, 498_000, 10_000, 0, 0, 0, 0)
        d.path.on_link_data(c.encode(msg), AUTOPILOT)


def test_position_source_sees_the_drift_the_reported_velocity_does_not() -> None:
    by_position = _daemon("--drift-source", "position")
    _feed(by_position, [(60_000, 0), (60_100, 27), (60_200, 54)])
    got = by_position.path.state.measured_velocity()
    assert got is not None
    t_s, vel = got
    assert t_s == pytest.approx(60.2)  # on the autopilot's clock
    np.testing.assert_allclose(vel, [27 * DEG7_M / 0.1, 0.0], atol=0.01)  # 3.0 m/s north
    by_velocity = _daemon()
    _feed(by_velocity, [(60_000, 0), (60_100, 27), (60_200, 54)])
    got = by_velocity.path.state.measured_velocity()
    assert got is not None and got[1].tolist() == [0.0, 0.0]  # what the autopilot said


def test_position_source_never_differences_across_a_jump() -> None:
    """An estimator reset moves the fix by metres at once: no velocity from it."""
    d = _daemon("--drift-source", "position")
    _feed(d, [(60_000, 0), (60_100, 27)])
    before = d.path.state.measured_velocity()
    _feed(d, [(60_200, 27 + 900)])  # 10 m in 0.1 s
    assert d.path.state.measured_velocity() is before  # unchanged
    _feed(d, [(60_300, 927 + 27)])  # and differences from the new fix on
    got = d.path.state.measured_velocity()
    assert got is not None and got[0] == pytest.approx(60.3)
    np.testing.assert_allclose(got[1], [27 * DEG7_M / 0.1, 0.0], atol=0.01)
