"""Pure target estimation from range-only measurements.

Imports numpy only (and ``bridge.guidance`` for the sensor model and eq. 7's FIM):
no sockets, clocks, asyncio or MAVLink. Time is an argument everywhere.

- ``ranging``: the slant-range measurement model, its variance and its Fisher information.
- ``ekf``: the extended Kalman filter of the target (fixed or constant velocity).
- ``pcrlb``: the posterior Cramer-Rao lower bound with the filter's motion model.
"""

from bridge.estimation.ekf import (
    ConstantAcceleration,
    ConstantVelocity,
    CoordinatedTurn,
    MotionModel,
    StaticTarget,
    TargetEstimate,
    from_prior,
    fuse,
    nees,
    predict,
    update,
)
from bridge.estimation.pcrlb import Bound, bound_from_prior, bound_predict, bound_update
from bridge.estimation.ranging import RangeSet, slant_fim, slant_range_m

__all__ = [
    "Bound",
    "ConstantAcceleration",
    "ConstantVelocity",
    "CoordinatedTurn",
    "MotionModel",
    "RangeSet",
    "StaticTarget",
    "TargetEstimate",
    "bound_from_prior",
    "bound_predict",
    "bound_update",
    "from_prior",
    "fuse",
    "nees",
    "predict",
    "slant_fim",
    "slant_range_m",
    "update",
]
