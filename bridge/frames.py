"""The mission frame: local NED about one geodetic origin shared by every vehicle.

Each autopilot's LOCAL_POSITION_NED is about its own home, so inter-vehicle geometry is
built from GLOBAL_POSITION_INT (WGS-84 latitude, longitude, altitude above mean sea level)
converted here with pymap3d. Velocity setpoints in NED do not depend on the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pymap3d
from numpy.typing import NDArray

WGS84 = pymap3d.Ellipsoid.from_name("wgs84")  # pymap3d's default, made once


@dataclass(frozen=True)
class MissionFrame:
    """NED about ``(lat0_deg, lon0_deg, alt0_m)``; alt0 is metres above mean sea level."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float

    @cached_property
    def _origin_ecef_m(self) -> tuple[float, float, float]:
        x, y, z = pymap3d.geodetic2ecef(self.lat0_deg, self.lon0_deg, self.alt0_m, WGS84)
        return float(x), float(y), float(z)

    def to_ned_m(self, lat_deg: float, lon_deg: float, alt_m: float) -> NDArray[np.float64]:
        """(north_m, east_m, down_m) of a geodetic point: pymap3d's geodetic2ned, with the
        origin's ECEF position worked out once (it runs for every own fix and every peer
        report; half its cost was the origin, docs/benchmarks.md)."""
        x, y, z = pymap3d.geodetic2ecef(lat_deg, lon_deg, alt_m, WGS84)
        x0, y0, z0 = self._origin_ecef_m
        e, n, u = pymap3d.uvw2enu(x - x0, y - y0, z - z0, self.lat0_deg, self.lon0_deg)
        return np.array([float(n), float(e), -float(u)], dtype=np.float64)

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
