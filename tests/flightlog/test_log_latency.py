"""Command latency from a log: each setpoint sent, and the autopilot's report of the
target it tracks (POSITION_TARGET_LOCAL_NED inside the raw inbound MAVLink)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from flightlog_helpers import MISSION, START_NS

from bridge.flightlog import FlightLogWriter
from bridge.flightlog.latency import KEPT_UP_P99_S, command_latency, latency_summary
from bridge.flightlog.reader import read_log
from bridge.guidance import NFStep
from bridge.mavlink.codec import MavlinkCodec

AUTOPILOT = MavlinkCodec(1, 1)


def echo(t_s: float, vel: tuple[float, float, float]) -> bytes:
    """A datagram as the autopilot sends it: GLOBAL_POSITION_INT + the target it tracks."""
    ms = round(t_s * 1000)
    gpi = AUTOPILOT.mav.global_position_int_encode(ms, 0, 0, 0, 0, 0, 0, 0, 0)
    tgt = AUTOPILOT.mav.position_target_local_ned_encode(ms, 1, 2503, 0, 0, 0, *vel, 0, 0, 0, 0, 0)
    return AUTOPILOT.encode(gpi) + AUTOPILOT.encode(tgt)


def flight(path: Path, delay_s: float, slow_at: int | None = None) -> None:
    """A vehicle sending a new velocity every 0.1 s; the autopilot reports each one
    ``delay_s`` later (one of them 3 s late at step ``slow_at``); before and after the
    guidance phase, zero-velocity targets that must not count."""
    step = NFStep(np.zeros(2), 0.5, np.zeros(2), 1, float("inf"), 1.0)
    with FlightLogWriter(path, dict(MISSION, n=1), START_NS) as log:
        log.setpoint(1, 0.0, vn_m_s=0.0, ve_m_s=0.0)  # pre-stream: not guidance
        for k in range(100):
            t = 1.0 + 0.1 * k
            vel = (1.0 + 0.01 * k, -0.5, 0.0)
            log.guidance(1, t, own_ne_m=[0, 0], neighbours_ne_m=[], target_ne_m=[0, 0],
                         step=step)  # fmt: skip
            log.setpoint(1, t, vn_m_s=vel[0], ve_m_s=vel[1], vd_m_s=vel[2])
            late = 3.0 if k == slow_at else delay_s
            if t + late <= 1.0 + 0.1 * 99:
                log.mavlink(1, t + late, "in", echo(t + late, vel))
        log.mavlink(1, 20.0, "in", echo(20.0, (0.0, 0.0, 0.0)))  # hold after the end


def test_the_latency_is_what_the_autopilot_took(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    flight(path, delay_s=0.05)
    per, overall = command_latency(read_log(path))
    assert overall is not None and set(per) == {1}
    assert overall.matched == 99  # the zero targets outside guidance are not matched
    assert overall.p50_s == pytest.approx(0.05, abs=1e-3)  # ms stamps
    assert overall.max_s == pytest.approx(0.05, abs=1e-3)
    assert latency_summary(read_log(path))["kept_up"] is True


def test_one_late_command_shows_in_the_max_and_a_slow_link_fails_kept_up(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    flight(path, delay_s=0.05, slow_at=10)
    _, overall = command_latency(read_log(path))
    assert overall is not None and overall.max_s == pytest.approx(3.0, abs=1e-3)
    slow = tmp_path / "slow.mcap"
    flight(slow, delay_s=KEPT_UP_P99_S + 0.3)
    summary = latency_summary(read_log(slow))
    assert summary["kept_up"] is False
    assert summary["command_latency"]["p99_s"] == pytest.approx(0.8, abs=1e-3)  # type: ignore[index]


def test_a_log_without_reports_says_unknown(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    with FlightLogWriter(path, dict(MISSION, n=1), START_NS) as log:
        log.setpoint(1, 1.0, vn_m_s=1.0, ve_m_s=0.0)
    assert latency_summary(read_log(path)) == {"command_latency": None, "kept_up": None}
