"""The simulated target's motion: one model for the mock, the harness and the batch.

A target starts at ``x0`` heading ``heading0`` (radians from north towards east) at a
constant speed and turns at a constant rate (positive = clockwise seen from above). The
mock moves its target with it, the harness judges a flight about it and the batch draws
its truth from it, so all three agree on where the target was at any time.

Pure: numpy only, time an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TargetMotion:
    """The simulated target: velocity (north, east) at t = 0 and a constant turn rate
    (positive = clockwise seen from above, north towards east)."""

    velocity_ne_m_s: tuple[float, float] = (0.0, 0.0)
    turn_rate_rad_s: float = 0.0
    random_direction: bool = False

    @property
    def speed_m_s(self) -> float:
        return math.hypot(*self.velocity_ne_m_s)

    @property
    def moving(self) -> bool:
        return self.speed_m_s > 0.0

    @property
    def heading_rad(self) -> float:
        return math.atan2(self.velocity_ne_m_s[1], self.velocity_ne_m_s[0])

    def at(self, x0_ne_m: Array, t_s: float) -> tuple[Array, Array]:
        """(position, velocity) at ``t_s`` of a target that was at ``x0_ne_m`` at t = 0."""
        x0 = np.asarray(x0_ne_m, dtype=np.float64)
        heading = np.full(x0.shape[:-1], self.heading_rad)
        return truth_path(x0, heading, self.speed_m_s, self.turn_rate_rad_s, t_s)


def truth_path(
    x0_ne_m: Array, heading0_rad: Array, speed_m_s: float, turn_rate_rad_s: float, t_s: float
) -> tuple[Array, Array]:
    """(position, velocity) (R, 2) at t of a target turning at a constant rate."""
    psi = heading0_rad + turn_rate_rad_s * t_s
    vel = speed_m_s * np.stack([np.cos(psi), np.sin(psi)], axis=-1)
    if turn_rate_rad_s == 0.0:
        return x0_ne_m + vel * t_s, vel
    k = speed_m_s / turn_rate_rad_s
    dx = k * np.stack(
        [np.sin(psi) - np.sin(heading0_rad), np.cos(heading0_rad) - np.cos(psi)], axis=-1
    )
    return x0_ne_m + dx, vel
