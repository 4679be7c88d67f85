"""What the bridge knows of its vehicle, from the autopilot's messages (pure: messages and
the daemon's clock in, state out).

The daemon's hot path (:mod:`bridge.daemon`) hands each decoded message of the
autopilot's own system to one method here; the start-up machine, the failsafes and the
setpoint law then read the views (:meth:`AutopilotState.observed`, :attr:`armed`,
:meth:`measured_velocity`). Times are the daemon clock (simulation seconds,
:mod:`bridge.clock`); positions are the mission frame's NED metres.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.drift import PositionRate
from bridge.frames import MissionFrame
from bridge.mavlink.autopilots import Autopilot, is_armed
from bridge.offboard import Observed

MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
NON_VEHICLE_TYPES = {MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER, 26, 27}  # + gimbal, ADSB


def is_vehicle_heartbeat(msg: Any) -> bool:
    """A HEARTBEAT of the flight controller itself (component 1), not of a GCS, a
    companion computer, a gimbal or a transponder on the same system."""
    return (
        msg.get_srcComponent() == 1
        and msg.type not in NON_VEHICLE_TYPES
        and msg.autopilot != MAV_AUTOPILOT_INVALID
    )


def has_fix(msg: Any) -> bool:
    """GLOBAL_POSITION_INT carries a position (0, 0 is what firmwares send before one)."""
    return not (msg.lat == 0 and msg.lon == 0)


def home_alt_m(gpi: Any) -> float:
    """The home altitude (AMSL, m) a GLOBAL_POSITION_INT implies: alt - relative_alt."""
    return float(gpi.alt / 1000.0 - gpi.relative_alt / 1000.0)


class AutopilotState:
    """The newest HEARTBEAT, position and estimator state of one vehicle.

    ``position_rate``: measure the own ground velocity from the reported positions
    (``--drift-source position``); None takes the velocity the autopilot reports."""

    def __init__(self, position_rate: PositionRate | None = None) -> None:
        self.hb_at_s: float | None = None
        #: the last valid message of any type from the autopilot's system (safety.py)
        self.rx_at_s: float | None = None
        self.mav_autopilot: int | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.ekf_flags: int | None = None
        self.gpi: Any = None
        self.gpi_at_s: float | None = None
        self.rel_alt_m: float | None = None
        self.own_ned_m: NDArray[np.float64] | None = None
        self.position_rate = position_rate
        self.position_velocity: tuple[float, NDArray[np.float64]] | None = None

    @property
    def own_ne_m(self) -> NDArray[np.float64] | None:
        return None if self.own_ned_m is None else self.own_ned_m[:2]

    @property
    def armed(self) -> bool:
        return is_armed(self.base_mode)

    def heard(self, now_s: float) -> None:
        """Any valid message from the autopilot's system: the link is alive."""
        self.rx_at_s = now_s

    def heartbeat(self, msg: Any, now_s: float) -> bool:
        """A vehicle HEARTBEAT (:func:`is_vehicle_heartbeat`). True if the mode or the
        armed state changed."""
        self.hb_at_s = now_s
        self.mav_autopilot = int(msg.autopilot)
        old = (self.base_mode, self.custom_mode)
        self.base_mode = int(msg.base_mode)
        self.custom_mode = int(msg.custom_mode)
        return old != (self.base_mode, self.custom_mode)

    def position(self, msg: Any, now_s: float, frame: MissionFrame) -> NDArray[np.float64]:
        """A GLOBAL_POSITION_INT with a fix (:func:`has_fix`): returns the own NED
        position in ``frame``."""
        self.gpi = msg
        self.gpi_at_s = now_s
        self.rel_alt_m = msg.relative_alt / 1000.0
        ned = frame.to_ned_m(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt / 1000.0)
        self.own_ned_m = ned
        if self.position_rate is not None:
            t_fix = msg.time_boot_ms / 1000.0
            v = self.position_rate.update(t_fix, ned[:2])
            if v is not None:
                self.position_velocity = (t_fix, v)
        return ned

    def ekf_status(self, msg: Any) -> None:
        self.ekf_flags = int(msg.flags)

    # -- views ------------------------------------------------------------------------------
    def mode_name(self, autopilot: Autopilot | None) -> str | None:
        """The mode the last HEARTBEAT showed, in ``autopilot``'s names (None: unknown)."""
        return None if autopilot is None else autopilot.mode_name(self.custom_mode, self.base_mode)

    def measured_velocity(self) -> tuple[float, NDArray[np.float64]] | None:
        """(time, own horizontal ground velocity, m/s) for the drift estimate: the
        velocity of the reported positions (on the autopilot's clock), or the autopilot's
        own report (on the daemon clock)."""
        if self.position_rate is not None:
            return self.position_velocity
        gpi = self.gpi
        if gpi is None or self.gpi_at_s is None:
            return None
        return (self.gpi_at_s, np.array([gpi.vx, gpi.vy], dtype=np.float64) / 100.0)

    def observed(self, link_secured: bool) -> Observed:
        """The start-up machine's view (:class:`bridge.offboard.Observed`)."""
        return Observed(
            heartbeat_at_s=self.hb_at_s,
            mav_autopilot=self.mav_autopilot,
            base_mode=self.base_mode,
            custom_mode=self.custom_mode,
            armed=self.armed,
            position_at_s=self.gpi_at_s,
            rel_alt_m=self.rel_alt_m,
            ekf_flags=self.ekf_flags,
            link_secured=link_secured,
        )
