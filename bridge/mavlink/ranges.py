"""Target ranges on the wire: one common-dialect DISTANCE_SENSOR per measurement.

A ranging radio's driver, the mock's simulated sensor and the harness's range simulator
for real firmware all speak this, so ``nf-bridge --range-source`` reads any of them:

- ``time_boot_ms``: when the range was measured, on the clock of the autopilot the
  bridge flies (the bridge puts the vehicle's position at that time beside it);
- ``current_distance``: the slant range in cm (1 cm steps, up to 655.34 m); a range
  outside [``min_distance``, ``max_distance``] is "no reading", as the message defines;
- ``orientation`` ``MAV_SENSOR_ROTATION_CUSTOM`` (100) and ``type``
  ``MAV_DISTANCE_SENSOR_UNKNOWN`` (4): not a body-fixed rangefinder, so an autopilot
  that sees it never takes it for a terrain or obstacle sensor; ``id`` ``TARGET_RANGE_ID``;
- ``covariance`` 255 ("unknown"): the field is uint8 cm^2, at most (16 cm)^2, far below
  eq. 4's variances (1 m^2 at the sweet spot, 161 m^2 at 40 m from it with the defaults),
  so the bridge takes the variance from the mission's sensor model at the measured range.

Why DISTANCE_SENSOR rather than a dialect of our own: every MAVLink library and tool
decodes it (pymavlink, MAVSDK, QGroundControl's inspector, a log viewer), PX4 and
ArduPilot route it between links, and a driver needs no generated code to send it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

MAV_SENSOR_ROTATION_CUSTOM = 100
MAV_DISTANCE_SENSOR_UNKNOWN = 4
TARGET_RANGE_ID = 0x54  # "T"
MIN_CM = 1
MAX_CM = 65534
COVARIANCE_UNKNOWN = 255


@dataclass(frozen=True)
class RangeReading:
    """One decoded target range: when (autopilot boot clock, s) and what (m)."""

    time_boot_s: float
    range_m: float


def encode_range(mav: Any, time_boot_ms: int, range_m: float) -> Any:
    """DISTANCE_SENSOR for one range, with ``mav`` a pymavlink ``MAVLink`` instance."""
    cm = round(range_m * 100.0)
    # Out of range is sent as the message defines it: beyond max_distance.
    current = MAX_CM + 1 if not MIN_CM <= cm <= MAX_CM else cm
    return mav.distance_sensor_encode(
        int(time_boot_ms) & 0xFFFFFFFF, MIN_CM, MAX_CM, current,
        MAV_DISTANCE_SENSOR_UNKNOWN, TARGET_RANGE_ID, MAV_SENSOR_ROTATION_CUSTOM,
        COVARIANCE_UNKNOWN,
    )  # fmt: skip


def decode_range(msg: Any) -> RangeReading | None:
    """The reading in a DISTANCE_SENSOR, or None if it is not a target range (another
    sensor's message) or says "no reading"."""
    if msg.get_type() != "DISTANCE_SENSOR":
        return None
    if msg.orientation != MAV_SENSOR_ROTATION_CUSTOM or msg.id != TARGET_RANGE_ID:
        return None
    if not msg.min_distance <= msg.current_distance <= msg.max_distance:
        return None
    return RangeReading(msg.time_boot_ms / 1000.0, msg.current_distance / 100.0)


# -- between bridges -----------------------------------------------------------------------
# A peer's range travels as a common-dialect DEBUG_FLOAT_ARRAY named REPORT_NAME from the
# measuring vehicle's system id: time_usec is the team-clock stamp (UTC microseconds,
# bridge.tracking), data = [range_m, variance_m2, north_m, east_m, down_m] with the vehicle
# where it measured, in the mission frame the team shares (the same --target / --origin
# that puts the circle in the same place for every bridge). float32 is ~0.1 mm at 1 km.
REPORT_NAME = "NF_RANGE"
REPORT_FORMAT = 1  # array_id: the layout of data


@dataclass(frozen=True)
class PeerRange:
    """One peer's measurement as it came off the wire."""

    sysid: int
    team_us: int
    range_m: float
    variance_m2: float
    vehicle_ned_m: tuple[float, float, float]


def encode_report(
    mav: Any, team_us: int, range_m: float, variance_m2: float, ned_m: tuple[float, ...]
) -> Any:
    data = [float(range_m), float(variance_m2), *(float(x) for x in ned_m[:3])]
    return mav.debug_float_array_encode(
        int(team_us), REPORT_NAME.encode(), REPORT_FORMAT, data + [0.0] * (58 - len(data))
    )


def decode_report(msg: Any) -> PeerRange | None:
    """The range in a DEBUG_FLOAT_ARRAY, or None if it is another debug array."""
    if msg.get_type() != "DEBUG_FLOAT_ARRAY" or msg.array_id != REPORT_FORMAT:
        return None
    name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
    if name.rstrip("\x00") != REPORT_NAME:
        return None
    d = msg.data
    return PeerRange(
        msg.get_srcSystem(), int(msg.time_usec), float(d[0]), float(d[1]),
        (float(d[2]), float(d[3]), float(d[4])),
    )  # fmt: skip
