"""One simulated vehicle as a pure state machine: ``handle(msg, now_s)`` and ``step(now_s)``.

Both take the simulation time in seconds and return the MAVLink messages (pymavlink
objects, not yet encoded) the vehicle sends in response. Nothing here reads a clock,
touches a socket or sleeps, so tests drive it with a hand-advanced clock.

Behaviour reproduced (see docs/mock_autopilot.md for the full table):

* Modes and DO_SET_MODE per :mod:`bridge.mavlink.autopilots`.
* PX4 offboard: on the ground OFFBOARD is accepted without setpoints but arming is
  refused (TEMPORARILY_REJECTED) until a >= 2 Hz setpoint stream flows; in flight,
  without a stream, DO_SET_MODE OFFBOARD is ACKed ACCEPTED and the mode does not change;
  OFFBOARD is left COM_OF_LOSS_T after the last setpoint for the COM_OBL_RC_ACT action:
  0 (PX4 v1.16's default, "position mode"), with no RC as here, shows POSCTL and descends
  at MPC_LAND_SPEED to a landing and a disarm, after which HEARTBEAT shows the mode the
  user had asked for (OFFBOARD), disarmed: measured on the real PX4 SIH
  (tests/bridge/test_bridge_realsitl.py); 5 holds (AUTO.LOITER); 4 lands (AUTO.LAND).
  NAV_TAKEOFF climbs to MIS_TAKEOFF_ALT then holds.
  Auto-disarm COM_DISARM_PRFLT after arming without takeoff, COM_DISARM_LAND after landing.
* ArduPilot Copter: EKF initialisation for ``ekf_init_s`` after boot (EKF_STATUS_REPORT
  without POS_HORIZ_ABS, CONST_POS_MODE set); position modes (GUIDED, LOITER, RTL)
  refused with FAILED before it; arming accepted, NAV_TAKEOFF refused with FAILED unless
  GUIDED, armed and EKF ready; takeoff to param7 metres; velocity ignored while disarmed
  or landed; velocity zeroed GUID_TIMEOUT after the last one; auto-disarm DISARM_DELAY
  after arming without takeoff.
* Every COMMAND_LONG/COMMAND_INT addressed to us gets exactly one COMMAND_ACK, in the
  same call (so within any latency bound the shell keeps).
* Input that is not for us (other target system/component), setpoints in a frame or
  type_mask the personality does not accept, and non-finite numbers are ignored; the
  setpoint cases produce one STATUSTEXT warning per distinct cause.
* With a simulated target (``VehicleConfig.ranges``), a range sensor
  (:mod:`mock_autopilot.rangesensor`) measured at its own instants of simulated time,
  inside the physics steps, sent as DISTANCE_SENSOR with the telemetry.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from bridge.mavlink.autopilots import (
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    SetpointKind,
    classify_type_mask,
    uses_yaw,
    uses_yaw_rate,
)
from bridge.mavlink.codec import mavlink2
from mock_autopilot import physics, telemetry
from mock_autopilot.commands import CommandHandlers
from mock_autopilot.dynamics import PRESETS, Dynamics
from mock_autopilot.gcs_protocol import GcsProtocol
from mock_autopilot.geodesy import NedToGeodetic
from mock_autopilot.mavconst import SEV_CRITICAL, SEV_INFO, SEV_WARNING, LandedState
from mock_autopilot.params import ParamStore
from mock_autopilot.personality import Personality
from mock_autopilot.rangesensor import RangeSensor, RangeSensorConfig
from mock_autopilot.streams import StreamScheduler

__all__ = ["LandedState", "Setpoint", "Vehicle", "VehicleConfig"]

log = logging.getLogger(__name__)

Msg = Any  # a pymavlink MAVLink_message


#: Integration grid (simulated s): physics is advanced in steps ending on multiples of
#: this, whatever the wall-clock tick pattern, so --speed does not change the result.
GRID_S = 0.01
#: Tolerance of timer comparisons, so float noise in the clock cannot move a timeout by
#: a grid step.
EPS_S = 1e-6
#: PX4's COM_OBL_RC_ACT for each ``--failsafe``: 0 position mode (the firmware's
#: default), 4 land, 5 hold.
FAILSAFE_ACTIONS = {"position": 0, "land": 4, "hold": 5}
#: Position-hold gain (1/s) of the hold/position controllers.
HOLD_GAIN_1_S = 1.0
#: Horizontal RTL speed (m/s) and arrival radius (m).
RTL_SPEED_M_S = 5.0
FALL_SPEED_M_S = 10.0
RTL_ARRIVED_M = 0.5


@dataclass(frozen=True)
class VehicleConfig:
    """Everything one simulated vehicle needs; built and validated at the CLI edge."""

    personality: Personality
    sysid: int = 1
    compid: int = 1
    instance: int = 0
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    #: The vehicle model (``--dynamics``); ``tau_s`` and ``pos_noise_m``, when given,
    #: replace the model's own values (``model`` is the result).
    dynamics: Dynamics = PRESETS["integrator"]
    tau_s: float | None = None
    wind_ne_m_s: tuple[float, float] = (0.0, 0.0)
    pos_noise_m: float | None = None
    ekf_init_s: float | None = None
    failsafe: str = "position"
    telemetry_hz: float | None = None
    seed: int = 0
    unix_start_us: int = 0
    param_overrides: tuple[tuple[str, float], ...] = ()
    #: The simulated target's range sensor; None: no target, no sensor.
    ranges: RangeSensorConfig | None = None

    @cached_property
    def model(self) -> Dynamics:
        return self.dynamics.with_overrides(tau_s=self.tau_s, pos_noise_m=self.pos_noise_m)


@dataclass
class Setpoint:
    """The active SET_POSITION_TARGET_LOCAL_NED, converted to the local NED frame."""

    kind: SetpointKind
    frame: int
    type_mask: int
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    yaw_rad: float | None
    yaw_rate_rad_s: float
    received_s: float


@dataclass
class _Hold:
    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0


@dataclass
class _Counters:
    """For tests and the log: what the vehicle ignored and why."""

    ignored_not_for_us: int = 0
    ignored_setpoints: int = 0
    commands: int = 0
    setpoints: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)


class Vehicle(CommandHandlers, GcsProtocol):
    """A simulated multirotor with one autopilot personality. See the module docstring.

    Command handling (:mod:`mock_autopilot.commands`) and the ground-station protocol
    (:mod:`mock_autopilot.gcs_protocol`) are mixins; this class holds the state and flies.
    """

    def __init__(self, cfg: VehicleConfig, now_s: float = 0.0) -> None:
        self.cfg = cfg
        self.p = cfg.personality
        self.ap = cfg.personality.autopilot
        overrides = dict(cfg.param_overrides)
        overrides.setdefault(self.ap.sysid_param, cfg.sysid)
        if self.p.name == "px4":
            overrides.setdefault("COM_OBL_RC_ACT", FAILSAFE_ACTIONS[cfg.failsafe])
        self.params = ParamStore(self.p.params, overrides)
        self.boot_s = now_s
        self.t_s = now_s
        self.state = physics.VehicleState()
        self.mode = self.p.boot_mode
        self.armed = False
        self.landed = LandedState.ON_GROUND
        self.setpoint: Setpoint | None = None
        self.hold = _Hold()
        self.counters = _Counters()
        self._armed_s = 0.0
        self._touchdown_s: float | None = None
        self._took_off = False
        self._takeoff_down_m = 0.0
        self._mode_after_disarm: str | None = None
        self._rtl_phase = ""
        self._warned: set[str] = set()
        self._guided_zeroed = False
        self._geo = NedToGeodetic(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)
        self.ekf_init_s = (
            cfg.ekf_init_s if cfg.ekf_init_s is not None else self.p.ekf_init_default_s
        )
        rates = dict(self.p.rates_hz)
        if cfg.telemetry_hz is not None:
            for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                rates[name] = cfg.telemetry_hz
        self.streams = StreamScheduler(rates, now_s)
        self.ranges = (
            RangeSensor(cfg.ranges, cfg.instance, now_s) if cfg.ranges is not None else None
        )
        self._outbox: list[Msg] = []
        #: a SETUP_SIGNING accepted and not yet applied by the shell: (key, timestamp)
        self.signing_setup: tuple[bytes, int] | None = None
        self._handlers = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "SET_MODE": self._on_set_mode_msg,
            "PING": self._on_ping,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_COUNT": self._on_mission_upload,
        }
        if self.p.name == "ardupilot":  # PX4 v1.16 has no signing: it ignores the message
            self._handlers["SETUP_SIGNING"] = self._on_setup_signing

    # ------------------------------------------------------------------ public API
    def handle(self, msg: Msg, now_s: float) -> list[Msg]:
        """Process one decoded inbound message at simulated time ``now_s``."""
        self._advance(now_s)
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, now_s)
        return self._flush()

    def step(self, now_s: float) -> list[Msg]:
        """Advance to ``now_s``: physics, timers, failsafes; return due telemetry."""
        self._advance(now_s)
        noise: tuple[float, float, float] | None = None
        for name in self.streams.due(now_s):
            if name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT") and noise is None:
                noise = telemetry.position_noise(self.cfg, self.time_boot_ms)
            built = telemetry.build(self, name, now_s, noise)
            if built is not None:
                self._outbox.append(built)
        return self._flush()

    def next_deadline(self) -> float:
        """Simulated time of the next due stream or range (the shell sleeps until then)."""
        deadline = self.streams.next_deadline()
        if self.ranges is not None:
            deadline = min(deadline, self.ranges.next_s)
        return deadline

    @property
    def time_boot_ms(self) -> int:
        return round((self.t_s - self.boot_s) * 1000.0) & 0xFFFFFFFF

    def ekf_ready(self, now_s: float) -> bool:
        return now_s - self.boot_s >= self.ekf_init_s - EPS_S

    def stream_flowing(self, now_s: float) -> bool:
        """True while offboard control counts as available.

        As PX4's commander does it (HealthAndArmingChecks/checks/offboardCheck.cpp): the
        newest accepted setpoint is younger than COM_OF_LOSS_T. A client streaming at the
        documented >= 2 Hz therefore always qualifies; one that stopped does not.
        """
        sp = self.setpoint
        if sp is None:
            return False
        return now_s - sp.received_s < self.params["COM_OF_LOSS_T"] + EPS_S

    # ------------------------------------------------------------------ time advance
    def _advance(self, now_s: float) -> None:
        while self.t_s < now_s - 1e-12:
            grid_next = (math.floor(self.t_s / GRID_S + 1e-9) + 1) * GRID_S
            t_next = min(grid_next, now_s)
            t0_s, s = self.t_s, self.state
            ned0_m = (s.north_m, s.east_m, s.down_m)
            self._integrate(t_next - self.t_s, t_next)
            self.t_s = t_next
            if self.ranges is not None:
                self._measure_ranges(self.ranges, t0_s, ned0_m)
            self._timers(self.t_s)

    def _measure_ranges(
        self, sensor: RangeSensor, t0_s: float, ned0_m: tuple[float, float, float]
    ) -> None:
        # Here rather than in step(): a range falls due inside a physics step whether the
        # step was driven by a tick or by an inbound message, and is measured where the
        # vehicle was at that instant, not where it is when the shell next wakes.
        s = self.state
        ned1_m = (s.north_m, s.east_m, s.down_m)
        for sample in sensor.sample(t0_s, ned0_m, self.t_s, ned1_m):
            self._outbox.append(telemetry.range_message(self, sample))

    def _integrate(self, dt_s: float, t_end_s: float) -> None:
        cmd = self._command(dt_s, t_end_s)
        was_on_ground = self.state.on_ground
        physics.advance(
            self.state,
            cmd,
            dt_s,
            model=self.cfg.model,
            wind_ne_m_s=self.cfg.wind_ne_m_s if not was_on_ground else (0.0, 0.0),
        )
        if self.state.on_ground and not was_on_ground:
            self.landed = LandedState.ON_GROUND
            self._touchdown_s = t_end_s
            self._say(SEV_INFO, "Landing detected")
        elif not self.state.on_ground and self.landed == LandedState.ON_GROUND:
            self.landed = LandedState.IN_AIR
            self._took_off = True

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

    def _land_speed(self) -> float:
        if self.p.name == "px4":
            return self.params["MPC_LAND_SPEED"]
        return self.params["LAND_SPEED"] / 100.0

    def _hold_velocity(self) -> tuple[float, float, float]:
        s, h = self.state, self.hold
        return (
            HOLD_GAIN_1_S * (h.north_m - s.north_m),
            HOLD_GAIN_1_S * (h.east_m - s.east_m),
            HOLD_GAIN_1_S * (h.down_m - s.down_m),
        )

    def _command(self, dt_s: float, t_s: float) -> physics.Command:
        lim = self._limits()
        if not self.armed:
            if not self.state.on_ground:
                # Motors off in the air (forced disarm): it falls; crudely, at 10 m/s.
                return physics.Command(
                    vd_m_s=FALL_SPEED_M_S, **{**lim, "v_max_down_m_s": FALL_SPEED_M_S}
                )
            return physics.Command(**lim)
        s = self.state
        if self.landed == LandedState.TAKEOFF:
            remaining = s.down_m - self._takeoff_down_m
            vd = -min(self._takeoff_speed(), max(remaining, 0.0) / dt_s)
            vn, ve, _ = self._hold_velocity()
            return physics.Command(vn, ve, vd, **lim)
        if self.mode == self.ap.land_mode or self.landed == LandedState.LANDING:
            vn, ve, _ = self._hold_velocity()
            return physics.Command(vn, ve, self._land_speed(), **lim)
        if self.mode == self.ap.rtl_mode:
            return self._rtl_command(lim)
        if self.mode == self.ap.offboard_mode and self.setpoint is not None:
            if self.p.name == "ardupilot" and self.landed == LandedState.ON_GROUND:
                return physics.Command(**lim)
            return self._setpoint_command(self.setpoint, lim)
        if self.landed == LandedState.ON_GROUND:
            return physics.Command(**lim)
        vn, ve, vd = self._hold_velocity()
        return physics.Command(vn, ve, vd, **lim)

    def _setpoint_command(self, sp: Setpoint, lim: dict[str, float]) -> physics.Command:
        s = self.state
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
        s = self.state
        dist = math.hypot(s.north_m, s.east_m)
        if dist <= RTL_ARRIVED_M:
            self._rtl_phase = "land"
        elif self._rtl_phase == "" and -s.down_m < self._rtl_altitude_m() - 0.05:
            self._rtl_phase = "climb"
        elif self._rtl_phase in ("", "climb") and -s.down_m >= self._rtl_altitude_m() - 0.05:
            self._rtl_phase = "return"
        if self._rtl_phase == "land":
            if self.landed == LandedState.IN_AIR:
                self.landed = LandedState.LANDING
                self.hold = _Hold(0.0, 0.0, s.down_m)  # descend over home
            return physics.Command(-s.north_m, -s.east_m, self._land_speed(), **lim)
        if self._rtl_phase == "climb":
            vn, ve, _ = self._hold_velocity()
            return physics.Command(vn, ve, -lim["v_max_up_m_s"], **lim)
        speed = min(RTL_SPEED_M_S, lim["v_max_xy_m_s"], dist * HOLD_GAIN_1_S)
        return physics.Command(-s.north_m / dist * speed, -s.east_m / dist * speed, 0.0, **lim)

    # ------------------------------------------------------------------ timers
    def _timers(self, now_s: float) -> None:
        s = self.state
        if self.landed == LandedState.TAKEOFF and s.down_m <= self._takeoff_down_m + 1e-6:
            self.landed = LandedState.IN_AIR
            self._set_hold_here()
            if self.p.name == "px4" and self.mode == self.ap.takeoff_mode:
                self._set_mode(self.ap.hold_mode, "takeoff complete")
        if self.p.name == "px4":
            self._px4_timers(now_s)
        else:
            self._ardupilot_timers(now_s)

    def _px4_timers(self, now_s: float) -> None:
        if self.mode == "OFFBOARD" and self.armed and self.setpoint is not None:
            age = now_s - self.setpoint.received_s
            if age > self.params["COM_OF_LOSS_T"] + EPS_S:
                self._offboard_lost(now_s)
        elif self.mode == "OFFBOARD" and self.armed and self.setpoint is None:
            self._offboard_lost(now_s)
        if self.armed and self.landed == LandedState.ON_GROUND:
            if (
                not self._took_off
                and now_s - self._armed_s >= self.params["COM_DISARM_PRFLT"] - EPS_S
            ):
                self._disarm("auto preflight disarming")
            elif (
                self._took_off
                and self._touchdown_s is not None
                and now_s - self._touchdown_s >= self.params["COM_DISARM_LAND"] - EPS_S
            ):
                self._disarm("landed")

    def _offboard_lost(self, now_s: float) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        target = {0: "POSCTL", 4: self.ap.land_mode}.get(action, self.ap.hold_mode)
        self._say(SEV_CRITICAL, f"Failsafe: no offboard, activating {target}")
        log.warning("vehicle %d: offboard lost at t=%.3f s, %s", self.cfg.sysid, now_s, target)
        self._set_mode(target, "offboard loss")
        if action == 0 and self.landed == LandedState.IN_AIR:
            # Position mode needs RC, which SITL has not: PX4 descends where it is and,
            # once landed and disarmed, shows the user's mode again (OFFBOARD).
            self._set_hold_here()
            self.landed = LandedState.LANDING
            self._mode_after_disarm = self.ap.offboard_mode

    def _ardupilot_timers(self, now_s: float) -> None:
        sp = self.setpoint
        if (
            sp is not None
            and sp.kind == SetpointKind.VELOCITY
            and not self._guided_zeroed
            and now_s - sp.received_s > self.params["GUID_TIMEOUT"] + EPS_S
        ):
            # Copter stops (velocity zero, hold altitude) but stays in GUIDED.
            sp.vel_ned_m_s = (0.0, 0.0, 0.0)
            sp.yaw_rate_rad_s = 0.0
            self._guided_zeroed = True
        if self.armed and self.landed == LandedState.ON_GROUND:
            delay = self.params["DISARM_DELAY"]
            if not self._took_off and delay > 0 and now_s - self._armed_s >= delay - EPS_S:
                self._disarm("auto disarm")
            elif self._took_off and self._touchdown_s is not None:
                self._disarm("landed")

    # ------------------------------------------------------------------ mode/arming
    def _set_mode(self, mode: str, reason: str) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self._rtl_phase = ""
        takeoff_aborted = self.landed == LandedState.TAKEOFF and mode != self.ap.takeoff_mode
        if takeoff_aborted and self.p.name == "px4":
            self.landed = LandedState.IN_AIR  # a mode change aborts PX4's takeoff
        if mode != self.ap.offboard_mode:
            self._set_hold_here()
        if mode == self.ap.land_mode and self.landed == LandedState.IN_AIR:
            self.landed = LandedState.LANDING
        self._say(SEV_INFO, f"Mode {mode} ({reason})")

    def _set_hold_here(self) -> None:
        s = self.state
        self.hold = _Hold(s.north_m, s.east_m, s.down_m)

    def _arm(self, now_s: float) -> None:
        self.armed = True
        self._armed_s = now_s
        self._took_off = False
        self._touchdown_s = None
        self._mode_after_disarm = None
        self._say(SEV_INFO, "Armed")

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.landed = LandedState.ON_GROUND if self.state.on_ground else self.landed
        self._say(SEV_INFO, f"Disarmed ({reason})")
        if self._mode_after_disarm is not None:
            self.mode, self._mode_after_disarm = self._mode_after_disarm, None

    # ------------------------------------------------------------------ inbound
    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.cfg.sysid) and (
            target_component is None or target_component in (0, self.cfg.compid)
        )
        if not ok:
            self.counters.ignored_not_for_us += 1
        return ok

    # ------------------------------------------------------------------ setpoints
    def _reject_setpoint(self, reason: str) -> None:
        self.counters.ignored_setpoints += 1
        self.counters.by_reason[reason] = self.counters.by_reason.get(reason, 0) + 1
        if reason not in self._warned:
            self._warned.add(reason)
            self._say(SEV_WARNING, f"Setpoint ignored: {reason}")

    def _on_set_position_target_global(self, msg: Msg, now_s: float) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._reject_setpoint("SET_POSITION_TARGET_GLOBAL_INT not supported")

    def _on_set_position_target_local(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        if not self.ap.accepts_frame(frame):
            self._reject_setpoint(f"frame {frame} not accepted")
            return
        kind = classify_type_mask(mask)
        if kind is None:
            self._reject_setpoint(f"type_mask {mask} not supported")
            return
        pos = (msg.x, msg.y, msg.z)
        vel = (msg.vx, msg.vy, msg.vz)
        used: list[float] = []
        if kind != SetpointKind.VELOCITY:
            used += pos
        if kind != SetpointKind.POSITION:
            used += vel
        if uses_yaw(mask):
            used.append(msg.yaw)
        if uses_yaw_rate(mask):
            used.append(msg.yaw_rate)
        if not all(math.isfinite(v) for v in used):
            self._reject_setpoint("non-finite value")
            return
        if self.p.name == "ardupilot" and (not self.armed or self.landed == LandedState.ON_GROUND):
            # Copter ignores guided velocity/position targets until airborne.
            self.counters.ignored_setpoints += 1
            return
        if self.p.name == "ardupilot" and self.mode != "GUIDED":
            self.counters.ignored_setpoints += 1
            return
        if frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
            vel = _rotate_yaw(vel, self.state.yaw_rad)
            if kind != SetpointKind.VELOCITY:
                off = _rotate_yaw(pos, self.state.yaw_rad)
                pos = (
                    self.state.north_m + off[0],
                    self.state.east_m + off[1],
                    self.state.down_m + off[2],
                )
        self.setpoint = Setpoint(
            kind=kind,
            frame=frame,
            type_mask=mask,
            pos_ned_m=(float(pos[0]), float(pos[1]), float(pos[2])),
            vel_ned_m_s=(float(vel[0]), float(vel[1]), float(vel[2])),
            yaw_rad=float(msg.yaw) if uses_yaw(mask) else None,
            yaw_rate_rad_s=float(msg.yaw_rate) if uses_yaw_rate(mask) else 0.0,
            received_s=now_s,
        )
        self._guided_zeroed = False
        self.counters.setpoints += 1
        self._warned.clear()

    def _on_setup_signing(self, msg: Msg, now_s: float) -> None:
        # ArduPilot (GCS_Signing.cpp): refused while armed, with this STATUSTEXT and no
        # other answer; otherwise the key (all zero with timestamp 0: off) takes effect.
        if msg.target_system not in (0, self.cfg.sysid):
            return
        if self.armed:
            self._say(SEV_CRITICAL, "ERROR: Won't setup signing when armed")
            return
        self.signing_setup = (bytes(msg.secret_key), int(msg.initial_timestamp))

    # ------------------------------------------------------------------ outbound
    def _say(self, severity: int, text: str) -> None:
        self._outbox.append(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _flush(self) -> list[Msg]:
        out, self._outbox = self._outbox, []
        return out


def _rotate_yaw(v: tuple[float, float, float], yaw_rad: float) -> tuple[float, float, float]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])
