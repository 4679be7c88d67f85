"""COMMAND_LONG / COMMAND_INT and SET_MODE: arming, mode changes and take-off, with the
refusals each personality gives (docs/mock_autopilot.md has the table).

:class:`CommandHandlers` decides and answers (exactly one COMMAND_ACK per command, in the
same call); the state changes themselves are a :class:`Pilot`'s transitions (``arm``,
``disarm``, ``set_mode``, ``start_takeoff``), which
:class:`mock_autopilot.flight.Flight` provides. Commands it does not know go to a
fallback (the ground-station protocol's), then get UNSUPPORTED.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

from bridge.mavlink.autopilots import Autopilot
from bridge.mavlink.codec import mavlink2
from mock_autopilot.mavconst import (
    ACCEPTED,
    CMD_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_LAND,
    CMD_NAV_RTL,
    CMD_NAV_TAKEOFF,
    DENIED,
    FAILED,
    FORCE_MAGIC,
    SEV_CRITICAL,
    SEV_WARNING,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    LandedState,
)
from mock_autopilot.params import ParamStore
from mock_autopilot.personality import Personality
from mock_autopilot.state import Counters, ForUs, Handler, Msg, Say, Send, Status

__all__ = ["CommandHandlers", "Pilot"]

#: A fallback for the commands not handled here: the result, or None (not known either).
OtherCommand = Callable[[int, tuple[float, ...], float], "int | None"]


class Pilot(Protocol):
    """What a command may read and do to the vehicle."""

    @property
    def status(self) -> Status: ...
    @property
    def params(self) -> ParamStore: ...

    def stream_flowing(self, now_s: float) -> bool: ...
    def arm(self, now_s: float) -> None: ...
    def disarm(self, reason: str) -> None: ...
    def set_mode(self, mode: str, reason: str) -> None: ...
    def start_takeoff(self, alt_m: float) -> None: ...


class CommandHandlers:
    """Command handling (see the module docstring)."""

    def __init__(
        self,
        personality: Personality,
        home_alt_m: float,
        pilot: Pilot,
        counters: Counters,
        *,
        other: OtherCommand,
        for_us: ForUs,
        send: Send,
        say: Say,
    ) -> None:
        self.p = personality
        self.ap: Autopilot = personality.autopilot
        self.home_alt_m = home_alt_m
        self.pilot = pilot
        self.status = pilot.status
        self.params = pilot.params
        self.counters = counters
        self._other = other
        self._for_us = for_us
        self._send = send
        self._say = say

    def handlers(self) -> dict[str, Handler]:
        """Inbound message type -> handler(msg, now_s)."""
        return {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode_msg,
        }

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
        self._send(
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
        other = self._other(command, p, now_s)
        if other is not None:
            return other
        self._say(SEV_WARNING, f"Command {command} unsupported")
        return UNSUPPORTED

    def _cmd_arm(self, p: tuple[float, ...], now_s: float) -> int:
        force = int(p[1]) == FORCE_MAGIC if math.isfinite(p[1]) else False
        if not math.isfinite(p[0]):
            return DENIED
        refused = DENIED if self.p.name == "px4" else FAILED
        if p[0] >= 0.5:
            if self.status.armed:
                return ACCEPTED
            if not force and self.p.name == "px4":
                if not self.status.ekf_ready(now_s):
                    self._say(SEV_CRITICAL, "Arming denied: estimator not ready")
                    return refused
                if self.status.mode == "OFFBOARD" and not self.pilot.stream_flowing(now_s):
                    self._say(SEV_CRITICAL, "Arming denied: offboard setpoints not streaming")
                    return TEMPORARILY_REJECTED
            self.pilot.arm(now_s)
            return ACCEPTED
        if not self.status.armed:
            return ACCEPTED
        if self.status.landed != LandedState.ON_GROUND and not force:
            self._say(SEV_CRITICAL, "Disarming denied: not landed")
            return refused
        self.pilot.disarm("command")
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
            in_flight = self.status.armed and self.status.landed != LandedState.ON_GROUND
            if in_flight and not self.pilot.stream_flowing(now_s):
                # Seen on PX4 v1.16: ACK says ACCEPTED, the mode does not change.
                self._say(SEV_WARNING, "Offboard not available: no setpoints")
                return ACCEPTED
            self.pilot.set_mode(mode, "command")
            return ACCEPTED
        if mode == "AUTO.TAKEOFF":
            return self._cmd_takeoff((math.nan,) * 7, now_s)
        if (
            mode in (self.ap.land_mode, self.ap.rtl_mode)
            and self.status.landed == LandedState.ON_GROUND
        ):
            self.pilot.set_mode(mode, "command")
            return ACCEPTED
        self.pilot.set_mode(mode, "command")
        return ACCEPTED

    def _ardupilot_request_mode(self, mode: str, now_s: float) -> int:
        needs_position = mode in ("GUIDED", "LOITER", "RTL", "AUTO", "POSHOLD", "BRAKE", "CIRCLE")
        if needs_position and not self.status.ekf_ready(now_s):
            self._say(SEV_WARNING, f"Mode change to {mode} failed: requires position")
            return FAILED
        if mode == "RTL" and (not self.status.armed or self.status.landed == LandedState.ON_GROUND):
            return FAILED
        self.pilot.set_mode(mode, "command")
        return ACCEPTED

    def _cmd_takeoff(self, p: tuple[float, ...], now_s: float) -> int:
        if self.p.name == "px4":
            if not self.status.armed:
                self._say(SEV_CRITICAL, "Takeoff denied: disarmed")
                return TEMPORARILY_REJECTED
            alt_m = self.params["MIS_TAKEOFF_ALT"]
            if math.isfinite(p[6]) and p[6] > self.home_alt_m:
                alt_m = p[6] - self.home_alt_m  # PX4 takes AMSL in param7
            if self.status.landed != LandedState.ON_GROUND:
                return ACCEPTED
            self.pilot.set_mode("AUTO.TAKEOFF", "command")
            self.pilot.start_takeoff(alt_m)
            return ACCEPTED
        # ArduPilot Copter
        alt_m = p[6]
        if (
            not self.status.armed
            or self.status.mode != "GUIDED"
            or not self.status.ekf_ready(now_s)
        ):
            self._say(SEV_WARNING, "Takeoff failed: need GUIDED, armed and EKF ready")
            return FAILED
        if not math.isfinite(alt_m) or alt_m <= 0.0:
            return FAILED
        if self.status.landed != LandedState.ON_GROUND:
            return FAILED
        self.pilot.start_takeoff(alt_m)
        return ACCEPTED

    def _on_set_mode_msg(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system):
            return
        mode = self.ap.mode_name(msg.custom_mode, msg.base_mode)
        if mode is not None:
            self._request_mode(mode, now_s)
