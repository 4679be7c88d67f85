"""The daemon's pure parts beside the start-up machine and the failsafes: the vehicle state
its messages build (``bridge.autopilot_state``) and who commands (``bridge.authority``),
fed real pymavlink messages, time advanced by hand."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from bridge.authority import Authority, Outcome
from bridge.autopilot_state import AutopilotState, has_fix, home_alt_m, is_vehicle_heartbeat
from bridge.cli import build_parser, config_from_args
from bridge.config import BridgeConfig
from bridge.drift import PositionRate
from bridge.frames import MissionFrame
from bridge.mavlink.autopilots import MAV_MODE_FLAG_SAFETY_ARMED
from bridge.mavlink.codec import MavlinkCodec
from bridge.offboard import Phase, SetpointKind
from bridge.safety import Verdict
from bridge.stalls import StallGuard

LAT, LON = 47.397742, 8.545594
PX4_OFFBOARD = 6 << 16  # PX4 custom main mode OFFBOARD
PX4_POSCTL = 3 << 16
CUSTOM = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _codec(sysid: int = 1, compid: int = 1) -> MavlinkCodec:
    return MavlinkCodec(sysid, compid)


def _hb(custom_mode: int, armed: bool = False, *, mav_type: int = 2, autopilot: int = 12,
        compid: int = 1) -> object:  # fmt: skip
    c = _codec(compid=compid)
    base = CUSTOM | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    msg = c.mav.heartbeat_encode(mav_type, autopilot, base, custom_mode, 4)
    return c.parse_buffer(c.encode(msg))[0]


def _gpi(t_ms: int, dlat_e7: int = 0, rel_alt_mm: int = 20_000, vx_cm_s: int = 0) -> object:
    c = _codec()
    msg = c.mav.global_position_int_encode(
        t_ms, int(LAT * 1e7) + dlat_e7, int(LON * 1e7), 500_000 + rel_alt_mm, rel_alt_mm,
        vx_cm_s, 0, 0, 0,
    )  # fmt: skip
    return c.parse_buffer(c.encode(msg))[0]


def _cfg(*flags: str) -> BridgeConfig:
    args = build_parser().parse_args(
        ["--connect", "udpin:127.0.0.1:14540", "--target", f"{LAT},{LON}", *flags]
    )
    return config_from_args(args)


# -- the vehicle state ---------------------------------------------------------------------
def test_only_the_flight_controllers_own_heartbeat_counts() -> None:
    assert is_vehicle_heartbeat(_hb(PX4_POSCTL))
    assert not is_vehicle_heartbeat(_hb(PX4_POSCTL, compid=191))  # a companion's
    assert not is_vehicle_heartbeat(_hb(0, mav_type=6, autopilot=8))  # a GCS
    assert not is_vehicle_heartbeat(_hb(0, autopilot=8))  # MAV_AUTOPILOT_INVALID


def test_heartbeat_tells_a_change_of_mode_or_arming_once() -> None:
    s = AutopilotState()
    assert s.heartbeat(_hb(PX4_POSCTL), 1.0)  # from nothing known
    assert not s.heartbeat(_hb(PX4_POSCTL), 2.0)
    assert s.heartbeat(_hb(PX4_POSCTL, armed=True), 3.0) and s.armed
    assert s.heartbeat(_hb(PX4_OFFBOARD, armed=True), 4.0)
    assert s.hb_at_s == 4.0 and s.mav_autopilot == 12 and s.custom_mode == PX4_OFFBOARD


def test_position_is_placed_in_the_mission_frame() -> None:
    msg = _gpi(60_000, dlat_e7=900)  # 900e-7 deg north of the origin, 20 m up
    c = _codec()
    no_fix = c.parse_buffer(c.encode(c.mav.global_position_int_encode(5, 0, 0, 0, 0, 0, 0, 0, 0)))
    assert has_fix(msg) and not has_fix(no_fix[0])
    frame = MissionFrame(LAT, LON, home_alt_m(msg))
    s = AutopilotState()
    ned = s.position(msg, 7.0, frame)
    expected = pymap3d.geodetic2ned(LAT + 900e-7, LON, 520.0, LAT, LON, 500.0)
    np.testing.assert_allclose(ned, expected, atol=1e-6)
    assert 10.0 < ned[0] < 10.02  # 9e-5 deg of latitude on the meridian at 47.4 deg
    assert s.own_ne_m is not None and s.own_ne_m.tolist() == ned[:2].tolist()
    assert s.gpi_at_s == 7.0 and s.rel_alt_m == pytest.approx(20.0)
    obs = s.observed(link_secured=False)
    assert obs.position_at_s == 7.0 and obs.rel_alt_m == pytest.approx(20.0)
    assert obs.link_secured is False


def test_home_altitude_is_the_fix_minus_its_height() -> None:
    assert home_alt_m(_gpi(1, rel_alt_mm=12_345)) == pytest.approx(500.0)


def test_measured_velocity_is_the_reported_one_or_that_of_the_positions() -> None:
    frame = MissionFrame(LAT, LON, 500.0)
    reported = AutopilotState()
    reported.position(_gpi(60_000, vx_cm_s=150), 3.0, frame)
    got = reported.measured_velocity()
    assert got is not None and got[0] == 3.0 and got[1].tolist() == [1.5, 0.0]
    by_position = AutopilotState(PositionRate(max_speed_m_s=12.0))
    for k in range(3):  # 9e-7 deg a tenth of a second: 1.0 m/s north, reported as 1.5
        by_position.position(_gpi(60_000 + 100 * k, dlat_e7=9 * k, vx_cm_s=150), 3.0, frame)
    got = by_position.measured_velocity()
    assert got is not None and got[0] == pytest.approx(60.2)
    np.testing.assert_allclose(got[1], [1.002, 0.0], atol=2e-3)


# -- who commands ----------------------------------------------------------------------------
class Team:
    """An authority and the vehicle state it judges, time advanced by hand."""

    def __init__(self, *flags: str) -> None:
        self.said: list[tuple[str, str]] = []
        self.a = Authority(_cfg(*flags), lambda level, text: self.said.append((level, text)))
        self.s = AutopilotState()
        self.frame = MissionFrame(LAT, LON, 500.0)
        self.stall = StallGuard(0.0)
        self.target = np.zeros(2)

    def hear(self, t: float, custom_mode: int, armed: bool, dlat_e7: int = 0) -> Verdict:
        self.s.heard(t)
        self.s.heartbeat(_hb(custom_mode, armed), t)
        self.s.position(_gpi(int(t * 1000), dlat_e7), t, self.frame)
        return self.a.evaluate(t, self.s, self.target, self.stall)


def test_nothing_is_guarded_before_the_autopilot_is_known() -> None:
    team = Team()
    assert team.hear(1.0, PX4_POSCTL, False, dlat_e7=10**6) is Verdict.OK  # 111 km off
    assert team.a.commanding and team.a.fatal is None


def test_startup_refuses_to_take_off_outside_the_geofence() -> None:
    team = Team("--radius", "20", "--geofence", "50")
    t = 0.0
    for _ in range(400):  # the machine asks for streams, then waits for a position
        t += 0.1
        team.hear(t, PX4_POSCTL, False, dlat_e7=900)  # 10 m out: inside
        for cmd in team.a.startup_step(t, team.s, True, team.target):
            team.a.machine.on_result(cmd.label, 0, t)
        if team.a.machine.phase in (Phase.PRESTREAM, Phase.WAIT_EKF):
            break
    assert team.a.machine.phase in (Phase.PRESTREAM, Phase.WAIT_EKF) and team.a.fatal is None
    team.hear(t + 0.1, PX4_POSCTL, False, dlat_e7=9000)  # 100 m out
    team.a.startup_step(t + 0.1, team.s, True, team.target)
    assert team.a.machine.phase is Phase.FAILED
    assert team.a.fatal is Outcome.STARTUP_FAILED
    assert "geofence" in (team.a.machine.failure or "")


def _in_control(team: Team) -> None:
    """Bring the machine to CONTROL with the vehicle in OFFBOARD, armed by us."""
    t = 0.0
    for _ in range(2000):
        t += 0.05
        team.hear(t, PX4_OFFBOARD if t > 1.0 else PX4_POSCTL, t > 1.0)
        team.a.machine.on_setpoint_sent(t)
        for cmd in team.a.startup_step(t, team.s, True, team.target):
            team.a.machine.on_result(cmd.label, 0, t)
        if team.a.machine.phase is Phase.CONTROL:
            return
    raise AssertionError(team.a.machine.phase)


def test_a_pilots_takeover_stops_commanding_and_the_end_action_streams_a_climb() -> None:
    team = Team()
    _in_control(team)
    assert team.a.armed_by_us and team.a.setpoint_kind() is SetpointKind.GUIDANCE
    team.a.ending = True
    assert team.a.setpoint_kind() is SetpointKind.CLIMB  # a hover while the mode changes
    team.a.ending = False
    t = team.s.hb_at_s or 0.0
    assert team.hear(t + 0.1, PX4_POSCTL, True) is Verdict.TAKEN_OVER
    assert not team.a.commanding and team.a.setpoint_kind() is SetpointKind.NONE
    assert any("safety:" in text for _, text in team.said)


def test_leaving_the_geofence_in_flight_ends_the_run() -> None:
    team = Team("--radius", "20", "--geofence", "50")
    _in_control(team)
    t = team.s.hb_at_s or 0.0
    assert team.hear(t + 0.1, PX4_OFFBOARD, True, dlat_e7=9000) is Verdict.GEOFENCE
    assert team.a.fatal is Outcome.GEOFENCE
