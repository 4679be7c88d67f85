"""Local NED (about a vehicle's home) to geodetic, fast enough for 50 Hz x 32 vehicles.

The exact conversion is pymap3d's ``ned2geodetic`` (WGS-84, through ECEF), the same the
bridge uses the other way. One call costs ~0.5 ms of numpy overhead, which at 1600
GLOBAL_POSITION_INT per second would be most of a core. So :class:`NedToGeodetic`
evaluates pymap3d exactly at an *anchor* and uses its first-order expansion (central
differences of pymap3d over +-1 m) within ``ANCHOR_RADIUS_M`` of it, re-anchoring
exactly when the vehicle moves further. The expansion error is below
``r**2 / R_earth`` ~ 0.4 mm at 50 m, under the wire resolution of GLOBAL_POSITION_INT
(1e-7 deg ~ 1.1 cm, 1 mm altitude).

The other way, :func:`geodetic_to_ned` is pymap3d's ``geodetic2ned`` as it stands: it
runs once per vehicle at start (a home in the simulated target's frame), never per message.
"""

from __future__ import annotations

import math

import pymap3d

__all__ = ["ANCHOR_RADIUS_M", "NedToGeodetic", "geodetic_to_ned"]

ANCHOR_RADIUS_M = 50.0


class NedToGeodetic:
    """``(north, east, down)`` metres about ``(lat0, lon0, alt0)`` -> ``(lat, lon, alt)``."""

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float) -> None:
        self.origin = (lat0_deg, lon0_deg, alt0_m)
        self._anchor_ned = (math.inf, math.inf, math.inf)
        self._anchor_geo = (0.0, 0.0, 0.0)
        self._jac: tuple[tuple[float, float, float], ...] = ()

    def _exact(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *self.origin)
        return float(lat), float(lon), float(alt)

    def _reanchor(self, n: float, e: float, d: float) -> None:
        self._anchor_ned = (n, e, d)
        self._anchor_geo = self._exact(n, e, d)
        cols: list[tuple[float, float, float]] = []
        for axis in range(3):
            hi = [n, e, d]
            lo = [n, e, d]
            hi[axis] += 1.0
            lo[axis] -= 1.0
            a, b = self._exact(*hi), self._exact(*lo)
            cols.append(((a[0] - b[0]) / 2.0, (a[1] - b[1]) / 2.0, (a[2] - b[2]) / 2.0))
        self._jac = tuple(cols)

    def convert(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        an, ae, ad = self._anchor_ned
        dn, de, dd = n - an, e - ae, d - ad
        if not dn * dn + de * de + dd * dd <= ANCHOR_RADIUS_M**2:
            self._reanchor(n, e, d)
            return self._anchor_geo
        jn, je, jd = self._jac
        g = self._anchor_geo
        return (
            g[0] + jn[0] * dn + je[0] * de + jd[0] * dd,
            g[1] + jn[1] * dn + je[1] * de + jd[1] * dd,
            g[2] + jn[2] * dn + je[2] * de + jd[2] * dd,
        )


def geodetic_to_ned(
    lat_deg: float, lon_deg: float, alt_m: float, lat0_deg: float, lon0_deg: float, alt0_m: float
) -> tuple[float, float, float]:
    """``(lat, lon, alt)`` -> ``(north, east, down)`` metres about ``(lat0, lon0, alt0)``,
    exactly (WGS-84, pymap3d); the inverse of :class:`NedToGeodetic`."""
    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, lat0_deg, lon0_deg, alt0_m)
    return float(n), float(e), float(d)
