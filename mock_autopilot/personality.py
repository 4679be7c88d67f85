"""Personalities as data: what distinguishes the simulated PX4 from the simulated ArduPilot.

The wire encodings (mode words, DO_SET_MODE parameters, accepted frames) come from
:mod:`bridge.mavlink.autopilots`, shared with the offboard bridge. This module adds the
simulation side: parameter tables with their firmware defaults, default telemetry rates,
and timing (EKF initialisation, auto-disarm delays, climb and descent speeds).

Behaviour differences that are not plain numbers live in :mod:`mock_autopilot.vehicle`,
keyed on ``Personality.name``.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Final

from bridge.mavlink.autopilots import AUTOPILOTS, Autopilot

__all__ = ["PERSONALITIES", "ParamSpec", "Personality"]

MAV_PARAM_TYPE_INT8: Final = 2
MAV_PARAM_TYPE_INT16: Final = 4
MAV_PARAM_TYPE_INT32: Final = 6
MAV_PARAM_TYPE_REAL32: Final = 9


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: firmware name, default value, MAV_PARAM_TYPE, and unit (doc only)."""

    name: str
    default: float
    param_type: int
    unit: str = ""

    @property
    def is_int(self) -> bool:
        return self.param_type != MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True)
class Personality:
    """Simulation data of one firmware.

    ``rates_hz`` maps a MAVLink message name to its default stream rate in simulated Hz
    (0 = not streamed until asked with SET_MESSAGE_INTERVAL). ``position_rate_key``
    names the rates that ``--telemetry-hz`` overrides.
    """

    name: str
    autopilot: Autopilot
    params: tuple[ParamSpec, ...]
    rates_hz: MappingProxyType[str, float]
    boot_mode: str
    #: PARAM_VALUE encoding of integers: True = bytes of the int32 in the float (PX4),
    #: False = C cast to float (ArduPilot).
    param_bytewise: bool
    ekf_init_default_s: float
    flight_sw_version: int
    vendor_id: int
    product_id: int

    def param(self, name: str) -> ParamSpec:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(f"{self.name}: no parameter {name!r}")


# Firmware version words: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE.
_FW_OFFICIAL: Final = 255
_FW_DEV: Final = 0

_POSITION_STREAMS = ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")

PX4_PARAMS: Final = (
    ParamSpec("COM_OF_LOSS_T", 1.0, MAV_PARAM_TYPE_REAL32, "s"),
    # Offboard-loss action (PX4 1.14+): 0 position, 1 altitude, 2 manual, 3 return,
    # 4 land, 5 hold, 6 terminate, 7 disarm. The mock implements 4 (land) and the rest
    # as hold.
    ParamSpec("COM_OBL_RC_ACT", 5, MAV_PARAM_TYPE_INT32),
    ParamSpec("COM_DISARM_PRFLT", 10.0, MAV_PARAM_TYPE_REAL32, "s"),
    ParamSpec("COM_DISARM_LAND", 2.0, MAV_PARAM_TYPE_REAL32, "s"),
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, MAV_PARAM_TYPE_REAL32, "m"),
    ParamSpec("MPC_XY_VEL_MAX", 12.0, MAV_PARAM_TYPE_REAL32, "m/s"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, MAV_PARAM_TYPE_REAL32, "m/s"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, MAV_PARAM_TYPE_REAL32, "m/s"),
    ParamSpec("MPC_TKO_SPEED", 1.5, MAV_PARAM_TYPE_REAL32, "m/s"),
    ParamSpec("MPC_LAND_SPEED", 0.7, MAV_PARAM_TYPE_REAL32, "m/s"),
    ParamSpec("RTL_RETURN_ALT", 30.0, MAV_PARAM_TYPE_REAL32, "m"),
    ParamSpec("MAV_SYS_ID", 1, MAV_PARAM_TYPE_INT32),
)

ARDUPILOT_PARAMS: Final = (
    ParamSpec("GUID_TIMEOUT", 3.0, MAV_PARAM_TYPE_REAL32, "s"),
    ParamSpec("DISARM_DELAY", 10, MAV_PARAM_TYPE_INT16, "s"),
    ParamSpec("WPNAV_SPEED", 1000.0, MAV_PARAM_TYPE_REAL32, "cm/s"),
    ParamSpec("WPNAV_SPEED_UP", 250.0, MAV_PARAM_TYPE_REAL32, "cm/s"),
    ParamSpec("WPNAV_SPEED_DN", 150.0, MAV_PARAM_TYPE_REAL32, "cm/s"),
    ParamSpec("LAND_SPEED", 50.0, MAV_PARAM_TYPE_INT16, "cm/s"),
    ParamSpec("RTL_ALT", 1500.0, MAV_PARAM_TYPE_INT32, "cm"),
    ParamSpec("MAV_SYSID", 1, MAV_PARAM_TYPE_INT16),
)

_PX4_RATES: Final = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "LOCAL_POSITION_NED": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "ATTITUDE": 10.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "HOME_POSITION": 0.5,
    "SYSTEM_TIME": 1.0,
    "EKF_STATUS_REPORT": 0.0,
}

# Seen on ArduCopter SITL: little is streamed until asked; the bridge must ask.
_ARDUPILOT_RATES: Final = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "LOCAL_POSITION_NED": 2.0,
    "GLOBAL_POSITION_INT": 2.0,
    "ATTITUDE": 2.0,
    "POSITION_TARGET_LOCAL_NED": 0.0,
    "HOME_POSITION": 0.0,
    "SYSTEM_TIME": 1.0,
    "EKF_STATUS_REPORT": 1.0,
}

PX4: Final = Personality(
    name="px4",
    autopilot=AUTOPILOTS["px4"],
    params=PX4_PARAMS,
    rates_hz=MappingProxyType(_PX4_RATES),
    boot_mode="POSCTL",
    param_bytewise=True,
    ekf_init_default_s=1.0,
    flight_sw_version=1 << 24 | 16 << 16 | 0 << 8 | _FW_OFFICIAL,
    vendor_id=0,
    product_id=0,
)

ARDUPILOT: Final = Personality(
    name="ardupilot",
    autopilot=AUTOPILOTS["ardupilot"],
    params=ARDUPILOT_PARAMS,
    rates_hz=MappingProxyType(_ARDUPILOT_RATES),
    boot_mode="STABILIZE",
    param_bytewise=False,
    ekf_init_default_s=5.0,
    flight_sw_version=4 << 24 | 7 << 16 | 0 << 8 | _FW_DEV,
    vendor_id=0,
    product_id=0,
)

PERSONALITIES: Final[MappingProxyType[str, Personality]] = MappingProxyType(
    {"px4": PX4, "ardupilot": ARDUPILOT}
)

POSITION_STREAMS: Final = _POSITION_STREAMS
