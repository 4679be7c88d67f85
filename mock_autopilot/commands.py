"""COMMAND_LONG / COMMAND_INT and SET_MODE: arming, mode changes and take-off, with the
refusals each personality gives (docs/mock_autopilot.md has the table).

A mixin of :class:`mock_autopilot.vehicle.Vehicle`: the handlers decide and answer (exactly
one COMMAND_ACK per command, in the same call); the state changes themselves are the
vehicle's primitives (``_arm``, ``_disarm``, ``_set_mode``, ``_set_hold_here``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, cast

from bridge.mavlink.codec import mavlink2
from mock_autopilot import telemetry
from mock_autopilot.mavconst import (
    ACCEPTED,
    CMD_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_GET_MESSAGE_INTERVAL,
    CMD_NAV_LAND,
    CMD_NAV_RTL,
    CMD_NAV_TAKEOFF,
    CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    CMD_REQUEST_MESSAGE,
    CMD_SET_MESSAGE_INTERVAL,
    DENIED,
    FAILED,
    FORCE_MAGIC,
    SEV_CRITICAL,
    SEV_WARNING,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    LandedState,
)

if TYPE_CHECKING:
    from mock_autopilot import physics
    from mock_autopilot.params import ParamStore
    from mock_autopilot.personality import Personality
    from mock_autopilot.vehicle import Setpoint, Vehicle, VehicleConfig, _Counters

Msg = Any  # a pymavlink MAVLink_message


class CommandHandlers:
    """Command handling (see the module docstring)."""

    if TYPE_CHECKING:  # provided by Vehicle and GcsProtocol
        cfg: VehicleConfig
        p: Personality
        params: ParamStore
        state: physics.VehicleState
        mode: str
        armed: bool
        landed: LandedState
        setpoint: Setpoint | None
        counters: _Counters
        _outbox: list[Msg]
        _took_off: bool
        _takeoff_down_m: float

        ap: Any  # AutopilotSpec of the personality

        def _for_us(self, target_system: int, target_component: int | None = None) -> bool: ...
        def _say(self, severity: int, text: str) -> None: ...
        def _arm(self, now_s: float) -> None: ...
        def _disarm(self, reason: str) -> None: ...
        def _set_mode(self, mode: str, reason: str) -> None: ...
        def _set_hold_here(self) -> None: ...
        def ekf_ready(self, now_s: float) -> bool: ...
        def stream_flowing(self, now_s: float) -> bool: ...
        def _cmd_set_message_interval(self, p: tuple[float, ...], now_s: float) -> int: ...
        def _cmd_get_message_interval(self, p: tuple[float, ...]) -> int: ...
        def _cmd_request_message(self, p: tuple[float, ...], now_s: float) -> int: ...

    def _on_command_long(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6)
        self._command_ack(msg, msg.command, (*params, msg.param7), now_s)

    def _on_command_int(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        self._command_ack(msg, msg.command, (*params, msg.x * 1e-7, msg.y * 1e-7, msg.z), now_s)

    def _command_ack(self, msg: Msg, command: int, p: tuple[float, ...], now_s: float) -> None:
        self.counters.commands += 1
        try:
            result = self._run_command(command, p, now_s)
        except (ValueError, OverflowError):
            result = DENIED
        self._outbox.append(
            mavlink2.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _run_command(self, command: int, p: tuple[float, ...], now_s: float) -> int:
        if command == CMD_ARM_DISARM:
            return self._cmd_arm(p, now_s)
        if command == CMD_DO_SET_MODE:
            return self._cmd_set_mode(p, now_s)
        if command == CMD_NAV_TAKEOFF:
            return self._cmd_takeoff(p, now_s)
        if command == CMD_NAV_LAND:
            return self._request_mode(self.ap.land_mode, now_s)
        if command == CMD_NAV_RTL:
            return self._request_mode(self.ap.rtl_mode, now_s)
        if command == CMD_SET_MESSAGE_INTERVAL:
            return self._cmd_set_message_interval(p, now_s)
        if command == CMD_GET_MESSAGE_INTERVAL:
            return self._cmd_get_message_interval(p)
        if command == CMD_REQUEST_MESSAGE:
            return self._cmd_request_message(p, now_s)
        if command == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._outbox.append(telemetry.autopilot_version(cast("Vehicle", self)))
            return ACCEPTED
        self._say(SEV_WARNING, f"Command {command} unsupported")
        return UNSUPPORTED

    def _cmd_arm(self, p: tuple[float, ...], now_s: float) -> int:
        force = int(p[1]) == FORCE_MAGIC if math.isfinite(p[1]) else False
        if not math.isfinite(p[0]):
            return DENIED
        refused = DENIED if self.p.name == "px4" else FAILED
        if p[0] >= 0.5:
            if self.armed:
                return ACCEPTED
            if not force and self.p.name == "px4":
                if not self.ekf_ready(now_s):
                    self._say(SEV_CRITICAL, "Arming denied: estimator not ready")
                    return refused
                if self.mode == "OFFBOARD" and not self.stream_flowing(now_s):
                    self._say(SEV_CRITICAL, "Arming denied: offboard setpoints not streaming")
                    return TEMPORARILY_REJECTED
            self._arm(now_s)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.landed != LandedState.ON_GROUND and not force:
            self._say(SEV_CRITICAL, "Disarming denied: not landed")
            return refused
        self._disarm("command")
        return ACCEPTED

    def _cmd_set_mode(self, p: tuple[float, ...], now_s: float) -> int:
        mode = self.ap.mode_from_set_mode(p[0], p[1], p[2])
        if mode is None:
            self._say(SEV_WARNING, "Mode change rejected: unknown mode")
            return DENIED
        return self._request_mode(mode, now_s)

    def _request_mode(self, mode: str, now_s: float) -> int:
        if self.p.name == "px4":
            return self._px4_request_mode(mode, now_s)
        return self._ardupilot_request_mode(mode, now_s)

    def _px4_request_mode(self, mode: str, now_s: float) -> int:
        if mode == "OFFBOARD":
            in_flight = self.armed and self.landed != LandedState.ON_GROUND
            if in_flight and not self.stream_flowing(now_s):
                # Seen on PX4 v1.16: ACK says ACCEPTED, the mode does not change.
                self._say(SEV_WARNING, "Offboard not available: no setpoints")
                return ACCEPTED
            self._set_mode(mode, "command")
            return ACCEPTED
        if mode == "AUTO.TAKEOFF":
            return self._cmd_takeoff((math.nan,) * 7, now_s)
        if mode in (self.ap.land_mode, self.ap.rtl_mode) and self.landed == LandedState.ON_GROUND:
            self._set_mode(mode, "command")
            return ACCEPTED
        self._set_mode(mode, "command")
        return ACCEPTED

    def _ardupilot_request_mode(self, mode: str, now_s: float) -> int:
        needs_position = mode in ("GUIDED", "LOITER", "RTL", "AUTO", "POSHOLD", "BRAKE", "CIRCLE")
        if needs_position and not self.ekf_ready(now_s):
            self._say(SEV_WARNING, f"Mode change to {mode} failed: requires position")
            return FAILED
        if mode == "RTL" and (not self.armed or self.landed == LandedState.ON_GROUND):
            return FAILED
        self._set_mode(mode, "command")
        return ACCEPTED

    def _cmd_takeoff(self, p: tuple[float, ...], now_s: float) -> int:
        if self.p.name == "px4":
            if not self.armed:
                self._say(SEV_CRITICAL, "Takeoff denied: disarmed")
                return TEMPORARILY_REJECTED
            alt_m = self.params["MIS_TAKEOFF_ALT"]
            if math.isfinite(p[6]) and p[6] > self.cfg.home_alt_m:
                alt_m = p[6] - self.cfg.home_alt_m  # PX4 takes AMSL in param7
            if self.landed != LandedState.ON_GROUND:
                return ACCEPTED
            self._set_mode("AUTO.TAKEOFF", "command")
            self._start_takeoff(alt_m)
            return ACCEPTED
        # ArduPilot Copter
        alt_m = p[6]
        if not self.armed or self.mode != "GUIDED" or not self.ekf_ready(now_s):
            self._say(SEV_WARNING, "Takeoff failed: need GUIDED, armed and EKF ready")
            return FAILED
        if not math.isfinite(alt_m) or alt_m <= 0.0:
            return FAILED
        if self.landed != LandedState.ON_GROUND:
            return FAILED
        self._start_takeoff(alt_m)
        return ACCEPTED

    def _start_takeoff(self, alt_m: float) -> None:
        self._set_hold_here()
        self._takeoff_down_m = -alt_m
        self.landed = LandedState.TAKEOFF
        self.setpoint = None
        self.state.on_ground = False
        self._took_off = True

    def _on_set_mode_msg(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system):
            return
        mode = self.ap.mode_name(msg.custom_mode, msg.base_mode)
        if mode is not None:
            self._request_mode(mode, now_s)
