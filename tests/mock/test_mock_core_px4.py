"""PX4 personality: the pure vehicle core with a hand-advanced clock."""

from __future__ import annotations

import math
import struct

import pytest
from mock_helpers import CoreSim

from bridge.mavlink.autopilots import AUTOPILOTS
from mock_autopilot.vehicle import LandedState

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
ARM, TAKEOFF, LAND = 400, 22, 21


def airborne(sim: CoreSim) -> None:
    sim.run(1.5)  # estimator ready
    assert sim.command(ARM, 1).result == ACCEPTED
    assert sim.command(TAKEOFF, *([math.nan] * 7)).result == ACCEPTED
    sim.run(sim.t + 3.0)
    assert sim.vehicle.landed == LandedState.IN_AIR


def in_offboard(sim: CoreSim, v: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    airborne(sim)
    sim.run(sim.t + 1.0, stream=v)
    assert sim.set_mode("OFFBOARD") == ACCEPTED
    sim.run(sim.t + 0.2, stream=v)
    assert sim.vehicle.mode == "OFFBOARD"


def test_heartbeat_mode_numbers_follow_px4_encoding() -> None:
    sim = CoreSim()
    hb = sim.vehicle.telemetry.build("HEARTBEAT", 0.0, None)
    assert (hb.autopilot, hb.type, hb.custom_mode) == (12, 2, 196608)
    assert hb.base_mode & 1 and not hb.base_mode & 128
    expected = {
        "POSCTL": 196608,
        "OFFBOARD": 393216,
        "AUTO.LOITER": 50593792,
        "AUTO.LAND": 100925440,
    }
    for mode, word in expected.items():
        assert sim.set_mode(mode) == ACCEPTED
        assert sim.vehicle.telemetry.build("HEARTBEAT", sim.t, None).custom_mode == word
    airborne(sim)
    assert any(m.get_type() == "HEARTBEAT" and m.custom_mode == 33816576 for _, m in sim.out), (
        "AUTO.TAKEOFF not shown while taking off"
    )


def test_offboard_on_ground_accepted_but_arming_needs_stream() -> None:
    sim = CoreSim()
    sim.run(1.5)
    assert sim.set_mode("OFFBOARD") == ACCEPTED
    assert sim.heartbeat_mode() == "OFFBOARD"
    assert sim.command(ARM, 1).result == TEMPORARILY_REJECTED
    assert not sim.vehicle.armed
    sim.velocity(0, 0, 0)
    sim.run(sim.t + 1.05)  # the setpoint is now older than COM_OF_LOSS_T: no stream
    assert sim.command(ARM, 1).result == TEMPORARILY_REJECTED
    sim.run(sim.t + 1.0, stream=(0.0, 0.0, 0.0), stream_hz=2.0)
    assert sim.command(ARM, 1).result == ACCEPTED
    assert sim.vehicle.armed


def test_offboard_in_flight_without_stream_acked_but_not_entered() -> None:
    sim = CoreSim()
    airborne(sim)
    before = sim.heartbeat_mode()
    assert sim.set_mode("OFFBOARD") == ACCEPTED
    sim.run(sim.t + 2.0)
    assert sim.heartbeat_mode() == before == "AUTO.LOITER"
    # With a stream it switches (within a second).
    sim.run(sim.t + 0.5, stream=(1.0, 0.0, 0.0))
    assert sim.set_mode("OFFBOARD") == ACCEPTED
    sim.run(sim.t + 1.0, stream=(1.0, 0.0, 0.0))
    assert sim.heartbeat_mode() == "OFFBOARD"


@pytest.mark.parametrize("loss_s", [1.0, 2.5])
def test_offboard_loss_after_com_of_loss_t_then_hold(loss_s: float) -> None:
    sim = CoreSim(failsafe="hold")
    sim.send(sim.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", loss_s, 9))
    in_offboard(sim, (1.0, 0.0, 0.0))
    sim.run(sim.t + 2.0, stream=(1.0, 0.0, 0.0))
    t_last = sim.vehicle.setpoint.received_s
    while sim.vehicle.mode == "OFFBOARD":
        sim.run(sim.t + 0.01)
        assert sim.t < t_last + 10
    assert t_last + loss_s < sim.t <= t_last + loss_s + 0.02
    assert sim.vehicle.mode == "AUTO.LOITER"
    assert any("Failsafe" in t for t in sim.texts())
    # The next heartbeat shows it: 1.0 .. 2.0 s after the last setpoint for the default.
    sim.run(sim.t + 1.1)
    hb_times = [
        t
        for t, m in sim.out
        if m.get_type() == "HEARTBEAT" and m.custom_mode == 50593792 and t > t_last
    ]
    assert hb_times and loss_s <= hb_times[0] - t_last <= loss_s + 1.0
    # Hold: the vehicle stops.
    n0 = sim.vehicle.state.north_m
    sim.run(sim.t + 5.0)
    assert abs(sim.vehicle.state.north_m - n0) < 1.5


def test_offboard_loss_default_is_px4s_position_mode_which_descends_without_rc() -> None:
    """PX4 v1.16's default (COM_OBL_RC_ACT 0) as the real SIH does it with no RC: POSCTL
    shown, descends where it is, lands, disarms, then shows OFFBOARD (disarmed)."""
    sim = CoreSim()
    assert sim.vehicle.params["COM_OBL_RC_ACT"] == 0
    in_offboard(sim, (2.0, 0.0, 0.0))
    sim.run(sim.t + 1.0, stream=(2.0, 0.0, 0.0))
    sim.run(sim.t + 1.5)
    assert sim.vehicle.mode == "POSCTL" and sim.vehicle.armed
    n0, alt0 = sim.vehicle.state.north_m, -sim.vehicle.state.down_m
    sim.run(sim.t + 2.0)
    assert -sim.vehicle.state.down_m < alt0 - 0.5  # descending
    assert abs(sim.vehicle.state.north_m - n0) < 2.5  # stopping where it is
    sim.run(sim.t + 60.0)
    assert sim.vehicle.landed == LandedState.ON_GROUND and not sim.vehicle.armed
    assert sim.heartbeat_mode() == "OFFBOARD"


@pytest.mark.parametrize("failsafe", ["position", "hold", "land"])
def test_offboard_loss_is_a_fallback_that_clears_when_setpoints_return(failsafe: str) -> None:
    """PX4 keeps OFFBOARD as the user's mode under its offboard-loss fallback: setpoints
    again, and it is back in OFFBOARD at once, the descent (position, land) ended."""
    sim = CoreSim(failsafe=failsafe)
    in_offboard(sim, (2.0, 0.0, 0.0))
    sim.run(sim.t + 1.5)
    fallback = {"position": "POSCTL", "hold": "AUTO.LOITER", "land": "AUTO.LAND"}[failsafe]
    assert sim.vehicle.mode == fallback
    sim.run(sim.t + 0.5)
    alt = -sim.vehicle.state.down_m
    sim.run(sim.t + 0.05, stream=(1.0, 0.0, 0.0))
    assert sim.vehicle.mode == "OFFBOARD"
    assert any("offboard signal back" in t for t in sim.texts())
    sim.run(sim.t + 2.0, stream=(1.0, 0.0, 0.0))
    assert -sim.vehicle.state.down_m == pytest.approx(alt, abs=0.3)  # no longer descending
    assert sim.vehicle.state.vn_m_s == pytest.approx(1.0)


def test_offboard_fallback_ends_with_a_mode_the_user_chooses() -> None:
    sim = CoreSim(failsafe="hold")
    in_offboard(sim)
    sim.run(sim.t + 1.5)
    assert sim.vehicle.mode == "AUTO.LOITER"
    # Even the mode shown, once commanded, is the user's mode: no fallback left to clear.
    assert sim.set_mode("AUTO.LOITER") == ACCEPTED
    sim.run(sim.t + 0.5, stream=(0.0, 0.0, 0.0))
    assert sim.vehicle.mode == "AUTO.LOITER"


def test_offboard_loss_failsafe_land_lands_and_disarms() -> None:
    sim = CoreSim(failsafe="land")
    in_offboard(sim)
    sim.run(sim.t + 1.5)
    assert sim.vehicle.mode == "AUTO.LAND"
    sim.run(sim.t + 10.0)
    assert sim.vehicle.landed == LandedState.ON_GROUND
    assert not sim.vehicle.armed


def test_offboard_velocity_single_integrator_and_saturation() -> None:
    sim = CoreSim()
    in_offboard(sim)
    n0, e0 = sim.vehicle.state.north_m, sim.vehicle.state.east_m
    t0 = sim.t
    sim.run(t0 + 4.0, stream=(3.0, -4.0, 0.0))
    flown_s = 4.0 - 0.02  # the first setpoint arrives at the first step
    assert sim.vehicle.state.north_m - n0 == pytest.approx(3.0 * flown_s, abs=1e-9)
    assert sim.vehicle.state.east_m - e0 == pytest.approx(-4.0 * flown_s, abs=1e-9)
    n1 = sim.vehicle.state.north_m
    sim.run(sim.t + 1.0, stream=(30.0, 0.0, 0.0))  # above MPC_XY_VEL_MAX = 12
    assert sim.vehicle.state.vn_m_s == pytest.approx(12.0)
    assert sim.vehicle.state.north_m - n1 == pytest.approx(12.0, abs=0.5)


def test_takeoff_to_mis_takeoff_alt_then_hold() -> None:
    sim = CoreSim()
    sim.send(sim.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 5.0, 9))
    sim.run(1.5)
    assert sim.command(TAKEOFF, *([math.nan] * 7)).result == TEMPORARILY_REJECTED  # disarmed
    sim.command(ARM, 1)
    assert sim.command(TAKEOFF, *([math.nan] * 7)).result == ACCEPTED
    assert sim.vehicle.landed == LandedState.TAKEOFF
    sim.run(sim.t + 6.0)
    assert -sim.vehicle.state.down_m == pytest.approx(5.0, abs=1e-6)
    assert sim.vehicle.mode == "AUTO.LOITER"
    assert sim.vehicle.landed == LandedState.IN_AIR


def test_preflight_auto_disarm_after_com_disarm_prflt() -> None:
    sim = CoreSim()
    sim.run(1.5)
    sim.command(ARM, 1)
    t_arm = sim.t
    sim.run(t_arm + 9.9)
    assert sim.vehicle.armed
    sim.run(t_arm + 10.1)
    assert not sim.vehicle.armed


def test_land_then_auto_disarm_and_disarm_in_air_denied() -> None:
    sim = CoreSim()
    airborne(sim)
    assert sim.command(ARM, 0).result == DENIED
    assert sim.vehicle.armed
    assert sim.command(LAND, 0, 0, 0, math.nan).result == ACCEPTED
    assert sim.vehicle.landed == LandedState.LANDING
    sim.run(sim.t + 6.0)
    assert sim.vehicle.landed == LandedState.ON_GROUND
    assert not sim.vehicle.armed  # COM_DISARM_LAND = 2 s


def test_arming_refused_until_estimator_ready() -> None:
    sim = CoreSim(ekf_init_s=3.0)
    sim.run(1.0)
    assert sim.command(ARM, 1).result == DENIED
    sim.run(3.1)
    assert sim.command(ARM, 1).result == ACCEPTED


def test_every_command_gets_one_ack_and_version_precedes_it() -> None:
    sim = CoreSim()
    for cmd, params, result in [
        (512, (148,), ACCEPTED),
        (520, (1,), ACCEPTED),
        (512, (242,), ACCEPTED),
        (512, (397,), UNSUPPORTED),
        (12345, (), UNSUPPORTED),
        (176, (1, 99, 0), DENIED),
    ]:
        replies = sim.send(
            sim.mav.command_long_encode(1, 1, cmd, 0, *([*params] + [0] * (7 - len(params))))
        )
        kinds = [r.get_type() for r in replies]
        assert kinds.count("COMMAND_ACK") == 1
        ack = replies[kinds.index("COMMAND_ACK")]
        assert (ack.command, ack.result, ack.target_system) == (cmd, result, 255)
        if cmd in (512, 520) and params[0] in (148, 1):
            assert kinds.index("AUTOPILOT_VERSION") < kinds.index("COMMAND_ACK")
        if params[:1] == (242,):
            assert "HOME_POSITION" in kinds
    # COMMAND_INT is answered too.
    replies = sim.send(sim.mav.command_int_encode(1, 1, 0, 512, 0, 0, 148, 0, 0, 0, 0, 0, 0))
    assert [r.get_type() for r in replies] == ["AUTOPILOT_VERSION", "COMMAND_ACK"]


def test_set_message_interval_in_sim_time() -> None:
    sim = CoreSim()

    def count(kind: str, seconds: float) -> int:
        return sum(1 for m in sim.run(sim.t + seconds) if m.get_type() == kind)

    assert count("LOCAL_POSITION_NED", 2.0) == pytest.approx(100, abs=1)
    assert sim.command(511, 32, 100_000).result == ACCEPTED  # 10 Hz
    assert count("LOCAL_POSITION_NED", 2.0) == pytest.approx(20, abs=1)
    replies = sim.send(sim.mav.command_long_encode(1, 1, 510, 0, 32, 0, 0, 0, 0, 0, 0))
    assert [r.interval_us for r in replies if r.get_type() == "MESSAGE_INTERVAL"] == [100_000]
    assert sim.command(511, 32, -1).result == ACCEPTED
    assert count("LOCAL_POSITION_NED", 1.0) == 0
    assert sim.command(511, 32, 0).result == ACCEPTED  # back to the default
    assert count("LOCAL_POSITION_NED", 1.0) == pytest.approx(50, abs=1)
    assert sim.command(511, 9999, 1000).result == DENIED


def test_params_list_read_set_with_bytewise_ints() -> None:
    sim = CoreSim()
    values = [
        r
        for r in sim.send(sim.mav.param_request_list_encode(1, 1))
        if r.get_type() == "PARAM_VALUE"
    ]
    names = [v.param_id for v in values]
    assert {"COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "MPC_XY_VEL_MAX", "COM_OBL_RC_ACT"} <= set(names)
    assert [v.param_index for v in values] == list(range(len(values)))
    assert all(v.param_count == len(values) for v in values)
    (alt,) = sim.send(sim.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert alt.param_value == pytest.approx(2.5)
    (by_index,) = sim.send(sim.mav.param_request_read_encode(1, 1, b"", alt.param_index))
    assert by_index.param_id == "MIS_TAKEOFF_ALT"
    wire = struct.unpack("<f", struct.pack("<i", 4))[0]
    (echo,) = sim.send(sim.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire, 6))
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 4
    assert sim.vehicle.params["COM_OBL_RC_ACT"] == 4
    assert sim.send(sim.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9)) == []
    sim.send(sim.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", math.nan, 9))
    assert sim.vehicle.params["COM_OF_LOSS_T"] == 1.0


@pytest.mark.parametrize(
    ("frame", "mask", "values"),
    [
        (7, 3527, (1.0, 0.0, 0.0)),  # LOCAL_OFFSET_NED: not accepted by PX4 here
        (0, 3527, (1.0, 0.0, 0.0)),  # GLOBAL
        (1, 3135, (1.0, 0.0, 0.0)),  # acceleration only
        (1, 3527, (math.nan, 0.0, 0.0)),
        (1, 3527, (math.inf, 0.0, 0.0)),
    ],
)
def test_bad_setpoints_ignored_with_one_warning(
    frame: int, mask: int, values: tuple[float, float, float]
) -> None:
    sim = CoreSim()
    in_offboard(sim)
    good = sim.vehicle.setpoint
    for _ in range(10):
        sim.send(
            sim.mav.set_position_target_local_ned_encode(
                0, 1, 1, frame, mask, 0, 0, 0, *values, 0, 0, 0, 0, 0
            )
        )
    assert sim.vehicle.setpoint is good
    assert sum("Setpoint ignored" in t for t in sim.texts()) == 1


def test_messages_for_other_systems_do_not_change_state() -> None:
    sim = CoreSim()
    sim.run(1.5)
    assert sim.send(sim.mav.command_long_encode(7, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)) == []
    assert sim.send(sim.mav.command_long_encode(1, 99, ARM, 0, 1, 0, 0, 0, 0, 0, 0)) == []
    sim.send(
        sim.mav.set_position_target_local_ned_encode(
            0, 7, 1, 1, 3527, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0
        )
    )
    sim.send(sim.mav.param_set_encode(7, 1, b"COM_OF_LOSS_T", 9.0, 9))
    assert not sim.vehicle.armed and sim.vehicle.setpoint is None
    assert sim.vehicle.params["COM_OF_LOSS_T"] == 1.0
    assert sim.vehicle.counters.ignored_not_for_us == 4


def test_position_target_echoes_the_active_setpoint() -> None:
    sim = CoreSim()
    in_offboard(sim, (1.5, -0.5, 0.0))
    echoed = [
        m
        for m in sim.run(sim.t + 0.5, stream=(1.5, -0.5, 0.0))
        if m.get_type() == "POSITION_TARGET_LOCAL_NED"
    ]
    assert echoed and all((m.vx, m.vy, m.type_mask) == (1.5, -0.5, 3527) for m in echoed)


def test_mavsdk_style_yaw_setpoint_sets_heading() -> None:
    sim = CoreSim()
    in_offboard(sim)
    sim.send(
        sim.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, AUTOPILOTS["px4"].velocity_type_mask, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1.0, 0
        )
    )
    sim.run(sim.t + 0.1)
    assert sim.vehicle.state.yaw_rad == pytest.approx(1.0)


def test_return_to_launch_climbs_flies_home_and_lands() -> None:
    sim = CoreSim(param_overrides=(("RTL_RETURN_ALT", 8.0),))
    in_offboard(sim)
    sim.run(sim.t + 5.0, stream=(3.0, 2.0, 0.0))
    assert math.hypot(sim.vehicle.state.north_m, sim.vehicle.state.east_m) > 10
    assert sim.command(20).result == ACCEPTED
    assert sim.vehicle.mode == "AUTO.RTL"
    alts = [-m.z for m in sim.run(sim.t + 30.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert max(alts) == pytest.approx(8.0, abs=0.1)  # climbed to RTL_RETURN_ALT first
    s = sim.vehicle.state
    assert math.hypot(s.north_m, s.east_m) < 0.6 and s.on_ground
    assert not sim.vehicle.armed


def test_ping_and_empty_mission_for_ground_stations() -> None:
    sim = CoreSim()
    (pong,) = sim.send(sim.mav.ping_encode(123456, 7, 0, 0))
    assert (pong.time_usec, pong.seq, pong.target_system) == (123456, 7, 255)
    (count,) = sim.send(sim.mav.mission_request_list_encode(1, 1, 0))
    assert count.count == 0 and count.target_system == 255
    replies = sim.send(sim.mav.mission_count_encode(1, 1, 3, 0))
    assert [r.type for r in replies if r.get_type() == "MISSION_ACK"] == [3]  # UNSUPPORTED
