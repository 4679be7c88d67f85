"""The mission frame: local NED about one geodetic origin shared by every vehicle.

Each autopilot's LOCAL_POSITION_NED is about its own home, so inter-vehicle geometry is
built from GLOBAL_POSITION_INT (WGS-84 latitude, longitude, altitude above mean sea level)
converted here with pymap3d. Velocity setpoints in NED do not depend on the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import NDArray


@dataclass(frozen=True)
class MissionFrame:
    """NED about ``(lat0_deg, lon0_deg, alt0_m)``; alt0 is metres above mean sea level."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float

    def to_ned_m(self, lat_deg: float, lon_deg: float, alt_m: float) -> NDArray[np.float64]:
        """(north_m, east_m, down_m) of a geodetic point."""
        n, e, d = pymap3d.geodetic2ned(
            lat_deg, lon_deg, alt_m, self.lat0_deg, self.lon0_deg, self.alt0_m
        )
        return np.array([float(n), float(e), float(d)], dtype=np.float64)

    def to_ne_m(self, lat_deg: float, lon_deg: float) -> NDArray[np.float64]:
        """(north_m, east_m) of a point at the origin's altitude."""
        return self.to_ned_m(lat_deg, lon_deg, self.alt0_m)[:2]

    def to_geodetic(
        self, north_m: float, east_m: float, down_m: float = 0.0
    ) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a mission-frame point."""
        lat, lon, alt = pymap3d.ned2geodetic(
            north_m, east_m, down_m, self.lat0_deg, self.lon0_deg, self.alt0_m
        )
        return float(lat), float(lon), float(alt)


def yaw_towards_rad(own_ne_m: NDArray[np.float64], target_ne_m: NDArray[np.float64]) -> float:
    """Heading (rad, clockwise from north, in (-pi, pi]) from ``own`` to ``target``."""
    d = target_ne_m - own_ne_m
    return math.atan2(float(d[1]), float(d[0]))
