"""The baselines of guidance.md Sec. 4, evaluated for a fully connected team.

B0 ("dnf"): the navigation function without the spacing term (kappa = 0), the
behaviour of the paper's refs [19, 20]: every point of the sweet-spot circle is a goal.

B1 ("fim"): gradient ascent on J_i = log det(sum_l F_l) + log G_i, the team's
D-optimality criterion plus the same collision function as a barrier, with a
per-vehicle Newton step size along the vehicle's own range:

    u_i = sat_{v_max}(grad_{q_i} J_i / (tau |d^2 log det / d r_i^2|))

A plain fixed gain fails from our starts: a vehicle 100 m outside the sweet spot
holds ~1e-4 of the team's information, so its gradient is ~1e-5 and it never
moves. Dividing by the radial curvature makes the radial step a Newton step (about
(r - b2) / tau near the circle, v_max far out), i.e. the same time constant tau as
the NF law. The bearing mode moves at |grad_t| / curvature_r: what the determinant
barely sees (paper, Sec. 1 and its ref [14]) is exactly what stays slow.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import info_weight, info_weight_dr, info_weight_drr
from bridge.guidance.vectors import clamp_norm

Array = NDArray[np.float64]

# Floor on the curvature (inflection points of alpha, and b1 = 1/2 where it vanishes
# at the sweet spot): the step then saturates at v_max.
_MIN_CURVATURE = 1e-12


def log_det_gradient(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """grad_{q_i} log det(sum_l F_l) for every i, shape (..., N, 2).

    With S = sum alpha, C = sum alpha z, z = exp(2 j beta), det = (S^2 - |C|^2)/4:
    d log det = (2 S dS - 2 Re(conj(C) dC)) / (S^2 - |C|^2),
    dS_i = alpha'_i u_r,  dC_i = alpha'_i z_i u_r + 2 j alpha_i z_i u_t / r_i.
    """
    d = q_ne_m - target_ne_m[..., None, :]
    r = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)
    u_r = d / r[..., None]
    u_t = np.stack([-u_r[..., 1], u_r[..., 0]], axis=-1)
    alpha = info_weight(r, cfg)
    alpha_r = info_weight_dr(r, cfg)
    z = (u_r[..., 0] + 1j * u_r[..., 1]) ** 2
    s = alpha.sum(axis=-1)
    c = (alpha * z).sum(axis=-1)
    w = np.conj(c)[..., None] * z
    det4 = np.maximum(s**2 - np.abs(c) ** 2, 1e-300)
    radial = 2.0 * s[..., None] * alpha_r - 2.0 * alpha_r * w.real
    tangential = 4.0 * alpha * w.imag / r
    g = radial[..., None] * u_r + tangential[..., None] * u_t
    return np.asarray(g / det4[..., None, None])


def log_obstacle_gradient(q_ne_m: Array, cfg: MissionConfig) -> Array:
    """grad_{q_i} log G_i = sum_j c'(t_ij) grad t_ij / c(t_ij), shape (..., N, 2).

    Inside the collision region (c = 0) the term is capped at the value it has at
    t = 1e-6 so it still points out.
    """
    n = q_ne_m.shape[-2]
    diff = q_ne_m[..., :, None, :] - q_ne_m[..., None, :, :]
    dist2 = np.sum(diff**2, axis=-1)
    delta2 = cfg.collision_radius_m**2
    span2 = cfg.sensing_radius_m**2 - delta2
    t = np.clip((dist2 - delta2) / span2, 1e-6, 1.0)
    c = 1.0 - (1.0 - t) ** 3
    dc = np.where(~np.eye(n, dtype=bool) & (t < 1.0), 3.0 * (1.0 - t) ** 2, 0.0)
    return np.asarray(np.sum((dc / c * (2.0 / span2))[..., None] * diff, axis=-2))


def log_det_radial_curvature(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """|d^2 log det / d r_i^2| for every i, shape (..., N).

    With D = S^2 - |C|^2: D_r = 2 alpha' (S - Re(conj(C) z)), D_rr = 2 alpha'' (S -
    Re(conj(C) z)) (the alpha'^2 terms cancel since |z| = 1), and
    d^2 log D / d r^2 = D_rr / D - (D_r / D)^2.
    """
    d = q_ne_m - target_ne_m[..., None, :]
    r = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)
    alpha = info_weight(r, cfg)
    z = (d[..., 0] + 1j * d[..., 1]) ** 2 / r**2
    s = alpha.sum(axis=-1)
    c = (alpha * z).sum(axis=-1)
    dmat = np.maximum(s**2 - np.abs(c) ** 2, 1e-300)[..., None]
    lever = s[..., None] - (np.conj(c)[..., None] * z).real
    d_r = 2.0 * info_weight_dr(r, cfg) * lever
    d_rr = 2.0 * info_weight_drr(r, cfg) * lever
    return np.asarray(np.abs(d_rr / dmat - (d_r / dmat) ** 2))


def fim_team_velocity(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """B1 commanded velocities (..., N, 2), saturated at v_max."""
    g = log_det_gradient(q_ne_m, target_ne_m, cfg) + log_obstacle_gradient(q_ne_m, cfg)
    h = np.maximum(log_det_radial_curvature(q_ne_m, target_ne_m, cfg), _MIN_CURVATURE)
    u = g / (cfg.tau_s * h)[..., None]
    return clamp_norm(u, cfg.max_speed_m_s)
