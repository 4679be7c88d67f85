"""The flight state machine: the vehicle's transitions and its control law.

:class:`Flight` holds the :class:`~mock_autopilot.state.Status`, the airframe
(``physics.VehicleState``), the parameters and what the timers remember (when it armed,
touched down, ...). Its transitions (``set_mode``, ``arm``, ``disarm``,
``start_takeoff``, ...) are what the command handlers (:mod:`mock_autopilot.commands`)
and the failsafes (:mod:`mock_autopilot.failsafes`) call; ``command`` is what the
per-tick path (:mod:`mock_autopilot.vehicle`) asks of it before each physics step. It
says what it does through a ``say`` sink and imports none of its callers.
"""

from __future__ import annotations

import math

from bridge.mavlink.autopilots import SetpointKind, uses_yaw_rate
from mock_autopilot import physics
from mock_autopilot.mavconst import SEV_INFO, LandedState
from mock_autopilot.params import ParamStore
from mock_autopilot.state import EPS_S, Hold, Say, Setpoint, Status, VehicleConfig

__all__ = ["FALL_SPEED_M_S", "HOLD_GAIN_1_S", "RTL_ARRIVED_M", "RTL_SPEED_M_S", "Flight"]

#: Position-hold gain (1/s) of the hold/position controllers.
HOLD_GAIN_1_S = 1.0
#: Horizontal RTL speed (m/s) and arrival radius (m).
RTL_SPEED_M_S = 5.0
FALL_SPEED_M_S = 10.0
RTL_ARRIVED_M = 0.5


class Flight:
    """One vehicle's flight state and transitions (see the module docstring)."""

    def __init__(
        self,
        cfg: VehicleConfig,
        status: Status,
        body: physics.VehicleState,
        params: ParamStore,
        *,
        say: Say,
    ) -> None:
        self.cfg = cfg
        self.p = cfg.personality
        self.ap = cfg.personality.autopilot
        self.status = status
        self.body = body
        self.params = params
        self.say = say
        #: what the timers remember
        self.armed_s = 0.0
        self.touchdown_s: float | None = None
        self.took_off = False
        self.takeoff_down_m = 0.0
        self.mode_after_disarm: str | None = None
        #: PX4: when its offboard-loss fallback took over (the user's mode is still
        #: OFFBOARD, and is back the moment the setpoints are); None when not in it
        self.offboard_fallback_s: float | None = None
        self.rtl_phase = ""

    # ------------------------------------------------------------------ transitions
    def set_mode(self, mode: str, reason: str) -> None:
        st = self.status
        if reason != "offboard loss":
            self.offboard_fallback_s = None  # a mode chosen (even the one shown) ends it
        if mode == st.mode:
            return
        st.mode = mode
        self.rtl_phase = ""
        takeoff_aborted = st.landed == LandedState.TAKEOFF and mode != self.ap.takeoff_mode
        if takeoff_aborted and self.p.name == "px4":
            st.landed = LandedState.IN_AIR  # a mode change aborts PX4's takeoff
        if mode != self.ap.offboard_mode:
            self.hold_here()
        if mode == self.ap.land_mode and st.landed == LandedState.IN_AIR:
            st.landed = LandedState.LANDING
        self.say(SEV_INFO, f"Mode {mode} ({reason})")

    def hold_here(self) -> None:
        s = self.body
        self.status.hold = Hold(s.north_m, s.east_m, s.down_m)

    def arm(self, now_s: float) -> None:
        self.status.armed = True
        self.armed_s = now_s
        self.took_off = False
        self.touchdown_s = None
        self.mode_after_disarm = None
        self.offboard_fallback_s = None
        self.say(SEV_INFO, "Armed")

    def disarm(self, reason: str) -> None:
        st = self.status
        st.armed = False
        self.offboard_fallback_s = None
        st.landed = LandedState.ON_GROUND if self.body.on_ground else st.landed
        self.say(SEV_INFO, f"Disarmed ({reason})")
        if self.mode_after_disarm is not None:
            st.mode, self.mode_after_disarm = self.mode_after_disarm, None

    def start_takeoff(self, alt_m: float) -> None:
        self.hold_here()
        self.takeoff_down_m = -alt_m
        self.status.landed = LandedState.TAKEOFF
        self.status.setpoint = None
        self.body.on_ground = False
        self.took_off = True

    def touched_down(self, t_s: float) -> None:
        self.status.landed = LandedState.ON_GROUND
        self.touchdown_s = t_s
        self.say(SEV_INFO, "Landing detected")

    def lifted_off(self) -> None:
        self.status.landed = LandedState.IN_AIR
        self.took_off = True

    def stream_flowing(self, now_s: float) -> bool:
        """True while offboard control counts as available.

        As PX4's commander does it (HealthAndArmingChecks/checks/offboardCheck.cpp): the
        newest accepted setpoint is younger than COM_OF_LOSS_T. A client streaming at the
        documented >= 2 Hz therefore always qualifies; one that stopped does not.
        """
        sp = self.status.setpoint
        if sp is None:
            return False
        return now_s - sp.received_s < self.params["COM_OF_LOSS_T"] + EPS_S

    # ------------------------------------------------------------------ control law
    def _limits(self) -> dict[str, float]:
        if self.p.name == "px4":
            return {
                "v_max_xy_m_s": self.params["MPC_XY_VEL_MAX"],
                "v_max_up_m_s": self.params["MPC_Z_VEL_MAX_UP"],
                "v_max_down_m_s": self.params["MPC_Z_VEL_MAX_DN"],
            }
        return {
            "v_max_xy_m_s": self.params["WPNAV_SPEED"] / 100.0,
            "v_max_up_m_s": self.params["WPNAV_SPEED_UP"] / 100.0,
            "v_max_down_m_s": self.params["WPNAV_SPEED_DN"] / 100.0,
        }

    def _takeoff_speed(self) -> float:
        if self.p.name == "px4":
            return self.params["MPC_TKO_SPEED"]
        return self.params["WPNAV_SPEED_UP"] / 100.0

    def land_speed(self) -> float:
        if self.p.name == "px4":
            return self.params["MPC_LAND_SPEED"]
        return self.params["LAND_SPEED"] / 100.0

    def _hold_velocity(self) -> tuple[float, float, float]:
        s, h = self.body, self.status.hold
        return (
            HOLD_GAIN_1_S * (h.north_m - s.north_m),
            HOLD_GAIN_1_S * (h.east_m - s.east_m),
            HOLD_GAIN_1_S * (h.down_m - s.down_m),
        )

    def command(self, dt_s: float, t_s: float) -> physics.Command:
        """What the controller commands for the next physics step of ``dt_s``."""
        lim = self._limits()
        st, s, ap = self.status, self.body, self.ap
        if not st.armed:
            if not s.on_ground:
                # Motors off in the air (forced disarm): it falls; crudely, at 10 m/s.
                return physics.Command(
                    vd_m_s=FALL_SPEED_M_S, **{**lim, "v_max_down_m_s": FALL_SPEED_M_S}
                )
            return physics.Command(**lim)
        if st.landed == LandedState.TAKEOFF:
            remaining = s.down_m - self.takeoff_down_m
            vd = -min(self._takeoff_speed(), max(remaining, 0.0) / dt_s)
            vn, ve, _ = self._hold_velocity()
            return physics.Command(vn, ve, vd, **lim)
        if st.mode == ap.land_mode or st.landed == LandedState.LANDING:
            vn, ve, _ = self._hold_velocity()
            return physics.Command(vn, ve, self.land_speed(), **lim)
        if st.mode == ap.rtl_mode:
            return self._rtl_command(lim)
        if st.mode == ap.offboard_mode and st.setpoint is not None:
            if self.p.name == "ardupilot" and st.landed == LandedState.ON_GROUND:
                return physics.Command(**lim)
            return self._setpoint_command(st.setpoint, lim)
        if st.landed == LandedState.ON_GROUND:
            return physics.Command(**lim)
        vn, ve, vd = self._hold_velocity()
        return physics.Command(vn, ve, vd, **lim)

    def _setpoint_command(self, sp: Setpoint, lim: dict[str, float]) -> physics.Command:
        s = self.body
        vn, ve, vd = sp.vel_ned_m_s
        if sp.kind in (SetpointKind.POSITION, SetpointKind.POSITION_VELOCITY):
            pn, pe, pd = sp.pos_ned_m
            ff = sp.kind == SetpointKind.POSITION_VELOCITY
            vn = (vn if ff else 0.0) + HOLD_GAIN_1_S * (pn - s.north_m)
            ve = (ve if ff else 0.0) + HOLD_GAIN_1_S * (pe - s.east_m)
            vd = (vd if ff else 0.0) + HOLD_GAIN_1_S * (pd - s.down_m)
        yaw_rate = sp.yaw_rate_rad_s if uses_yaw_rate(sp.type_mask) else 0.0
        return physics.Command(vn, ve, vd, yaw_rad=sp.yaw_rad, yaw_rate_rad_s=yaw_rate, **lim)

    def _rtl_altitude_m(self) -> float:
        if self.p.name == "px4":
            return self.params["RTL_RETURN_ALT"]
        return self.params["RTL_ALT"] / 100.0

    def _rtl_command(self, lim: dict[str, float]) -> physics.Command:
        """Climb to the return altitude (if below), fly home, descend and land."""
        s = self.body
        dist = math.hypot(s.north_m, s.east_m)
        if dist <= RTL_ARRIVED_M:
            self.rtl_phase = "land"
        elif self.rtl_phase == "" and -s.down_m < self._rtl_altitude_m() - 0.05:
            self.rtl_phase = "climb"
        elif self.rtl_phase in ("", "climb") and -s.down_m >= self._rtl_altitude_m() - 0.05:
            self.rtl_phase = "return"
        if self.rtl_phase == "land":
            if self.status.landed == LandedState.IN_AIR:
                self.status.landed = LandedState.LANDING
                self.status.hold = Hold(0.0, 0.0, s.down_m)  # descend over home
            return physics.Command(-s.north_m, -s.east_m, self.land_speed(), **lim)
        if self.rtl_phase == "climb":
            vn, ve, _ = self._hold_velocity()
            return physics.Command(vn, ve, -lim["v_max_up_m_s"], **lim)
        speed = min(RTL_SPEED_M_S, lim["v_max_xy_m_s"], dist * HOLD_GAIN_1_S)
        return physics.Command(-s.north_m / dist * speed, -s.east_m / dist * speed, 0.0, **lim)
