"""ArduPilot Copter personality: the pure vehicle core with a hand-advanced clock."""

from __future__ import annotations

import pytest
from mock_helpers import CoreSim

from mock_autopilot.vehicle import LandedState

ACCEPTED, DENIED, FAILED = 0, 2, 4
ARM, TAKEOFF = 400, 22
EKF_POS_HORIZ_ABS, EKF_CONST_POS_MODE = 16, 128


def ready_guided_airborne(sim: CoreSim, alt_m: float = 10.0) -> None:
    sim.run(sim.vehicle.ekf_init_s + 0.1)
    assert sim.set_mode("GUIDED") == ACCEPTED
    assert sim.command(ARM, 1).result == ACCEPTED
    assert sim.command(TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m).result == ACCEPTED
    sim.run(sim.t + alt_m / 2.5 + 0.5)
    assert sim.vehicle.landed == LandedState.IN_AIR


def test_modes_are_plain_numbers() -> None:
    sim = CoreSim("ardupilot")
    hb = sim.vehicle.telemetry.build("HEARTBEAT", 0.0, None)
    assert (hb.autopilot, hb.type, hb.custom_mode) == (3, 2, 0)  # STABILIZE at boot
    sim.run(6.0)
    for mode, number in [("GUIDED", 4), ("LOITER", 5), ("LAND", 9)]:
        assert sim.command(176, 1, number).result == ACCEPTED
        assert sim.vehicle.telemetry.build("HEARTBEAT", sim.t, None).custom_mode == number
        assert sim.vehicle.mode == mode
    assert sim.command(176, 1, 6).result == FAILED  # RTL refused while landed
    assert sim.command(176, 1, 77).result == DENIED


def test_ekf_init_period_refuses_guided_and_takeoff() -> None:
    sim = CoreSim("ardupilot", ekf_init_s=5.0)
    reports = [m for m in sim.run(4.0) if m.get_type() == "EKF_STATUS_REPORT"]
    assert reports and all(
        not r.flags & EKF_POS_HORIZ_ABS and r.flags & EKF_CONST_POS_MODE for r in reports
    )
    assert sim.set_mode("GUIDED") == FAILED
    assert sim.vehicle.mode == "STABILIZE"
    assert sim.command(ARM, 1).result == ACCEPTED  # arming can be accepted...
    assert sim.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == FAILED  # ...takeoff not
    sim.run(sim.t + 10.1)
    assert not sim.vehicle.armed  # disarmed itself after DISARM_DELAY
    reports = [m for m in sim.run(sim.t + 2.0) if m.get_type() == "EKF_STATUS_REPORT"]
    assert all(r.flags & EKF_POS_HORIZ_ABS and not r.flags & EKF_CONST_POS_MODE for r in reports)


def test_order_that_works_guided_arm_takeoff_to_param7() -> None:
    sim = CoreSim("ardupilot")
    ready_guided_airborne(sim, 7.0)
    assert -sim.vehicle.state.down_m == pytest.approx(7.0, abs=1e-6)
    assert sim.vehicle.mode == "GUIDED"


def test_velocity_ignored_while_disarmed_or_landed() -> None:
    sim = CoreSim("ardupilot")
    sim.run(6.0)
    sim.set_mode("GUIDED")
    sim.run(sim.t + 2.0, stream=(2.0, 0.0, -1.0))
    assert sim.vehicle.setpoint is None
    sim.command(ARM, 1)
    sim.run(sim.t + 2.0, stream=(2.0, 0.0, -1.0))
    assert sim.vehicle.setpoint is None
    assert sim.vehicle.state.north_m == 0.0 and sim.vehicle.state.on_ground


def test_guided_velocity_then_zeroed_after_guid_timeout() -> None:
    sim = CoreSim("ardupilot")
    ready_guided_airborne(sim)
    sim.run(sim.t + 2.0, stream=(2.0, 1.0, 0.0))
    assert sim.vehicle.state.vn_m_s == pytest.approx(2.0)
    t_last = sim.vehicle.setpoint.received_s
    sim.run(t_last + 2.9)
    assert sim.vehicle.state.vn_m_s == pytest.approx(2.0)  # still flying the last command
    sim.run(t_last + 3.1)
    assert sim.vehicle.state.vn_m_s == 0.0 and sim.vehicle.state.ve_m_s == 0.0
    n = sim.vehicle.state.north_m
    sim.run(sim.t + 3.0)
    assert sim.vehicle.state.north_m == pytest.approx(n)
    assert sim.vehicle.mode == "GUIDED"  # no mode change, unlike PX4


def test_streams_little_until_asked() -> None:
    sim = CoreSim("ardupilot")
    n = sum(1 for m in sim.run(2.0) if m.get_type() == "LOCAL_POSITION_NED")
    assert n <= 5
    assert sim.command(511, 32, 20_000).result == ACCEPTED
    n = sum(1 for m in sim.run(sim.t + 2.0) if m.get_type() == "LOCAL_POSITION_NED")
    assert n == pytest.approx(100, abs=1)


def test_int_params_are_c_cast() -> None:
    sim = CoreSim("ardupilot")
    (v,) = sim.send(sim.mav.param_request_read_encode(1, 1, b"DISARM_DELAY", -1))
    assert v.param_value == 10.0 and v.param_type == 4
    (v,) = sim.send(sim.mav.param_set_encode(1, 1, b"GUID_TIMEOUT", 1.5, 9))
    assert v.param_value == 1.5
    ready_guided_airborne(sim)
    sim.run(sim.t + 1.0, stream=(1.0, 0.0, 0.0))
    t_last = sim.vehicle.setpoint.received_s
    sim.run(t_last + 1.6)
    assert sim.vehicle.state.vn_m_s == 0.0


def test_setup_signing_refused_while_armed_taken_while_disarmed() -> None:
    """As ArduPilot's GCS_Signing.cpp: no ACK either way; armed -> STATUSTEXT only."""
    sim = CoreSim("ardupilot")
    sim.run(6.0)
    key = list(range(32))
    assert sim.command(ARM, 1).result == ACCEPTED
    assert sim.send(sim.mav.setup_signing_encode(1, 1, key, 123)) != []
    assert sim.vehicle.signing_setup is None
    assert "ERROR: Won't setup signing when armed" in sim.texts()
    assert sim.command(ARM, 0).result == ACCEPTED
    assert sim.send(sim.mav.setup_signing_encode(1, 1, key, 123)) == []
    assert sim.vehicle.signing_setup == (bytes(key), 123)


def test_px4_ignores_setup_signing() -> None:
    sim = CoreSim("px4")
    assert sim.send(sim.mav.setup_signing_encode(1, 1, list(range(32)), 123)) == []
    assert sim.vehicle.signing_setup is None
