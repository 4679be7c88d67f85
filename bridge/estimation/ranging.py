"""Slant-range sensing of a ground target (paper eqs. 2-4 and 7 in three dimensions).

The target is on the ground at the mission origin's altitude (down = 0 in the mission
frame); a vehicle at ``vehicle_ned_m = (north, east, down)`` flies at altitude -down.
With rho the horizontal distance and s the slant range,

    h(x) = s = sqrt(rho^2 + down^2),   rho = ||q_ne - x||                  (eq. 3, slant)
    sigma(s) = b1 (b2 - s)^2 + sigma0                  (eq. 4 plus guidance.md's floor)

The variance is the paper's, evaluated at the range the sensor measures (the slant
range). Differentiating with respect to the target's horizontal position x,
grad h = -(rho / s) u with u the unit vector from x to the vehicle's ground point, and
grad sigma = 2 b1 (s - b2) grad h, so eq. 7 becomes

    F = grad h grad h^T / sigma + grad sigma grad sigma^T / (2 sigma^2)
      = alpha(s) (rho / s)^2 u u^T,                                   (eq. 7-8, slant)

alpha from ``bridge.guidance.fisher.info_weight`` (the same derivation, with s for r).
At zero altitude it is exactly ``fisher.vehicle_fim``. Flying higher costs (rho/s)^2 of
the information and takes the slant range off the sweet spot: the guidance keeps the
horizontal radius b2, so at b2 = 50 m and 20 m altitude s = 53.9 m, sigma = 2.48 m^2 and
a measurement carries 0.39 of the information it would at s = b2 (0.84 at the horizontal
radius sqrt(b2^2 - down^2), where s = b2; tests/estimation/test_ranging.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.errors import ConfigError
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import info_weight, range_variance_m2

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RangeSet:
    """M range measurements, each with the vehicle position and the time it was taken.

    ``t_s``: (M,) seconds on the mission clock (shared by every leading axis: in the batch
    all runs measure at the same instants). ``vehicle_ned_m``: (..., M, 3) where the
    measuring vehicle was. ``range_m``: (..., M) the slant range measured.
    ``variance_m2``: (..., M) the variance the sensor reports (logged; the filter models
    its own, see ``ekf.update``). A bridge builds one from its own and its peers'
    measurements alike: nothing in it says whose it is.
    """

    t_s: Array
    vehicle_ned_m: Array
    range_m: Array
    variance_m2: Array

    def __post_init__(self) -> None:
        m = self.t_s.shape[-1] if self.t_s.ndim else -1
        if (
            self.t_s.ndim != 1
            or self.vehicle_ned_m.shape[-2:] != (m, 3)
            or self.range_m.shape[-1] != m
            or self.variance_m2.shape != self.range_m.shape
        ):
            raise ConfigError(
                "RangeSet",
                (self.t_s.shape, self.vehicle_ned_m.shape, self.range_m.shape),
                "shapes must be t (M,), vehicle (..., M, 3), range and variance (..., M)",
            )

    def select(self, mask: NDArray[np.bool_]) -> RangeSet:
        """The measurements where ``mask`` (M,) is true."""
        return RangeSet(
            t_s=self.t_s[mask],
            vehicle_ned_m=self.vehicle_ned_m[..., mask, :],
            range_m=self.range_m[..., mask],
            variance_m2=self.variance_m2[..., mask],
        )


def slant_geometry(vehicle_ned_m: Array, target_ne_m: Array) -> tuple[Array, Array, Array]:
    """(s, rho, u): slant range (..., M), horizontal distance (..., M) and the horizontal
    unit vector from the target to the vehicle (..., M, 2). target_ne_m: (..., 2)."""
    d = vehicle_ned_m[..., :2] - target_ne_m[..., None, :]
    rho = np.hypot(d[..., 0], d[..., 1])
    s = np.sqrt(rho**2 + vehicle_ned_m[..., 2] ** 2)
    u = d / np.maximum(rho, 1e-12)[..., None]
    return s, rho, u


def slant_range_m(vehicle_ned_m: Array, target_ne_m: Array) -> Array:
    """h(x): slant range from each vehicle to a ground target, (..., M)."""
    return slant_geometry(vehicle_ned_m, target_ne_m)[0]


def slant_jacobian(vehicle_ned_m: Array, target_ne_m: Array) -> Array:
    """grad_x h = -(rho / s) u = -(q_ne - x) / s, shape (..., M, 2)."""
    d = vehicle_ned_m[..., :2] - target_ne_m[..., None, :]
    s = slant_range_m(vehicle_ned_m, target_ne_m)
    return np.asarray(-d / np.maximum(s, 1e-12)[..., None])


def slant_variance_m2(vehicle_ned_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """sigma(s) = b1 (b2 - s)^2 + sigma0 at the true slant range, (..., M)."""
    return range_variance_m2(slant_range_m(vehicle_ned_m, target_ne_m), cfg)


def slant_fim(vehicle_ned_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """Eq. 7's FIM of each measurement about the target's (north, east): (..., M, 2, 2)."""
    s, rho, u = slant_geometry(vehicle_ned_m, target_ne_m)
    w = info_weight(s, cfg) * (rho / np.maximum(s, 1e-12)) ** 2
    return np.asarray(w[..., None, None] * u[..., :, None] * u[..., None, :])


def simulate_ranges(
    t_s: Array,
    vehicle_ned_m: Array,
    target_ne_m: Array,
    standard_normal: Array,
    cfg: MissionConfig,
) -> RangeSet:
    """The simulated sensor: z = s + sqrt(sigma(s)) n, n the given standard normals
    (..., M), so each run's noise comes from its own seeded stream. Reports sigma(s)."""
    s = slant_range_m(vehicle_ned_m, target_ne_m)
    var = range_variance_m2(s, cfg)
    return RangeSet(
        t_s=np.asarray(t_s, dtype=np.float64),
        vehicle_ned_m=vehicle_ned_m,
        range_m=np.asarray(s + np.sqrt(var) * standard_normal),
        variance_m2=np.asarray(var),
    )
