"""Posterior Cramer-Rao lower bound of the target estimate (Tichavsky et al. 1998).

The bound is carried as an information matrix J (..., S, S) in the filter's state space
and with its motion model (``ekf.MotionModel``):

    J_0     = P_0^-1                                     (the prior's information)
    J^-     = (Q + F J^-1 F^T)^-1      (prediction; F the Jacobian at the true state)
    J       = J^- + sum_i [F_i, 0; 0, 0]                  (each fused measurement)

F_i is eq. 7's FIM of the measurement in the slant geometry (``ranging.slant_fim``,
built on ``bridge.guidance.fisher.info_weight``), evaluated at the TRUE target and the
vehicle position the measurement was taken at. For a fixed target (F = I, Q = 0) this is
exactly inverse(prior information + sum over measurements of F_i). The vehicle path is
taken as given (the bound is conditional on the trajectory that was flown).

``position_bound_m`` is sqrt(trace) of the position block of J^-1: the ``pcrlb_m`` of
the sweep contract.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.estimation.ekf import MotionModel, StaleMeasurement, TargetEstimate
from bridge.estimation.ranging import slant_fim
from bridge.guidance.config import MissionConfig

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Bound:
    """The Fisher information J (..., S, S) of the target state at ``t_s``."""

    t_s: float
    info: Array

    def covariance(self) -> Array:
        """J^-1, the bound on the estimate's covariance."""
        c = np.linalg.inv(self.info)
        return np.asarray(0.5 * (c + np.swapaxes(c, -1, -2)))

    def position_bound_m(self) -> Array:
        """sqrt(trace) of the position block of J^-1, shape (...)."""
        c = self.covariance()
        return np.asarray(np.sqrt(c[..., 0, 0] + c[..., 1, 1]))


def bound_from_prior(prior: TargetEstimate) -> Bound:
    """J_0 = P_0^-1."""
    return Bound(t_s=prior.t_s, info=np.asarray(np.linalg.inv(prior.cov), dtype=np.float64))


def bound_predict(
    bound: Bound, t_s: float, model: MotionModel, truth: Array | None = None
) -> Bound:
    """J^- = (Q + F J^-1 F^T)^-1, F the model's Jacobian at the TRUE state ``truth``
    (..., S) (needed only for a nonlinear model); unchanged for a static model or dt = 0."""
    dt = float(t_s) - bound.t_s
    if dt < -1e-9:
        raise StaleMeasurement(float(t_s), bound.t_s)
    if dt <= 1e-9:
        return bound
    state = np.zeros(model.dim) if truth is None else truth
    _, f, q = model.propagate(state, dt)
    if not np.any(q) and f.ndim == 2 and np.array_equal(f, np.eye(f.shape[0])):
        return Bound(t_s=float(t_s), info=bound.info)
    c = f @ bound.covariance() @ np.swapaxes(f, -1, -2) + q
    return Bound(
        t_s=float(t_s),
        info=np.asarray(np.linalg.inv(0.5 * (c + np.swapaxes(c, -1, -2))), dtype=np.float64),
    )


def bound_update(
    bound: Bound, vehicle_ned_m: Array, truth_ne_m: Array, cfg: MissionConfig
) -> Bound:
    """J + sum_i F_i for measurements from vehicle_ned_m (..., M, 3) of the target at
    truth_ne_m (..., 2), all at the bound's time."""
    fim = slant_fim(vehicle_ned_m, truth_ne_m, cfg).sum(axis=-3)
    info = bound.info.copy()
    info[..., :2, :2] += fim
    return Bound(t_s=bound.t_s, info=info)
