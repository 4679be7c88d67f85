"""Extended Kalman filter of a ground target from slant ranges.

State: (north_m, east_m) for a fixed target (``StaticTarget``), or
(north_m, east_m, vn_m_s, ve_m_s) for a moving one (``ConstantVelocity``: white-noise
acceleration of power spectral density q, in m^2/s^3). Every function broadcasts over
leading axes (runs of a batch), is pure and takes the time as an argument.

Prediction over dt (constant velocity; F = I, Q = 0 for a fixed target):

    x <- F x,  P <- F P F^T + Q,  F = [[I, dt I], [0, I]],
    Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]

Update with all M measurements taken at the estimate's time, jointly, linearised at the
predicted position x_bar (information form; equal to the joint Kalman update):

    H_i = [grad h_i(x_bar), 0],  grad h_i = -(q_i,ne - x_bar) / s_i      (ranging.py)
    R_i = b1 ((b2 - h_i(x_bar))^2 + H_i P H_i^T) + sigma0
    P+  = (P^-1 + sum_i H_i^T H_i / R_i)^-1
    x+  = x_bar + P+ sum_i H_i^T (z_i - h_i(x_bar)) / R_i

R_i is eq. 4's variance averaged over the filter's own uncertainty (to first order,
E[b1 (b2 - h(x))^2] = b1 ((b2 - h(x_bar))^2 + H P H^T)). With the plain
sigma(h(x_bar)) a team that has flown to the sweet spot of a 30 m-wrong estimate would
believe its ranges good to 1.6 m while they are really off the sweet spot by up to
30 m (std 9.5 m), and the filter would lock onto the wrong point.

The sum is over measurements, so the result does not depend on their order: bridges
that receive the same measurements (their own and their peers', each with the position
and time it was taken) in any order within a time step compute the same estimate.
``fuse`` takes a set spanning several times and processes them in time order.

The EKF does not use the information that the variance's dependence on x carries (the
second term of eq. 7); the bound in ``pcrlb`` includes it, so even an efficient filter
sits slightly above the bound (docs/guidance.md quantifies it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from bridge.errors import BridgeError, ConfigError
from bridge.estimation.ranging import RangeSet, slant_jacobian, slant_range_m
from bridge.guidance.config import MissionConfig

Array = NDArray[np.float64]

# Measurements this close in time to the estimate count as taken at its time.
TIME_TOLERANCE_S = 1e-9


class EstimationError(BridgeError):
    """Root of the estimator's errors."""


class StaleMeasurement(EstimationError, ValueError):
    """A measurement older than the estimate: the caller must fuse in time order."""

    def __init__(self, t_s: float, estimate_t_s: float) -> None:
        self.t_s = t_s
        self.estimate_t_s = estimate_t_s
        super().__init__(
            f"measurement at t={t_s:.6f} s is older than the estimate at t={estimate_t_s:.6f} s "
            "(buffer measurements and fuse them in time order)"
        )


class MotionModel(Protocol):
    """A motion model x(t + dt) = f(x(t)) + w, w ~ N(0, Q)."""

    @property
    def dim(self) -> int: ...

    def propagate(self, mean: Array, dt_s: float) -> tuple[Array, Array, Array]:
        """(f(mean) (..., dim), its Jacobian F (..., dim, dim) or (dim, dim), Q (dim, dim))."""
        ...


class _Linear:
    """propagate() of a linear model from its transition(dt) = (F, Q)."""

    def transition(self, dt_s: float) -> tuple[Array, Array]:
        raise NotImplementedError

    def propagate(self, mean: Array, dt_s: float) -> tuple[Array, Array, Array]:
        f, q = self.transition(dt_s)
        # einsum, not a matrix product: BLAS rounds a (R, S) @ (S, S) product differently
        # for different R, and a run must not depend on its batch-mates (team_filter).
        return np.asarray(np.einsum("ij,...j->...i", f, mean)), f, q


@dataclass(frozen=True)
class StaticTarget(_Linear):
    """The paper's fixed target: state (north_m, east_m), F = I, Q = 0."""

    @property
    def dim(self) -> int:
        return 2

    def transition(self, dt_s: float) -> tuple[Array, Array]:
        return np.eye(2), np.zeros((2, 2))


@dataclass(frozen=True)
class ConstantVelocity(_Linear):
    """Nearly constant velocity: state (north_m, east_m, vn_m_s, ve_m_s), white
    acceleration of spectral density ``accel_psd_m2_s3``."""

    accel_psd_m2_s3: float = 0.01

    def __post_init__(self) -> None:
        if not np.isfinite(self.accel_psd_m2_s3) or self.accel_psd_m2_s3 < 0:
            raise ConfigError("accel_psd_m2_s3", self.accel_psd_m2_s3, "must be >= 0")

    @property
    def dim(self) -> int:
        return 4

    def transition(self, dt_s: float) -> tuple[Array, Array]:
        i2 = np.eye(2)
        f = np.block([[i2, dt_s * i2], [np.zeros((2, 2)), i2]])
        q = self.accel_psd_m2_s3
        qm = q * np.block(
            [[dt_s**3 / 3.0 * i2, dt_s**2 / 2.0 * i2], [dt_s**2 / 2.0 * i2, dt_s * i2]]
        )
        return f, qm


@dataclass(frozen=True)
class ConstantAcceleration(_Linear):
    """Nearly constant acceleration: state (north_m, east_m, vn_m_s, ve_m_s, an_m_s2,
    ae_m_s2), white jerk of spectral density ``jerk_psd_m2_s5``. A target turning at a
    constant rate has a rotating acceleration; its jerk (speed x rate^2) is small, so this
    model follows a turn that a constant-velocity model lags behind."""

    jerk_psd_m2_s5: float = 1e-4

    def __post_init__(self) -> None:
        if not np.isfinite(self.jerk_psd_m2_s5) or self.jerk_psd_m2_s5 < 0:
            raise ConfigError("jerk_psd_m2_s5", self.jerk_psd_m2_s5, "must be >= 0")

    @property
    def dim(self) -> int:
        return 6

    def transition(self, dt_s: float) -> tuple[Array, Array]:
        t = dt_s
        f1 = np.array([[1.0, t, t**2 / 2.0], [0.0, 1.0, t], [0.0, 0.0, 1.0]])
        q1 = self.jerk_psd_m2_s5 * np.array(
            [
                [t**5 / 20.0, t**4 / 8.0, t**3 / 6.0],
                [t**4 / 8.0, t**3 / 3.0, t**2 / 2.0],
                [t**3 / 6.0, t**2 / 2.0, t],
            ]
        )
        i2 = np.eye(2)
        return np.asarray(np.kron(f1, i2), dtype=np.float64), np.asarray(
            np.kron(q1, i2), dtype=np.float64
        )


@dataclass(frozen=True)
class CoordinatedTurn:
    """Nearly coordinated turn: state (north_m, east_m, vn_m_s, ve_m_s, turn_rad_s), the
    velocity turning at a constant rate (positive: north towards east), white acceleration
    of density ``accel_psd_m2_s3`` on the velocity and white noise of density
    ``turn_psd_rad2_s3`` on the rate. With theta = omega dt:

        v <- R(theta) v,   p <- p + dt [[s, -c], [c, s]] v,
        s = sin(theta) / theta,  c = (1 - cos(theta)) / theta   (-> 1 and 0 as theta -> 0)

    The Jacobian is taken by central differences (tested against the analytic one)."""

    accel_psd_m2_s3: float = 1e-4
    turn_psd_rad2_s3: float = 1e-8

    def __post_init__(self) -> None:
        for name in ("accel_psd_m2_s3", "turn_psd_rad2_s3"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ConfigError(name, v, "must be >= 0")

    @property
    def dim(self) -> int:
        return 5

    def _f(self, x: Array, dt_s: float) -> Array:
        vn, ve, w = x[..., 2], x[..., 3], x[..., 4]
        th = w * dt_s
        sn = np.sinc(th / np.pi)
        cs = 0.5 * th * np.sinc(th / (2.0 * np.pi)) ** 2
        ct, st = np.cos(th), np.sin(th)
        out = np.empty_like(x)
        out[..., 0] = x[..., 0] + dt_s * (sn * vn - cs * ve)
        out[..., 1] = x[..., 1] + dt_s * (cs * vn + sn * ve)
        out[..., 2] = ct * vn - st * ve
        out[..., 3] = st * vn + ct * ve
        out[..., 4] = w
        return out

    def propagate(self, mean: Array, dt_s: float) -> tuple[Array, Array, Array]:
        x = np.asarray(mean, dtype=np.float64)
        steps = np.array([1e-4, 1e-4, 1e-4, 1e-4, 1e-7])
        cols = []
        for i in range(5):
            d = np.zeros(5)
            d[i] = steps[i]
            cols.append((self._f(x + d, dt_s) - self._f(x - d, dt_s)) / (2.0 * steps[i]))
        jac = np.stack(cols, axis=-1)
        _, qcv = ConstantVelocity(self.accel_psd_m2_s3).transition(dt_s)
        q = np.zeros((5, 5))
        q[:4, :4] = qcv
        q[4, 4] = self.turn_psd_rad2_s3 * dt_s
        return self._f(x, dt_s), jac, q


MOTION_MODEL_NAMES = ("static", "cv", "ca", "ct")


def motion_model(
    name: str,
    accel_psd_m2_s3: float = 1e-4,
    turn_psd_rad2_s3: float = 1e-8,
    jerk_psd_m2_s5: float = 1e-4,
) -> MotionModel:
    """The filter's model by name: ``static``, ``cv`` (constant velocity), ``ca``
    (constant acceleration) or ``ct`` (coordinated turn), with its process noise."""
    if name == "static":
        return StaticTarget()
    if name == "ca":
        return ConstantAcceleration(jerk_psd_m2_s5)
    if name == "ct":
        return CoordinatedTurn(accel_psd_m2_s3, turn_psd_rad2_s3)
    if name == "cv":
        return ConstantVelocity(accel_psd_m2_s3)
    raise ConfigError("motion_model", name, f"use one of {', '.join(MOTION_MODEL_NAMES)}")


@dataclass(frozen=True)
class TargetEstimate:
    """Mean (..., S) and covariance (..., S, S) of the target state at ``t_s``."""

    t_s: float
    mean: Array
    cov: Array

    @property
    def position_ne_m(self) -> Array:
        return self.mean[..., :2]

    @property
    def velocity_ne_m_s(self) -> Array:
        if self.mean.shape[-1] < 4:
            return np.zeros_like(self.mean[..., :2])
        return self.mean[..., 2:4]

    @property
    def cov_ne_m2(self) -> Array:
        """The 2x2 position covariance (..., 2, 2)."""
        return self.cov[..., :2, :2]


def from_prior(
    mean_ne_m: Array,
    sigma_m: float,
    t_s: float,
    model: MotionModel,
    velocity_sigma_m_s: float = 3.0,
    accel_sigma_m_s2: float = 0.3,
    turn_sigma_rad_s: float = 0.1,
) -> TargetEstimate:
    """The prior: position N(mean, sigma^2 I); for a moving model velocity N(0, sv^2 I)
    (and acceleration N(0, sa^2 I), or turn rate N(0, sw^2))."""
    if not np.isfinite(sigma_m) or sigma_m <= 0:
        raise ConfigError("target_prior_sigma_m", sigma_m, "must be > 0")
    if model.dim == 4 and (not np.isfinite(velocity_sigma_m_s) or velocity_sigma_m_s <= 0):
        raise ConfigError("velocity_prior_sigma_m_s", velocity_sigma_m_s, "must be > 0")
    pos = np.asarray(mean_ne_m, dtype=np.float64)
    lead = pos.shape[:-1]
    var = [sigma_m**2] * 2 + [velocity_sigma_m_s**2] * 2
    var += [accel_sigma_m_s2**2] * 2 if model.dim == 6 else [turn_sigma_rad_s**2]
    var = var[: model.dim]
    mean = np.concatenate([pos, np.zeros((*lead, model.dim - 2))], axis=-1)
    cov = np.broadcast_to(np.diag(var), (*lead, model.dim, model.dim)).copy()
    return TargetEstimate(t_s=float(t_s), mean=mean, cov=cov)


def predict(est: TargetEstimate, t_s: float, model: MotionModel) -> TargetEstimate:
    """The estimate carried forward to ``t_s`` (>= its time) by the motion model."""
    dt = float(t_s) - est.t_s
    if dt < -TIME_TOLERANCE_S:
        raise StaleMeasurement(float(t_s), est.t_s)
    if dt <= TIME_TOLERANCE_S:
        return est
    mean, f, q = model.propagate(est.mean, dt)
    cov = f @ est.cov @ np.swapaxes(f, -1, -2) + q
    return TargetEstimate(t_s=float(t_s), mean=mean, cov=0.5 * (cov + np.swapaxes(cov, -1, -2)))


def expected_variance_m2(
    vehicle_ned_m: Array, est: TargetEstimate, cfg: MissionConfig
) -> tuple[Array, Array, Array]:
    """(R, h, H): eq. 4 averaged over the estimate (see the module docstring), the
    predicted slant ranges and their gradients (..., M, 2) at the estimate's position."""
    x = est.position_ne_m
    p = est.cov_ne_m2
    s = slant_range_m(vehicle_ned_m, x)
    g = slant_jacobian(vehicle_ned_m, x)
    spread = np.einsum("...mi,...ij,...mj->...m", g, p, g)
    # Second order: Hess h = (I - g g^T) / s, so E[h] = h + tr(Hess P) / 2 and h's own
    # spread gains tr(Hess P Hess P) / 2. These matter when a vehicle is inside the
    # estimate's uncertainty (s ~ sigma): there the linearised range is badly wrong.
    tr_p = p[..., 0, 0] + p[..., 1, 1]
    tr_hp = (tr_p[..., None] - spread) / s
    gpp_g = np.einsum("...mi,...ij,...jk,...mk->...m", g, p, p, g)
    tr_p2 = np.einsum("...ij,...ji->...", p, p)[..., None]
    tr_hphp = (tr_p2 - 2.0 * gpp_g + spread**2) / s**2
    mean_h = s + 0.5 * tr_hp
    r = cfg.b1 * ((cfg.radius_m - mean_h) ** 2 + spread) + cfg.sigma0_m2 + 0.5 * tr_hphp
    return np.asarray(r), mean_h, g


def update(est: TargetEstimate, ranges: RangeSet, cfg: MissionConfig) -> TargetEstimate:
    """Fuse ranges all taken at the estimate's time (joint, order-independent)."""
    return update_with_likelihood(est, ranges, cfg)[0]


def update_with_likelihood(
    est: TargetEstimate, ranges: RangeSet, cfg: MissionConfig
) -> tuple[TargetEstimate, Array, Array]:
    """``update``, the log-likelihood (...) of the measurements under the prediction,
    log N(z; E[h], S), S = H P H^T + diag(R), and the normalised innovation squared
    nu^T S^-1 nu (chi-square with M degrees of freedom for a consistent filter). By
    Woodbury: nu^T S^-1 nu = sum nu^2 / R - b^T P+ b (b the score) and
    log det S = sum log R + log det P - log det P+."""
    if ranges.t_s.size == 0:
        zero = np.zeros(est.mean.shape[:-1])
        return est, zero, zero
    if np.any(np.abs(ranges.t_s - est.t_s) > TIME_TOLERANCE_S):
        bad = float(ranges.t_s[np.argmax(np.abs(ranges.t_s - est.t_s))])
        raise EstimationError(
            f"update: measurement at t={bad:.6f} s, estimate at t={est.t_s:.6f} s "
            "(predict to the measurement time first, or use fuse)"
        )
    r, h, g = expected_variance_m2(ranges.vehicle_ned_m, est, cfg)
    nu = ranges.range_m - h
    info = np.linalg.inv(est.cov)
    w = g / r[..., None]
    info[..., :2, :2] += np.einsum("...mi,...mj->...ij", w, g)
    cov = np.linalg.inv(info)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    score = np.zeros_like(est.mean)
    score[..., :2] = np.einsum("...mi,...m->...i", w, nu)
    mean = est.mean + np.einsum("...ij,...j->...i", cov, score)
    quad = np.sum(nu**2 / r, axis=-1) - np.einsum("...i,...ij,...j->...", score, cov, score)
    logdet = np.sum(np.log(r), axis=-1) + np.linalg.slogdet(est.cov)[1] - np.linalg.slogdet(cov)[1]
    m = nu.shape[-1]
    loglik = -0.5 * (quad + logdet + m * np.log(2.0 * np.pi))
    return TargetEstimate(t_s=est.t_s, mean=mean, cov=cov), np.asarray(loglik), np.asarray(quad)


def fuse(
    est: TargetEstimate, ranges: RangeSet, model: MotionModel, cfg: MissionConfig
) -> TargetEstimate:
    """Fuse measurements spanning any times >= the estimate's, in time order."""
    if ranges.t_s.size and float(ranges.t_s.min()) < est.t_s - TIME_TOLERANCE_S:
        raise StaleMeasurement(float(ranges.t_s.min()), est.t_s)
    for t in np.unique(ranges.t_s):
        est = update(predict(est, float(t), model), ranges.select(ranges.t_s == t), cfg)
    return est


def nees(est: TargetEstimate, truth_ne_m: Array) -> Array:
    """Normalised estimation error squared of the position, e^T P_ne^-1 e, shape (...)."""
    e = np.asarray(truth_ne_m) - est.position_ne_m
    return np.asarray(
        np.einsum("...i,...i->...", e, np.linalg.solve(est.cov_ne_m2, e[..., None])[..., 0])
    )
