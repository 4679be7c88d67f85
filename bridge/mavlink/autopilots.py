"""Firmware quirks as data: one class per autopilot (PX4, ArduPilot Copter).

Shared by the mock autopilot (which *produces* these encodings) and the offboard bridge
(which *consumes* them), so both agree on one table. Nothing here touches a socket or a
clock.

Mode encoding on the wire
-------------------------
PX4 (``HEARTBEAT.autopilot = MAV_AUTOPILOT_PX4 = 12``)
    ``custom_mode = main_mode << 16 | sub_mode << 24`` with ``base_mode`` bit
    ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` (1) set. ``MAV_CMD_DO_SET_MODE`` (176):
    param1 = 1 (custom-mode flag), param2 = main mode, param3 = sub mode.
    POSCTL = 196608, OFFBOARD = 393216, AUTO.TAKEOFF = 33816576,
    AUTO.LOITER = 50593792, AUTO.LAND = 100925440.
ArduPilot Copter (``autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA = 3``)
    ``custom_mode`` is the plain mode number. ``DO_SET_MODE``: param1 = 1, param2 = mode.
    GUIDED = 4, LOITER = 5, RTL = 6, LAND = 9.

``SET_POSITION_TARGET_LOCAL_NED.type_mask`` (bits set = field ignored):
velocity only :data:`TYPE_MASK_VELOCITY` = 3527, velocity + yaw
:data:`TYPE_MASK_VELOCITY_YAW` = 2503 (what MAVSDK sends), velocity + yaw rate
:data:`TYPE_MASK_VELOCITY_YAW_RATE` = 1479.

Usage::

    ap = autopilot_for_heartbeat(hb.autopilot)        # or AUTOPILOTS["px4"]
    ap.mode_name(hb.custom_mode, hb.base_mode)        # -> "OFFBOARD"
    params = ap.set_mode_params("OFFBOARD")           # -> (1.0, 6.0, 0.0, 0, 0, 0, 0)
    ap.mode_from_set_mode(params[0], params[1], params[2])  # -> "OFFBOARD" (mock side)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from types import MappingProxyType
from typing import Any, Final

__all__ = [
    "AUTOPILOTS",
    "MAV_AUTOPILOT_ARDUPILOTMEGA",
    "MAV_AUTOPILOT_PX4",
    "MAV_FRAME_BODY_NED",
    "MAV_FRAME_BODY_OFFSET_NED",
    "MAV_FRAME_LOCAL_NED",
    "MAV_FRAME_LOCAL_OFFSET_NED",
    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED",
    "MAV_MODE_FLAG_SAFETY_ARMED",
    "TYPE_MASK_POSITION",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_YAW",
    "TYPE_MASK_VELOCITY_YAW_RATE",
    "ArduPilotCopter",
    "Autopilot",
    "Px4",
    "SetpointKind",
    "autopilot_for_heartbeat",
    "classify_type_mask",
    "is_armed",
    "px4_custom_mode",
    "uses_yaw",
    "uses_yaw_rate",
]

# MAVLink enum values used here (common.xml), spelled out so callers need no dialect import.
MAV_AUTOPILOT_ARDUPILOTMEGA: Final = 3
MAV_AUTOPILOT_PX4: Final = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: Final = 1
MAV_MODE_FLAG_GUIDED_ENABLED: Final = 8
MAV_MODE_FLAG_STABILIZE_ENABLED: Final = 16
MAV_MODE_FLAG_AUTO_ENABLED: Final = 4
MAV_MODE_FLAG_SAFETY_ARMED: Final = 128
MAV_CMD_DO_SET_MODE: Final = 176

MAV_FRAME_LOCAL_NED: Final = 1
MAV_FRAME_LOCAL_OFFSET_NED: Final = 7
MAV_FRAME_BODY_NED: Final = 8
MAV_FRAME_BODY_OFFSET_NED: Final = 9

# POSITION_TARGET_TYPEMASK bits (a set bit means "ignore this field").
_X, _Y, _Z = 1, 2, 4
_VX, _VY, _VZ = 8, 16, 32
_AX, _AY, _AZ = 64, 128, 256
_FORCE = 512
_YAW, _YAW_RATE = 1024, 2048
_POS = _X | _Y | _Z
_VEL = _VX | _VY | _VZ
_ACC = _AX | _AY | _AZ

#: Velocity only (position, acceleration, yaw and yaw rate ignored).
TYPE_MASK_VELOCITY: Final = _POS | _ACC | _YAW | _YAW_RATE  # 3527
#: Velocity + yaw angle, yaw rate ignored (MAVSDK ``set_velocity_ned``).
TYPE_MASK_VELOCITY_YAW: Final = _POS | _ACC | _YAW_RATE  # 2503
#: Velocity + yaw rate, yaw angle ignored.
TYPE_MASK_VELOCITY_YAW_RATE: Final = _POS | _ACC | _YAW  # 1479
#: Position only (+ yaw angle).
TYPE_MASK_POSITION: Final = _VEL | _ACC | _YAW_RATE  # 2552


class SetpointKind(Enum):
    """What a SET_POSITION_TARGET_LOCAL_NED type_mask asks for."""

    VELOCITY = "velocity"
    POSITION = "position"
    POSITION_VELOCITY = "position+velocity"


def classify_type_mask(type_mask: int) -> SetpointKind | None:
    """Classify a type_mask; ``None`` for what neither personality here accepts.

    Accepted: all three of position or all three of velocity used (or both); acceleration
    ignored; force bit clear; yaw and yaw rate not both used. Anything else (acceleration
    or force setpoints, partial axes) is ``None``.
    """
    if type_mask < 0 or type_mask > 0xFFFF:
        return None
    if type_mask & _FORCE or (type_mask & _ACC) != _ACC:
        return None
    if not (type_mask & _YAW) and not (type_mask & _YAW_RATE):
        return None
    pos = type_mask & _POS
    vel = type_mask & _VEL
    if pos not in (0, _POS) or vel not in (0, _VEL):
        return None
    if pos == 0 and vel == 0:
        return SetpointKind.POSITION_VELOCITY
    if pos == 0:
        return SetpointKind.POSITION
    if vel == 0:
        return SetpointKind.VELOCITY
    return None


def uses_yaw(type_mask: int) -> bool:
    """True if the yaw angle field is used."""
    return not type_mask & _YAW


def uses_yaw_rate(type_mask: int) -> bool:
    """True if the yaw rate field is used."""
    return not type_mask & _YAW_RATE


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's ``custom_mode`` word: ``main << 16 | sub << 24`` (px4_custom_mode.h)."""
    return (main_mode & 0xFF) << 16 | (sub_mode & 0xFF) << 24


@dataclass(frozen=True)
class Autopilot:
    """One firmware's quirks. Subclasses fill the tables; methods are shared.

    ``modes`` maps a mode name to its ``custom_mode`` word. The role names
    (``offboard_mode`` ...) let generic code say "the offboard mode" without knowing
    the firmware. Parameter names are the firmware's own.
    """

    name: str
    mav_autopilot: int
    modes: MappingProxyType[str, int]
    offboard_mode: str
    hold_mode: str
    land_mode: str
    takeoff_mode: str | None
    rtl_mode: str
    accepted_frames: frozenset[int]
    #: type_mask the bridge sends for a velocity + yaw setpoint.
    velocity_type_mask: int
    #: the mode the firmware itself switches to when setpoints stop, if it is one the
    #: bridge may resume from; None: the firmware changes no mode then
    offboard_loss_mode: str | None
    #: seconds without a setpoint before the firmware reacts (param name, default)
    setpoint_timeout_param: str
    setpoint_timeout_default_s: float
    takeoff_alt_param: str | None
    speed_limit_param: str
    sysid_param: str
    #: streams the firmware sends the onboard link unasked that the bridge never reads:
    #: turned off at start-up (SET_MESSAGE_INTERVAL -1), (name, message id)
    unused_streams: tuple[tuple[str, int], ...] = ()
    _by_word: MappingProxyType[int, str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "_by_word", MappingProxyType({v: k for k, v in self.modes.items()})
        )

    # -- encode -----------------------------------------------------------------------
    def custom_mode(self, mode: str) -> int:
        """The ``custom_mode`` word of ``mode``; ``KeyError`` naming the known modes."""
        try:
            return self.modes[mode]
        except KeyError:
            raise KeyError(
                f"{self.name}: unknown mode {mode!r}; known: {', '.join(self.modes)}"
            ) from None

    def set_mode_params(self, mode: str) -> tuple[float, float, float, float, float, float, float]:
        """param1..param7 of ``MAV_CMD_DO_SET_MODE`` (176) selecting ``mode``."""
        raise NotImplementedError

    def base_mode(self, armed: bool, mode: str | None = None) -> int:
        """HEARTBEAT.base_mode for ``armed`` (custom-mode flag always set)."""
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode is not None and mode in (self.offboard_mode, self.hold_mode, self.land_mode):
            flags |= MAV_MODE_FLAG_GUIDED_ENABLED
        if armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    # -- decode -----------------------------------------------------------------------
    def mode_name(
        self, custom_mode: int, base_mode: int = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    ) -> str | None:
        """Mode name from HEARTBEAT fields; ``None`` if not a known custom mode."""
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return self._by_word.get(self._normalise(custom_mode))

    def mode_from_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        """Mode requested by a DO_SET_MODE's params; ``None`` if unknown or malformed."""
        raise NotImplementedError

    def accepts_frame(self, frame: int) -> bool:
        """True if SET_POSITION_TARGET_LOCAL_NED in ``frame`` is acted upon."""
        return frame in self.accepted_frames

    # -- whole messages (pymavlink objects; ``mav`` is a codec's ``MAVLink`` instance) ----
    def set_mode_command(
        self, mav: Any, mode: str, target_system: int, target_component: int = 1
    ) -> Any:
        """A COMMAND_LONG ``MAV_CMD_DO_SET_MODE`` message selecting ``mode``."""
        p = self.set_mode_params(mode)
        return mav.command_long_encode(target_system, target_component, MAV_CMD_DO_SET_MODE, 0, *p)

    def heartbeat_mode(self, heartbeat: Any) -> str | None:
        """Mode name shown by a decoded HEARTBEAT message (``None`` if unknown)."""
        return self.mode_name(int(heartbeat.custom_mode), int(heartbeat.base_mode))

    def _normalise(self, custom_mode: int) -> int:
        return custom_mode


def is_armed(base_mode: int) -> bool:
    """HEARTBEAT.base_mode bit 128 (MAV_MODE_FLAG_SAFETY_ARMED)."""
    return bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


def _as_int(value: float) -> int | None:
    if not math.isfinite(value) or value != int(value) or not 0 <= value <= 255:
        return None
    return int(value)


# PX4 main modes (px4_custom_mode.h) and AUTO sub modes.
_PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6,
             "STABILIZED": 7}  # fmt: skip
_PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}


def _px4_modes() -> dict[str, int]:
    modes = {name: px4_custom_mode(main) for name, main in _PX4_MAIN.items() if name != "AUTO"}
    for sub_name, sub in _PX4_AUTO_SUB.items():
        modes[f"AUTO.{sub_name}"] = px4_custom_mode(_PX4_MAIN["AUTO"], sub)
    return modes


@dataclass(frozen=True)
class Px4(Autopilot):
    """PX4 v1.14-1.16 multicopter."""

    name: str = "px4"
    mav_autopilot: int = MAV_AUTOPILOT_PX4
    modes: MappingProxyType[str, int] = field(
        default_factory=lambda: MappingProxyType(_px4_modes())
    )
    offboard_mode: str = "OFFBOARD"
    hold_mode: str = "AUTO.LOITER"
    # COM_OBL_RC_ACT = 5 (hold); its default, 0, is POSCTL, which a pilot may choose too
    offboard_loss_mode: str | None = "AUTO.LOITER"
    land_mode: str = "AUTO.LAND"
    takeoff_mode: str | None = "AUTO.TAKEOFF"
    rtl_mode: str = "AUTO.RTL"
    accepted_frames: frozenset[int] = frozenset({MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED})
    velocity_type_mask: int = TYPE_MASK_VELOCITY_YAW
    setpoint_timeout_param: str = "COM_OF_LOSS_T"
    setpoint_timeout_default_s: float = 1.0
    takeoff_alt_param: str | None = "MIS_TAKEOFF_ALT"
    speed_limit_param: str = "MPC_XY_VEL_MAX"
    sysid_param: str = "MAV_SYS_ID"
    # Measured on PX4 v1.16 SIH's onboard link (14540 + i), about 520 messages/s in all;
    # the first ten are 90 % of it. Once they were off, the rest was still 31 messages a
    # second beside the 10 positions, TIMESYNC alone at 10 Hz on a phase of its own
    # (docs/benchmarks.md, "Only what is read"); none of it is read. LOCAL_POSITION_NED is
    # turned off for every autopilot; kept: GLOBAL_POSITION_INT (asked at the guidance
    # rate), POSITION_TARGET_LOCAL_NED (the command-latency check), HEARTBEAT, SYS_STATUS
    # (asked at 1 Hz), EXTENDED_SYS_STATE, SYSTEM_TIME, and COMMAND_ACK and STATUSTEXT,
    # which are not streams. MISSION_CURRENT (1 Hz) stays: PX4's mission manager sends
    # it whatever its interval says (measured).
    unused_streams: tuple[tuple[str, int], ...] = (
        ("ATTITUDE", 30),  # 116 Hz
        ("HIGHRES_IMU", 105),  # 62 Hz
        ("ATTITUDE_QUATERNION", 31),  # 58 Hz
        ("ODOMETRY", 331),  # 37 Hz
        ("ALTITUDE", 141),  # 13 Hz
        ("DISTANCE_SENSOR", 132),
        ("ATTITUDE_TARGET", 83),
        ("SERVO_OUTPUT_RAW", 36),
        ("VFR_HUD", 74),
        ("GPS_RAW_INT", 24),  # 10 Hz
        ("TIMESYNC", 111),  # 10 Hz
        ("ESTIMATOR_STATUS", 230),  # 1 Hz, and so on
        ("OPEN_DRONE_ID_LOCATION", 12901),
        ("OPEN_DRONE_ID_SYSTEM", 12904),
        ("SCALED_PRESSURE", 29),
        ("PING", 4),
        ("LINK_NODE_STATUS", 8),
        ("BATTERY_STATUS", 147),  # 0.5 Hz
        ("HOME_POSITION", 242),
        ("VIBRATION", 241),
        ("TIME_ESTIMATE_TO_TARGET", 380),
        ("CURRENT_MODE", 436),
        ("CURRENT_EVENT_SEQUENCE", 411),
        ("POSITION_TARGET_GLOBAL_INT", 87),
    )

    def set_mode_params(self, mode: str) -> tuple[float, float, float, float, float, float, float]:
        word = self.custom_mode(mode)
        main = (word >> 16) & 0xFF
        sub = (word >> 24) & 0xFF
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub), 0, 0, 0, 0)

    def mode_from_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        flags, main, sub = _as_int(param1), _as_int(param2), _as_int(param3)
        if flags is None or main is None or sub is None:
            return None
        if not flags & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        if main != _PX4_MAIN["AUTO"]:
            sub = 0  # PX4 ignores the sub mode outside AUTO
        return self._by_word.get(px4_custom_mode(main, sub))

    def _normalise(self, custom_mode: int) -> int:
        # The low 16 bits are reserved in PX4's union; only main/sub identify the mode.
        return custom_mode & 0xFFFF0000


_COPTER_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5,
                 "RTL": 6, "CIRCLE": 7, "LAND": 9, "POSHOLD": 16, "BRAKE": 17}  # fmt: skip


@dataclass(frozen=True)
class ArduPilotCopter(Autopilot):
    """ArduPilot Copter 4.x."""

    name: str = "ardupilot"
    mav_autopilot: int = MAV_AUTOPILOT_ARDUPILOTMEGA
    modes: MappingProxyType[str, int] = field(
        default_factory=lambda: MappingProxyType(_COPTER_MODES)
    )
    offboard_mode: str = "GUIDED"
    hold_mode: str = "LOITER"
    # GUID_TIMEOUT stops the vehicle and leaves it in GUIDED (real ArduCopter 4.7 SITL):
    # a LOITER is somebody's choice, never the firmware's answer to our silence
    offboard_loss_mode: str | None = None
    land_mode: str = "LAND"
    takeoff_mode: str | None = None  # takeoff happens in GUIDED
    rtl_mode: str = "RTL"
    accepted_frames: frozenset[int] = frozenset(
        {
            MAV_FRAME_LOCAL_NED,
            MAV_FRAME_LOCAL_OFFSET_NED,
            MAV_FRAME_BODY_NED,
            MAV_FRAME_BODY_OFFSET_NED,
        }
    )
    velocity_type_mask: int = TYPE_MASK_VELOCITY_YAW
    setpoint_timeout_param: str = "GUID_TIMEOUT"
    setpoint_timeout_default_s: float = 3.0
    takeoff_alt_param: str | None = None  # NAV_TAKEOFF param7 carries the altitude
    speed_limit_param: str = "WPNAV_SPEED"
    sysid_param: str = "MAV_SYSID"
    # Measured on ArduCopter 4.7 SITL's TCP link (5760 + 10 i), about 100 messages/s, of
    # which the bridge reads GLOBAL_POSITION_INT, EKF_STATUS_REPORT, SYSTEM_TIME,
    # HEARTBEAT and the replies: the rest, its SRx stream groups' defaults, goes. Over TCP
    # every byte must be parsed to find the frames, so nothing else keeps it from our
    # decoder. Kept besides: SYS_STATUS, EXTENDED_SYS_STATE (asked at 2 Hz).
    unused_streams: tuple[tuple[str, int], ...] = (
        ("ATTITUDE", 30),  # 10 Hz
        ("VFR_HUD", 74),  # 10 Hz
        ("SIMSTATE", 164),  # 10 Hz
        ("AHRS2", 178),  # 10 Hz
        ("ESC_TELEMETRY_1_TO_4", 11030),  # 10 Hz
        ("AHRS", 163),  # 2 Hz, and so on
        ("POWER_STATUS", 125),
        ("MEMINFO", 152),
        ("NAV_CONTROLLER_OUTPUT", 62),
        ("MISSION_CURRENT", 42),
        ("SERVO_OUTPUT_RAW", 36),
        ("RC_CHANNELS", 65),
        ("RAW_IMU", 27),
        ("SCALED_IMU2", 116),
        ("SCALED_IMU3", 129),
        ("SCALED_PRESSURE", 29),
        ("SCALED_PRESSURE2", 137),
        ("GPS_RAW_INT", 24),
        ("TERRAIN_REPORT", 136),
        ("VIBRATION", 241),
        ("BATTERY_STATUS", 147),
        ("WIND", 168),
    )

    def set_mode_params(self, mode: str) -> tuple[float, float, float, float, float, float, float]:
        word = self.custom_mode(mode)
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(word), 0, 0, 0, 0, 0)

    def mode_from_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        flags, mode = _as_int(param1), _as_int(param2)
        if flags is None or mode is None or not flags & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return self._by_word.get(mode)


#: The autopilots by CLI name.
AUTOPILOTS: Final[MappingProxyType[str, Autopilot]] = MappingProxyType(
    {"px4": Px4(), "ardupilot": ArduPilotCopter()}
)


def autopilot_for_heartbeat(mav_autopilot: int) -> Autopilot | None:
    """The personality for ``HEARTBEAT.autopilot``; ``None`` if neither PX4 nor ArduPilot."""
    for ap in AUTOPILOTS.values():
        if ap.mav_autopilot == mav_autopilot:
            return ap
    return None
