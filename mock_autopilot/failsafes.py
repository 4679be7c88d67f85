"""The timers and failsafes, checked after every physics step: take-off complete, PX4's
offboard loss (COM_OF_LOSS_T, COM_OBL_RC_ACT) and auto-disarm, ArduPilot's GUID_TIMEOUT
and DISARM_DELAY.

Functions of a :class:`~mock_autopilot.flight.Flight` and the simulated time; they act
through its transitions.
"""

from __future__ import annotations

import logging

from bridge.mavlink.autopilots import SetpointKind
from mock_autopilot.flight import Flight
from mock_autopilot.mavconst import SEV_CRITICAL, LandedState
from mock_autopilot.state import EPS_S

__all__ = ["FAILSAFE_ACTIONS", "check"]

log = logging.getLogger("mock_autopilot.vehicle")

#: PX4's COM_OBL_RC_ACT for each ``--failsafe``: 0 position mode (the firmware's
#: default), 4 land, 5 hold.
FAILSAFE_ACTIONS = {"position": 0, "land": 4, "hold": 5}


def check(f: Flight, now_s: float) -> None:
    """Run the timers of ``f`` at ``now_s`` (the end of a physics step)."""
    st, s = f.status, f.body
    if st.landed == LandedState.TAKEOFF and s.down_m <= f.takeoff_down_m + 1e-6:
        st.landed = LandedState.IN_AIR
        f.hold_here()
        if f.p.name == "px4" and st.mode == f.ap.takeoff_mode:
            f.set_mode(f.ap.hold_mode, "takeoff complete")
    if f.p.name == "px4":
        _px4(f, now_s)
    else:
        _ardupilot(f, now_s)


def _px4(f: Flight, now_s: float) -> None:
    st = f.status
    fell_back, sp = f.offboard_fallback_s, st.setpoint
    if (
        fell_back is not None
        and st.armed
        and sp is not None
        and sp.received_s > fell_back + EPS_S
        and f.stream_flowing(now_s)
    ):
        _offboard_back(f)
    if st.mode == "OFFBOARD" and st.armed and st.setpoint is not None:
        age = now_s - st.setpoint.received_s
        if age > f.params["COM_OF_LOSS_T"] + EPS_S:
            _offboard_lost(f, now_s)
    elif st.mode == "OFFBOARD" and st.armed and st.setpoint is None:
        _offboard_lost(f, now_s)
    if st.armed and st.landed == LandedState.ON_GROUND:
        if not f.took_off and now_s - f.armed_s >= f.params["COM_DISARM_PRFLT"] - EPS_S:
            f.disarm("auto preflight disarming")
        elif (
            f.took_off
            and f.touchdown_s is not None
            and now_s - f.touchdown_s >= f.params["COM_DISARM_LAND"] - EPS_S
        ):
            f.disarm("landed")


def _offboard_lost(f: Flight, now_s: float) -> None:
    st = f.status
    action = int(f.params["COM_OBL_RC_ACT"])
    target = {0: "POSCTL", 4: f.ap.land_mode}.get(action, f.ap.hold_mode)
    f.say(SEV_CRITICAL, f"Failsafe: no offboard, activating {target}")
    log.warning("vehicle %d: offboard lost at t=%.3f s, %s", f.cfg.sysid, now_s, target)
    f.set_mode(target, "offboard loss")
    f.offboard_fallback_s = now_s
    if action == 0 and st.landed == LandedState.IN_AIR:
        # Position mode needs RC, which SITL has not: PX4 descends where it is and,
        # once landed and disarmed, shows the user's mode again (OFFBOARD).
        f.hold_here()
        st.landed = LandedState.LANDING
        f.mode_after_disarm = f.ap.offboard_mode


def _offboard_back(f: Flight) -> None:
    """PX4 takes offboard loss as a *mode fallback* (commander/failsafe/failsafe.cpp,
    checkModeFallback): the user's mode stays OFFBOARD, and once setpoints flow again the
    fallback clears and the vehicle is in OFFBOARD at once. Seen on PX4 v1.16 SIH: a
    bridge that sent setpoints after a stall took its vehicle back from POSCTL."""
    st = f.status
    f.offboard_fallback_s = None
    f.mode_after_disarm = None
    if st.landed == LandedState.LANDING and not f.body.on_ground:
        st.landed = LandedState.IN_AIR  # the position-mode descent ends
    f.say(SEV_CRITICAL, "Failsafe cleared: offboard signal back")
    log.warning("vehicle %d: offboard signal back, %s", f.cfg.sysid, f.ap.offboard_mode)
    f.set_mode(f.ap.offboard_mode, "offboard signal back")


def _ardupilot(f: Flight, now_s: float) -> None:
    st = f.status
    sp = st.setpoint
    if (
        sp is not None
        and sp.kind == SetpointKind.VELOCITY
        and not sp.timed_out
        and now_s - sp.received_s > f.params["GUID_TIMEOUT"] + EPS_S
    ):
        # Copter stops (velocity zero, hold altitude) but stays in GUIDED.
        sp.vel_ned_m_s = (0.0, 0.0, 0.0)
        sp.yaw_rate_rad_s = 0.0
        sp.timed_out = True
    if st.armed and st.landed == LandedState.ON_GROUND:
        delay = f.params["DISARM_DELAY"]
        if not f.took_off and delay > 0 and now_s - f.armed_s >= delay - EPS_S:
            f.disarm("auto disarm")
        elif f.took_off and f.touchdown_s is not None:
            f.disarm("landed")
