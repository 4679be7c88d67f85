"""Start-up state machine, per firmware, with a hand-advanced clock (no sockets, no sleeps)."""

from __future__ import annotations

from dataclasses import replace

from bridge.mavlink.autopilots import AUTOPILOTS, MAV_MODE_FLAG_SAFETY_ARMED
from bridge.offboard import (
    EKF_CONST_POS_MODE,
    EKF_POS_HORIZ_ABS,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    Command,
    Observed,
    Phase,
    SetpointKind,
    StartupMachine,
    Timing,
)

PX4 = AUTOPILOTS["px4"]
AP = AUTOPILOTS["ardupilot"]


class Sim:
    """A scripted vehicle: records commands; answers as the test says."""

    def __init__(self, autopilot_id: int) -> None:
        self.m = StartupMachine(altitude_m=20.0, position_rate_hz=10.0, timing=Timing())
        self.t = 0.0
        self.obs = Observed(heartbeat_at_s=0.0, mav_autopilot=autopilot_id)
        self.sent: list[Command] = []

    def step(self, dt: float = 0.1) -> list[Command]:
        self.t += dt
        self.obs = replace(self.obs, heartbeat_at_s=self.t)
        out = self.m.step(self.t, self.obs)
        self.sent.extend(out)
        return out

    def answer(self, cmd: Command, result: int | None) -> None:
        self.m.on_result(cmd.label, result, self.t)

    def stream(self, seconds: float, rate_hz: float = 20.0) -> None:
        for _ in range(int(seconds * rate_hz)):
            self.t += 1.0 / rate_hz
            self.m.on_setpoint_sent(self.t)
            self.sent.extend(self.m.step(self.t, self.obs))

    def run_streams(self) -> None:
        """Accept every SET_MESSAGE_INTERVAL until the machine waits for a position: the
        streams read one at a time, each awaited; then every stream off at once, sent once
        and awaited by nobody (so a starved start-up is not 25 ACK waits long)."""
        for _ in range(40):
            cmds = self.step()
            if self.m.phase is Phase.WAIT_POSITION:
                assert len(cmds) > 2 and all(c.params[1] == -1 and c.attempts == 1 for c in cmds)
                return
            assert len(cmds) <= 1
            for cmd in cmds:
                assert cmd.command == MAV_CMD_SET_MESSAGE_INTERVAL and cmd.params[1] > 0
                self.answer(cmd, 0)
        raise AssertionError(self.m.phase)

    def mode(self, name: str, armed: bool = False) -> None:
        ap = self.m.autopilot
        assert ap is not None
        base = ap.base_mode(armed, name)
        self.obs = replace(self.obs, custom_mode=ap.custom_mode(name), base_mode=base, armed=armed)

    def arm(self) -> None:
        self.obs = replace(
            self.obs, armed=True, base_mode=self.obs.base_mode | MAV_MODE_FLAG_SAFETY_ARMED
        )


def test_heartbeat_timeout_fails_with_clear_message() -> None:
    m = StartupMachine(altitude_m=20, position_rate_hz=10, timing=Timing(heartbeat_wait_s=5))
    assert m.step(0.0, Observed()) == []
    assert m.step(4.9, Observed()) == []
    m.step(5.1, Observed())
    assert m.phase is Phase.FAILED
    assert m.failure is not None and "HEARTBEAT" in m.failure and "5 s" in m.failure


def test_unknown_autopilot_is_refused() -> None:
    s = Sim(autopilot_id=8)
    s.step()
    assert s.m.phase is Phase.FAILED and "neither PX4" in (s.m.failure or "")


def test_px4_sequence_streams_before_offboard_then_arms_and_climbs() -> None:
    s = Sim(PX4.mav_autopilot)
    s.run_streams()
    intervals = [c.params[0] for c in s.sent]
    assert 33 in intervals and s.sent[0].params[1] == 100_000  # GLOBAL_POSITION_INT at 10 Hz
    # PX4's busy unasked streams (ATTITUDE 116 Hz, HIGHRES_IMU ...) and LOCAL_POSITION_NED off.
    off = {c.params[0] for c in s.sent if c.params[1] == -1}
    assert off == {32, *(msgid for _, msgid in PX4.unused_streams)}
    assert off.isdisjoint({0, 2, 33, 77, 85, 253})  # what is read, and the latency check's
    s.obs = replace(s.obs, position_at_s=s.t + 0.1, rel_alt_m=0.0)
    s.step()
    assert s.m.phase is Phase.PRESTREAM
    assert s.m.setpoint_kind() is SetpointKind.ZERO
    # Half a second of setpoints is not enough; nor is a slow stream.
    s.stream(0.5)
    assert s.m.phase is Phase.PRESTREAM
    s.stream(1.0, rate_hz=20)
    assert s.m.phase is Phase.SET_MODE
    mode_cmd = s.sent[-1]
    assert mode_cmd.command == MAV_CMD_DO_SET_MODE
    assert mode_cmd.params[:3] == (1.0, 6.0, 0.0)
    s.answer(mode_cmd, 0)
    s.mode("OFFBOARD")
    arm = s.step()
    assert s.m.confirmed_mode == "OFFBOARD" and s.m.phase is Phase.ARM
    assert arm[0].command == MAV_CMD_COMPONENT_ARM_DISARM and arm[0].params[0] == 1
    s.answer(arm[0], 0)
    s.arm()
    s.step()
    assert s.m.phase is Phase.CLIMB and s.m.setpoint_kind() is SetpointKind.CLIMB
    s.obs = replace(s.obs, rel_alt_m=19.5)
    s.step()
    assert s.m.phase is Phase.CONTROL and s.m.setpoint_kind() is SetpointKind.GUIDANCE


def test_px4_slow_prestream_does_not_switch() -> None:
    s = Sim(PX4.mav_autopilot)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1)
    s.step()
    s.stream(3.0, rate_hz=5)  # 5 Hz for 3 s: below the 10 Hz the machine insists on
    assert s.m.phase is Phase.PRESTREAM


def test_ack_accepted_but_mode_unchanged_is_retried_then_fails() -> None:
    s = Sim(PX4.mav_autopilot)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1)
    s.step()
    s.stream(1.2)
    assert s.m.phase is Phase.SET_MODE
    s.answer(s.sent[-1], 0)
    attempts = 1
    for _ in range(400):
        cmds = s.step()
        for c in cmds:
            assert c.command == MAV_CMD_DO_SET_MODE
            attempts += 1
            s.answer(c, 0)  # ACCEPTED, but HEARTBEAT keeps the old mode
        if s.m.phase is Phase.FAILED:
            break
    assert attempts == Timing().max_attempts
    assert s.m.confirmed_mode is None
    assert "not shown in HEARTBEAT" in (s.m.failure or "")


def test_mode_confirmed_late_after_retry() -> None:
    s = Sim(PX4.mav_autopilot)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1)
    s.step()
    s.stream(1.2)
    first = s.sent[-1]
    s.answer(first, 0)
    s.step(Timing().confirm_timeout_s + 0.1)  # not shown in time -> sent again
    assert s.sent[-1] is not first and s.sent[-1].command == MAV_CMD_DO_SET_MODE
    s.mode("OFFBOARD")
    s.step()
    assert s.m.phase is Phase.ARM


def test_arm_temporarily_rejected_is_retried_and_failure_names_result() -> None:
    s = Sim(PX4.mav_autopilot)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1)
    s.step()
    s.stream(1.2)
    s.answer(s.sent[-1], 0)
    s.mode("OFFBOARD")
    for _ in range(200):
        for c in s.step(0.2):
            if c.command == MAV_CMD_COMPONENT_ARM_DISARM:
                s.answer(c, 1)  # TEMPORARILY_REJECTED
        if s.m.phase is Phase.FAILED:
            break
    arms = [c for c in s.sent if c.command == MAV_CMD_COMPONENT_ARM_DISARM]
    assert len(arms) == Timing().max_attempts
    assert "TEMPORARILY_REJECTED" in (s.m.failure or "")


def test_no_ack_is_retried() -> None:
    s = Sim(PX4.mav_autopilot)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1)
    s.step()
    s.stream(1.2)
    s.answer(s.sent[-1], None)  # the sender gave up waiting for COMMAND_ACK
    s.step()
    s.step(Timing().retry_delay_s + 0.1)
    modes = [c for c in s.sent if c.command == MAV_CMD_DO_SET_MODE]
    assert len(modes) == 2


def test_ardupilot_waits_for_ekf_then_guided_arm_takeoff() -> None:
    s = Sim(AP.mav_autopilot)
    s.run_streams()
    assert 193 in [c.params[0] for c in s.sent]  # EKF_STATUS_REPORT asked for
    # Its SRx groups' streams that nothing reads are off; what is read is never turned off.
    off = {c.params[0] for c in s.sent if c.params[1] == -1}
    assert off == {32, *(msgid for _, msgid in AP.unused_streams)}
    assert off.isdisjoint({0, 2, 33, 77, 193, 253})  # HEARTBEAT ... STATUSTEXT
    s.obs = replace(s.obs, position_at_s=s.t + 0.1, rel_alt_m=0.0, ekf_flags=0)
    s.step()
    assert s.m.phase is Phase.WAIT_EKF
    assert s.m.setpoint_kind() is SetpointKind.NONE
    # Absolute position but still in constant-position mode: not yet.
    s.obs = replace(s.obs, ekf_flags=EKF_POS_HORIZ_ABS | EKF_CONST_POS_MODE)
    assert s.step() == []
    assert s.m.phase is Phase.WAIT_EKF
    s.obs = replace(s.obs, ekf_flags=EKF_POS_HORIZ_ABS)
    (guided,) = s.step()
    assert guided.command == MAV_CMD_DO_SET_MODE and guided.params[:2] == (1.0, 4.0)
    s.answer(guided, 0)
    s.mode("GUIDED")
    (arm,) = s.step()
    assert arm.command == MAV_CMD_COMPONENT_ARM_DISARM
    s.answer(arm, 0)
    s.arm()
    (takeoff,) = s.step()
    assert takeoff.command == MAV_CMD_NAV_TAKEOFF and takeoff.params[6] == 20.0
    s.answer(takeoff, 0)
    s.step()
    assert s.m.phase is Phase.CLIMB and s.m.setpoint_kind() is SetpointKind.NONE
    s.obs = replace(s.obs, rel_alt_m=19.2)
    s.step()
    assert s.m.phase is Phase.CONTROL


def test_ardupilot_takeoff_failed_is_retried() -> None:
    s = Sim(AP.mav_autopilot)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1, rel_alt_m=0.0, ekf_flags=EKF_POS_HORIZ_ABS)
    (guided,) = s.step()
    s.answer(guided, 0)
    s.mode("GUIDED")
    (arm,) = s.step()
    s.answer(arm, 0)
    s.arm()
    (takeoff,) = s.step()
    s.answer(takeoff, 4)  # FAILED
    s.step()
    s.step(Timing().retry_delay_s + 0.1)
    assert [c.command for c in s.sent].count(MAV_CMD_NAV_TAKEOFF) == 2
    assert s.m.phase is Phase.TAKEOFF


def test_airborne_restart_skips_takeoff() -> None:
    s = Sim(AP.mav_autopilot)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1, rel_alt_m=15.0, ekf_flags=EKF_POS_HORIZ_ABS)
    s.mode("LOITER", armed=True)
    (guided,) = s.step()
    s.answer(guided, 0)
    s.mode("GUIDED", armed=True)
    s.step()
    assert s.m.phase is Phase.CLIMB
    assert MAV_CMD_COMPONENT_ARM_DISARM not in [c.command for c in s.sent]
    assert MAV_CMD_NAV_TAKEOFF not in [c.command for c in s.sent]


def test_ekf_never_ready_fails() -> None:
    s = Sim(AP.mav_autopilot)
    s.m.timing = Timing(ekf_wait_s=10)
    s.run_streams()
    s.obs = replace(s.obs, position_at_s=s.t + 0.1, ekf_flags=0)
    for _ in range(120):
        s.step()
    assert s.m.phase is Phase.FAILED and "EKF_STATUS_REPORT" in (s.m.failure or "")


def test_mode_change_waits_for_the_signed_link() -> None:
    """With a key the bridge changes the mode only once the autopilot signs (ArduPilot
    after SETUP_SIGNING); not signing within signing_wait_s fails the start-up."""
    for secured_at_s in (2.0, None):
        s = Sim(AP.mav_autopilot)
        s.run_streams()
        s.obs = replace(s.obs, position_at_s=s.t + 0.1, rel_alt_m=0.0,
                        ekf_flags=EKF_POS_HORIZ_ABS, link_secured=False)  # fmt: skip
        t0 = s.t
        while s.m.phase is not Phase.FAILED and s.t < t0 + 40:
            if secured_at_s is not None and s.t >= t0 + secured_at_s:
                s.obs = replace(s.obs, link_secured=True)
            out = s.step()
            if out:
                assert out[0].command == MAV_CMD_DO_SET_MODE and s.obs.link_secured
                break
        if secured_at_s is None:
            assert s.m.phase is Phase.FAILED and "did not start signing" in (s.m.failure or "")
        else:
            assert s.m.phase is Phase.SET_MODE and s.t >= t0 + secured_at_s
