"""The simulated ground target and one vehicle's range sensor: pure, time an argument.

Target (``--target``, ``--target-velocity``, ``--target-turn-rate``): on the ground at
instance 0's home altitude (the mission origin's altitude in our flights). Its *frame* is
local NED about its start point at that altitude; in it the target stays at down = 0 and
moves as :class:`bridge.estimation.target.TargetMotion` says, ``x(t) = motion.at(0, t)``
with ``t`` the simulated seconds since the mock started.

Sensor (``--range-rate``, ``--range-model``, ``--range-seed``): each vehicle measures at
``t_k = k / rate_hz`` (k = 1, 2, ...; simulated seconds), on the ground as in the air::

    s_k = sqrt(rho^2 + down^2)          slant range, bridge.estimation.ranging.slant_range_m
    sigma(s) = b1 (b2 - s)^2 + sigma0   eq. 4 plus the floor, bridge.guidance.fisher
    z_k = s_k + sqrt(sigma(s_k)) n_k    n_k the k-th draw of Generator((seed, instance))

with ``rho`` the horizontal distance from the vehicle q(t_k) to x(t_k) and ``down`` the
vehicle's, i.e. minus its height above the target. q is the vehicle's local NED plus its
home placed in the target frame once, exactly (``geodesy.geodetic_to_ned``); adding the
two as if their tangent frames were parallel is off by |local| * distance / R_earth
(0.2 mm for 20 m at 50 m from the target, 3 cm for 200 m at 1 km).

The caller passes the vehicle's position at both ends of each integration step; a t_k
inside a step is measured at the linear interpolation (exact for the integrator model,
whose velocity is constant over a step, under 0.2 mm within a 0.01 s step for the fitted
presets). So the sensor never splits a step and never changes the flight, and the k-th
measurement is taken at t_k with the k-th draw whatever the tick pattern: the same seed
gives the same noise at any ``--speed``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridge.estimation.ranging import slant_range_m
from bridge.estimation.target import TargetMotion

__all__ = ["RangeModel", "RangeSample", "RangeSensor", "RangeSensorConfig", "SimTarget"]

Array = NDArray[np.float64]
Ned = tuple[float, float, float]

#: A t_k this close after a step's end (s) is measured at that end: k / rate and the
#: integration grid's multiples of 0.01 s differ in the last bits of a float.
EPS_S = 1e-9
_ORIGIN = np.zeros(2)


@dataclass(frozen=True)
class RangeModel:
    """The noise model: variance b1 (b2 - s)^2 + sigma0 (m^2) at slant range s (m).

    Defaults are ``bridge.guidance.config.MissionConfig``'s ``radius_m``, ``b1`` and
    ``sigma0_m2``, so a bridge with the default mission models the mock's sensor.
    """

    b2_m: float = 50.0
    b1: float = 0.1
    sigma0_m2: float = 1.0

    def variance_m2(self, s_m: float) -> float:
        return self.b1 * (self.b2_m - s_m) ** 2 + self.sigma0_m2


@dataclass(frozen=True)
class SimTarget:
    """Where the target starts (geodetic, its frame's origin) and how it moves."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    motion: TargetMotion = field(default_factory=TargetMotion)

    def position_ne_m(self, t_s: float) -> Array:
        """(north, east) in the target frame at simulated time ``t_s``, shape (2,)."""
        return self.motion.at(_ORIGIN, t_s)[0]


@dataclass(frozen=True)
class RangeSensorConfig:
    """One vehicle's sensor; ``home_ned_m`` is that vehicle's home in the target frame."""

    target: SimTarget
    home_ned_m: Ned
    rate_hz: float = 10.0
    model: RangeModel = field(default_factory=RangeModel)
    seed: int = 0


@dataclass(frozen=True)
class RangeSample:
    """One measurement: when (simulated s), what was sent, and the truth behind it."""

    t_s: float
    range_m: float
    true_range_m: float
    variance_m2: float


class RangeSensor:
    """Measures at t_k = k / rate_hz from the first t_k after ``now_s``; see the module."""

    def __init__(self, cfg: RangeSensorConfig, instance: int, now_s: float = 0.0) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng([cfg.seed, instance])
        self._k = math.floor(now_s * cfg.rate_hz + EPS_S) + 1

    @property
    def next_s(self) -> float:
        """Simulated time of the next measurement."""
        return self._k / self.cfg.rate_hz

    def sample(self, t0_s: float, ned0_m: Ned, t1_s: float, ned1_m: Ned) -> list[RangeSample]:
        """The measurements due in (t0_s, t1_s], the vehicle (local NED about its home)
        moving linearly from ``ned0_m`` at ``t0_s`` to ``ned1_m`` at ``t1_s``."""
        out = []
        span = t1_s - t0_s
        while self.next_s <= t1_s + EPS_S:
            t = self.next_s
            f = min(max((t - t0_s) / span, 0.0), 1.0) if span > 0.0 else 1.0
            local = (
                ned0_m[0] + f * (ned1_m[0] - ned0_m[0]),
                ned0_m[1] + f * (ned1_m[1] - ned0_m[1]),
                ned0_m[2] + f * (ned1_m[2] - ned0_m[2]),
            )
            out.append(self._measure(t, local))
            self._k += 1
        return out

    def _measure(self, t_s: float, local_ned_m: Ned) -> RangeSample:
        h = self.cfg.home_ned_m
        q = np.array([[h[0] + local_ned_m[0], h[1] + local_ned_m[1], h[2] + local_ned_m[2]]])
        s = float(slant_range_m(q, self.cfg.target.position_ne_m(t_s))[0])
        var = self.cfg.model.variance_m2(s)
        z = s + math.sqrt(var) * float(self._rng.standard_normal())
        return RangeSample(t_s=t_s, range_m=z, true_range_m=s, variance_m2=var)
