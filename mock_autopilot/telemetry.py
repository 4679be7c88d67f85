"""What a simulated vehicle reports: the stream messages, built from its state.

:class:`Telemetry` reads a vehicle's :class:`~mock_autopilot.state.Status`, its
airframe (``physics.VehicleState``) and its configuration, and nothing else; it changes
none of them. The behaviour (modes, commands, timers) is elsewhere.
"""

from __future__ import annotations

import hashlib
import math
import struct
from typing import TYPE_CHECKING

from bridge.mavlink.autopilots import TYPE_MASK_POSITION
from bridge.mavlink.codec import mavlink2
from bridge.mavlink.ranges import encode_range
from mock_autopilot.dynamics import wander_ne
from mock_autopilot.geodesy import NedToGeodetic
from mock_autopilot.state import Msg, Status, VehicleConfig

if TYPE_CHECKING:
    from mock_autopilot.physics import VehicleState
    from mock_autopilot.rangesensor import RangeSample

__all__ = ["Telemetry", "clamp_i16", "position_noise"]


#: Only builds message objects (``*_encode`` keeps no state); each peer's codec encodes
#: them with its own sequence numbers and signing, as for every other message here.
_BUILDER = mavlink2.MAVLink(None)

MAV_TYPE_QUADROTOR = 2
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4

_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
_GPS = mavlink2.MAV_SYS_STATUS_SENSOR_GPS
_PREARM = mavlink2.MAV_SYS_STATUS_PREARM_CHECK

_EKF_READY = (
    mavlink2.EKF_ATTITUDE
    | mavlink2.EKF_VELOCITY_HORIZ
    | mavlink2.EKF_VELOCITY_VERT
    | mavlink2.EKF_POS_HORIZ_REL
    | mavlink2.EKF_POS_HORIZ_ABS
    | mavlink2.EKF_POS_VERT_ABS
    | mavlink2.EKF_PRED_POS_HORIZ_REL
    | mavlink2.EKF_PRED_POS_HORIZ_ABS
)
_EKF_INIT = (
    mavlink2.EKF_ATTITUDE
    | mavlink2.EKF_VELOCITY_VERT
    | mavlink2.EKF_POS_VERT_ABS
    | mavlink2.EKF_CONST_POS_MODE
)


def position_noise(cfg: VehicleConfig, time_boot_ms: int) -> tuple[float, float, float]:
    """Gaussian position noise as a pure function of (seed, instance, time_boot_ms).

    Counter-based rather than a stream of draws, so a report at a given simulated
    time carries the same noise at any --speed and however the ticks fell. The model's
    slow wander (``dynamics.wander_ne``, horizontal) is added to the white part.
    """
    model = cfg.model
    sigma = model.pos_noise_m
    wn, we = 0.0, 0.0
    if model.wander_m > 0.0:
        w = wander_ne(model, cfg.seed, cfg.instance, time_boot_ms / 1000.0)
        wn, we = float(w[0]), float(w[1])
    if sigma <= 0.0:
        return (wn, we, 0.0)
    key = f"{cfg.seed}/{cfg.instance}/{time_boot_ms}".encode()
    u = struct.unpack("<4I", hashlib.blake2b(key, digest_size=16).digest())
    u1, u2, u3, u4 = ((x + 0.5) / 4294967296.0 for x in u)  # in (0, 1)
    r1 = sigma * math.sqrt(-2.0 * math.log(u1))
    r2 = sigma * math.sqrt(-2.0 * math.log(u3))
    return (wn + r1 * math.cos(2 * math.pi * u2), we + r1 * math.sin(2 * math.pi * u2),
            r2 * math.cos(2 * math.pi * u4))  # fmt: skip


class Telemetry:
    """The messages one vehicle reports, built from the state it is given (read only)."""

    def __init__(self, cfg: VehicleConfig, status: Status, body: VehicleState) -> None:
        self.cfg = cfg
        self.status = status
        self.body = body
        self._ap = cfg.personality.autopilot
        self._geo = NedToGeodetic(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)

    def build(self, name: str, now_s: float, noise: tuple[float, float, float] | None) -> Msg:
        """The stream message ``name`` as reported at ``now_s`` (None: unknown)."""
        v, ap, cfg = self.status, self._ap, self.cfg
        t_ms = v.time_boot_ms
        s = self.body
        if name == "HEARTBEAT":
            return mavlink2.MAVLink_heartbeat_message(
                MAV_TYPE_QUADROTOR,
                ap.mav_autopilot,
                ap.base_mode(v.armed, v.mode),
                ap.custom_mode(v.mode),
                MAV_STATE_ACTIVE if v.armed else MAV_STATE_STANDBY,
                3,
            )
        if name == "SYS_STATUS":
            ready = v.ekf_ready(now_s)
            present = _SENSORS | _GPS
            health = _SENSORS | (_GPS if ready else 0) | (_PREARM if ready else 0)
            return mavlink2.MAVLink_sys_status_message(
                present, present, health, 200, 16200, 500, 100, 0, 0, 0, 0, 0, 0
            )
        if name == "EXTENDED_SYS_STATE":
            return mavlink2.MAVLink_extended_sys_state_message(0, int(v.landed))
        n0, e0, d0 = noise if noise is not None else (0.0, 0.0, 0.0)
        # Ground velocity, as an autopilot's estimator reports it: the wind drift included.
        wn, we = (0.0, 0.0) if s.on_ground else cfg.wind_ne_m_s
        vn, ve = s.vn_m_s + wn, s.ve_m_s + we
        if name == "LOCAL_POSITION_NED":
            return mavlink2.MAVLink_local_position_ned_message(
                t_ms, s.north_m + n0, s.east_m + e0, s.down_m + d0, vn, ve, s.vd_m_s
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self._geo.convert(s.north_m + n0, s.east_m + e0, s.down_m + d0)
            hdg = round(math.degrees(s.yaw_rad) % 360.0 * 100.0) % 36000
            return mavlink2.MAVLink_global_position_int_message(
                t_ms,
                round(float(lat) * 1e7),
                round(float(lon) * 1e7),
                round(float(alt) * 1000.0),
                round(-(s.down_m + d0) * 1000.0),
                clamp_i16(vn * 100.0),
                clamp_i16(ve * 100.0),
                clamp_i16(s.vd_m_s * 100.0),
                hdg,
            )
        if name == "ATTITUDE":
            return mavlink2.MAVLink_attitude_message(t_ms, 0.0, 0.0, s.yaw_rad, 0.0, 0.0, 0.0)
        if name == "POSITION_TARGET_LOCAL_NED":
            return self.position_target(t_ms)
        if name == "HOME_POSITION":
            return mavlink2.MAVLink_home_position_message(
                round(cfg.home_lat_deg * 1e7),
                round(cfg.home_lon_deg * 1e7),
                round(cfg.home_alt_m * 1000.0),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                round((now_s - v.boot_s) * 1e6),
            )
        if name == "SYSTEM_TIME":
            unix_us = cfg.unix_start_us + round((now_s - v.boot_s) * 1e6)
            return mavlink2.MAVLink_system_time_message(unix_us, t_ms)
        if name == "EKF_STATUS_REPORT":
            flags = _EKF_READY if v.ekf_ready(now_s) else _EKF_INIT
            return mavlink2.MAVLink_ekf_status_report_message(flags, 0.1, 0.1, 0.1, 0.1, 0.0)
        return None

    def range_message(self, sample: RangeSample) -> Msg:
        """DISTANCE_SENSOR carrying one target range (``bridge.mavlink.ranges``), stamped
        with the vehicle's boot clock at the time it was measured."""
        t_ms = self.status.boot_ms_at(sample.t_s)
        return encode_range(_BUILDER, t_ms, sample.range_m)

    def position_target(self, t_ms: int) -> Msg:
        """POSITION_TARGET_LOCAL_NED: the active offboard setpoint, else the hold point."""
        v = self.status
        sp = v.setpoint
        if sp is not None and v.mode == self._ap.offboard_mode:
            return mavlink2.MAVLink_position_target_local_ned_message(
                t_ms,
                1,
                sp.type_mask,
                *sp.pos_ned_m,
                *sp.vel_ned_m_s,
                0.0,
                0.0,
                0.0,
                sp.yaw_rad if sp.yaw_rad is not None else 0.0,
                sp.yaw_rate_rad_s,
            )
        h = v.hold
        return mavlink2.MAVLink_position_target_local_ned_message(
            t_ms, 1, TYPE_MASK_POSITION, h.north_m, h.east_m, h.down_m, 0, 0, 0, 0, 0, 0, 0, 0
        )

    def autopilot_version(self) -> Msg:
        """AUTOPILOT_VERSION with the capabilities MAVSDK looks for."""
        p = self.cfg.personality
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        caps |= (
            mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if p.param_bytewise
            else mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        return mavlink2.MAVLink_autopilot_version_message(
            caps,
            p.flight_sw_version,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            p.vendor_id,
            p.product_id,
            0x4D4F434B00000000 | self.cfg.sysid,  # "MOCK" + sysid
        )


def clamp_i16(x: float) -> int:
    return max(-32768, min(32767, round(x)))
