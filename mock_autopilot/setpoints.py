"""SET_POSITION_TARGET_LOCAL_NED and _GLOBAL_INT: which setpoints a personality takes,
converted to the local NED frame, and one STATUSTEXT warning per distinct cause for the
rest (re-armed by the next good setpoint).

:class:`SetpointInput` reads the vehicle's :class:`~mock_autopilot.state.Status` and
airframe, and writes one thing: ``status.setpoint``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from bridge.mavlink.autopilots import (
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    SetpointKind,
    classify_type_mask,
    uses_yaw,
    uses_yaw_rate,
)
from mock_autopilot.mavconst import SEV_WARNING, LandedState
from mock_autopilot.personality import Personality
from mock_autopilot.state import Counters, ForUs, Handler, Msg, Say, Setpoint, Status

if TYPE_CHECKING:
    from mock_autopilot.physics import VehicleState

__all__ = ["SetpointInput"]


class SetpointInput:
    """The setpoint handlers of one vehicle (see the module docstring)."""

    def __init__(
        self,
        personality: Personality,
        status: Status,
        body: VehicleState,
        counters: Counters,
        *,
        for_us: ForUs,
        say: Say,
    ) -> None:
        self.p = personality
        self.ap = personality.autopilot
        self.status = status
        self.body = body
        self.counters = counters
        self._for_us = for_us
        self._say = say
        self._warned: set[str] = set()

    def handlers(self) -> dict[str, Handler]:
        """Inbound message type -> handler(msg, now_s)."""
        return {
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global,
        }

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
        if self.p.name == "ardupilot" and (
            not self.status.armed or self.status.landed == LandedState.ON_GROUND
        ):
            # Copter ignores guided velocity/position targets until airborne.
            self.counters.ignored_setpoints += 1
            return
        if self.p.name == "ardupilot" and self.status.mode != "GUIDED":
            self.counters.ignored_setpoints += 1
            return
        if frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
            vel = _rotate_yaw(vel, self.body.yaw_rad)
            if kind != SetpointKind.VELOCITY:
                off = _rotate_yaw(pos, self.body.yaw_rad)
                pos = (
                    self.body.north_m + off[0],
                    self.body.east_m + off[1],
                    self.body.down_m + off[2],
                )
        self.status.setpoint = Setpoint(
            kind=kind,
            frame=frame,
            type_mask=mask,
            pos_ned_m=(float(pos[0]), float(pos[1]), float(pos[2])),
            vel_ned_m_s=(float(vel[0]), float(vel[1]), float(vel[2])),
            yaw_rad=float(msg.yaw) if uses_yaw(mask) else None,
            yaw_rate_rad_s=float(msg.yaw_rate) if uses_yaw_rate(mask) else 0.0,
            received_s=now_s,
        )
        self.counters.setpoints += 1
        self._warned.clear()


def _rotate_yaw(v: tuple[float, float, float], yaw_rad: float) -> tuple[float, float, float]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])
