"""Range-only sensing model and Fisher information (paper Sec. 2.2, guidance.md Sec. 2).

All functions take positions as arrays whose last axis is (north_m, east_m) and
broadcast over any leading axes (runs, time samples). Vehicles are on axis -2.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bridge.guidance.config import MissionConfig

Array = NDArray[np.float64]


def range_variance_m2(r_m: Array, cfg: MissionConfig) -> Array:
    """sigma_i = b1 (b2 - r_i)^2 + sigma0 (eq. 4 plus the variance floor sigma0)."""
    return cfg.b1 * (cfg.radius_m - r_m) ** 2 + cfg.sigma0_m2


def info_weight(r_m: Array, cfg: MissionConfig) -> Array:
    """alpha_i, the scalar weight of F_i = alpha_i u_i u_i^T (eq. 8).

    From F_i = grad h grad h^T / sigma + grad sigma grad sigma^T / (2 sigma^2), with
    grad sigma = 2 b1 (r - b2) u: alpha = 1/sigma + 2 b1^2 (r - b2)^2 / sigma^2.
    The paper prints 1/(2 sigma) in (7) and a factor 1 in alpha; see docs/guidance.md.
    """
    sigma = range_variance_m2(r_m, cfg)
    return 1.0 / sigma + 2.0 * cfg.b1**2 * (r_m - cfg.radius_m) ** 2 / sigma**2


def info_weight_dr(r_m: Array, cfg: MissionConfig) -> Array:
    """d alpha / d r, analytic."""
    e = r_m - cfg.radius_m
    sigma = cfg.b1 * e**2 + cfg.sigma0_m2
    ds = 2.0 * cfg.b1 * e
    # alpha = 1/s + 2 b1^2 e^2 / s^2
    return -ds / sigma**2 + 4.0 * cfg.b1**2 * e / sigma**2 - 4.0 * cfg.b1**2 * e**2 * ds / sigma**3


def info_weight_drr(r_m: Array, cfg: MissionConfig) -> Array:
    """d^2 alpha / d r^2, analytic, via x = (r - b2)^2 and A(x) = (s0 + c x) / (s0 + b1 x)^2,
    c = b1 + 2 b1^2: alpha'' = 2 A'(x) + 4 (r - b2)^2 A''(x)."""
    e = r_m - cfg.radius_m
    x = e**2
    b1, s0 = cfg.b1, cfg.sigma0_m2
    c = b1 + 2.0 * b1**2
    sigma = s0 + b1 * x
    numer = s0 * (c - 2.0 * b1) - b1 * c * x
    a_x = numer / sigma**3
    a_xx = (-b1 * c * sigma - 3.0 * b1 * numer) / sigma**4
    return 2.0 * a_x + 4.0 * x * a_xx


def bearings_rad(q_ne_m: Array, target_ne_m: Array) -> Array:
    """beta_i: bearing of vehicle i seen from the target, atan2(east, north)."""
    d = q_ne_m - target_ne_m[..., None, :]
    return np.arctan2(d[..., 1], d[..., 0])


def ranges_m(q_ne_m: Array, target_ne_m: Array) -> Array:
    """r_i = ||q_i - x_hat||."""
    d = q_ne_m - target_ne_m[..., None, :]
    return np.hypot(d[..., 0], d[..., 1])


def vehicle_fim(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """F_i for every vehicle, shape (..., N, 2, 2) (eq. 7-8)."""
    d = q_ne_m - target_ne_m[..., None, :]
    r = np.hypot(d[..., 0], d[..., 1])
    u = d / np.maximum(r, 1e-12)[..., None]
    alpha = info_weight(r, cfg)
    return alpha[..., None, None] * u[..., :, None] * u[..., None, :]


def team_fim(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """S^-1 = sum_i F_i, shape (..., 2, 2) (eq. 6)."""
    return vehicle_fim(q_ne_m, target_ne_m, cfg).sum(axis=-3)


def info_moments(
    q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig
) -> tuple[Array, NDArray[np.complex128]]:
    """(S, C) with S = sum alpha_i and C = sum alpha_i exp(2 j beta_i).

    det(sum F_i) = (S^2 - |C|^2) / 4, equivalent to eq. (9).
    """
    d = q_ne_m - target_ne_m[..., None, :]
    r = np.hypot(d[..., 0], d[..., 1])
    alpha = info_weight(r, cfg)
    # exp(2 j beta) from the unit vector without trigonometry: (n + j e)^2 / r^2.
    z = (d[..., 0] + 1j * d[..., 1]) ** 2 / np.maximum(r, 1e-12) ** 2
    return alpha.sum(axis=-1), (alpha * z).sum(axis=-1)


def fim_det(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """det(sum_i F_i) (eq. 9), via the moments so it is exact for any N."""
    s, c = info_moments(q_ne_m, target_ne_m, cfg)
    return np.asarray((s**2 - np.abs(c) ** 2) / 4.0)


def fim_det_pairs(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """Right-hand side of eq. (9): 1/2 sum_{i,j} alpha_i alpha_j sin^2(beta_i - beta_j)."""
    r = ranges_m(q_ne_m, target_ne_m)
    alpha = info_weight(r, cfg)
    beta = bearings_rad(q_ne_m, target_ne_m)
    diff = beta[..., :, None] - beta[..., None, :]
    w = alpha[..., :, None] * alpha[..., None, :]
    return np.asarray(0.5 * (w * np.sin(diff) ** 2).sum(axis=(-2, -1)))


def eta_d(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """Bearing efficiency eta_D = 4 det(sum F) / (sum alpha)^2 = 1 - |C|^2 / S^2, in [0, 1]."""
    s, c = info_moments(q_ne_m, target_ne_m, cfg)
    return np.asarray(np.clip(1.0 - np.abs(c) ** 2 / s**2, 0.0, 1.0))


def det_optimal(n: int, cfg: MissionConfig) -> float:
    """det_opt = (N alpha(b2))^2 / 4: every vehicle on the sweet spot, D-optimal bearings."""
    a = float(info_weight(np.asarray(cfg.radius_m), cfg))
    return (n * a) ** 2 / 4.0


def info_ratio(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """det(sum F_i) / det_opt, in [0, 1] for b1 <= 1/2."""
    n = q_ne_m.shape[-2]
    return np.asarray(fim_det(q_ne_m, target_ne_m, cfg) / det_optimal(n, cfg))
