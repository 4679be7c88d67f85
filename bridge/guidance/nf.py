"""Decentralized navigation function with a team-size-dependent spacing term.

Reconstruction of the paper's Sec. 3 (missing from our excerpt) after its refs
[19, 20]; the formulation and its notation are guidance.md Sec. 3:

    phi_i   = gamma_i / (gamma_i^k + G_i)^(1/k)                      (NF)
    gamma_i = ((r_i^2 - b2^2) / b2^2)^2 + kappa sum_j s(d_ij)        (goal)
    s(d)    = u^p + eps u^2, u = (d_N^2 - d^2) / d_N^2, for d < d_N, else 0   (N >= 3)
    s(d)    = ((d_N^2 - d^2) / d_N^2)^2                              (N = 2, two-sided)
    G_i     = prod_j c(d_ij),  c = 1 - (1 - t)^3,
              t = clip((d^2 - delta_1^2) / (R_s^2 - delta_1^2), 0, 1)  (obstacle)

d_N = 2 b2 sin(theta_N / 2) is the chord between adjacent D-optimal slots and
depends on the number of neighbours (the paper's modification). phi_i is 0
exactly at evenly spaced sweet-spot configurations and 1 on the collision boundary.

Gradient (q_i only; the others are constants for vehicle i):

    grad phi_i = (gamma^k + G)^(-1/k - 1) (G grad gamma - (gamma / k) grad G)

The positive prefactor does not change the direction, so the control law uses the
bracket D_i = G grad gamma - (gamma/k) grad G directly; far from the goal phi is
flat near 1 and the prefactor alone would underflow the raw gradient.

Control law. The default (``law = "shaped"``) is ``shaping.py``'s: D_i scaled into
metres, its tangential part stretched, a square-root speed profile, then an
acceleration limit and a closing-speed limit. The first law (``law = "unit"``, kept
for comparison; guidance.md Sec. 3 suggests speed v_max min(1, phi / phi_eps)):

    u_i = -D_i / |D_i| * min(v_max, L_i / tau)
    L_i = sqrt((r_i - b2)^2 + kappa sum_j h(d_ij)^2),   h = max(0, d_N - d) (N >= 3),
                                                     h = d_N - d          (N = 2)

p = 3 (``spacing_power``) is the reference hinge; the square term (eps,
``MissionConfig.spacing_eps``: (d_N / b2)^2 by default, 0.1 with the unit law) keeps
the spacing gradient linear in the error close to the goal. Without it the spacing
gradient vanishes like the square of the error while the radial one is
linear, so centimetres of position quantisation or noise in r_i outweigh a metre of
spacing error in the direction D_i and the last degree of spacing takes tens of seconds
in flight (docs/guidance.md has the measurements). Far from the goal u^3 dominates, so
crowded teams still squeeze onto the circle as with the pure cubic.

L_i is the distance still to go, in metres. Near the goal phi grows like the cube
of the spacing error, so phi-scheduled speed makes the last metres crawl (the
prototype still had 3.5 deg of gap error after 400 s); L_i / tau gives exponential
convergence with time constant tau instead. docs/guidance.md has the measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.guidance.config import MissionConfig, slot_chord_m
from bridge.guidance.shaping import metric_velocity, team_others

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class NFField:
    """The navigation function and its derivatives, one entry per evaluated vehicle.

    Shapes: ``phi``, ``gamma``, ``obstacle``, ``goal_distance_m``: (...,);
    ``grad_phi``, ``descent``, ``spacing_descent``: (..., 2). ``descent`` is D_i, a
    positive multiple of grad phi_i that does not underflow; ``spacing_descent`` is the
    spacing term's part of it, G_i kappa grad sum_j s_ij (zero for N = 1 or kappa = 0).
    """

    phi: Array
    gamma: Array
    obstacle: Array
    grad_phi: Array
    descent: Array
    goal_distance_m: Array
    spacing_descent: Array


#: ``x.sum(axis=...)`` is this reduction behind a Python wrapper; called directly, the
#: same numbers without the wrapper's cost, which counts on arrays of a few elements
#: (every guidance step of the bridge and of every batch step).
_sum = np.add.reduce


def _exclusive_product(c: Array) -> Array:
    """prod_{l != j} c_l along the last axis, without dividing (c may be 0)."""
    ones = np.ones_like(c[..., :1])
    before = np.cumprod(np.concatenate([ones, c[..., :-1]], axis=-1), axis=-1)
    after = np.cumprod(np.concatenate([ones, c[..., :0:-1]], axis=-1), axis=-1)[..., ::-1]
    return np.asarray(before * after)


def field(
    own_ne_m: Array,
    others_ne_m: Array,
    valid: Mask,
    target_ne_m: Array,
    n_team: int,
    cfg: MissionConfig,
    spacing: Mask | None = None,
) -> NFField:
    """Evaluate phi_i and its gradient for one or many vehicles at once.

    own_ne_m: (..., 2); others_ne_m: (..., M, 2); valid: (..., M) marks which of
    the M entries are real neighbours (False for padding or the vehicle itself);
    target_ne_m broadcasts against own_ne_m. n_team sets the spacing parameter.
    spacing: (..., M), default ``valid``: which valid entries are team members that
    take part in the spacing term. A valid entry outside it is an obstacle only (it
    enters G_i, not gamma_i): a peer that fell silent, along the path it may have flown.
    """
    team = valid if spacing is None else valid & spacing
    b2 = cfg.radius_m
    d_t = own_ne_m - target_ne_m
    r2 = _sum(d_t**2, axis=-1)
    rho = (r2 - b2**2) / b2**2
    gamma = rho**2
    grad_gamma = (4.0 * rho / b2**2)[..., None] * d_t
    radial_err = np.sqrt(r2) - b2
    hinge2 = np.zeros_like(r2)
    grad_spacing = np.zeros_like(grad_gamma)

    diff = own_ne_m[..., None, :] - others_ne_m  # q_i - q_j, (..., M, 2)
    dist2 = _sum(diff**2, axis=-1)

    if n_team >= 2 and cfg.kappa > 0.0:
        dn = slot_chord_m(n_team, b2)
        dn2 = dn**2
        u = (dn2 - dist2) / dn2
        if n_team == 2:
            u = np.where(team, u, 0.0)
            s, ds_du = u**2, 2.0 * u
            h = np.where(team, dn - np.sqrt(dist2), 0.0)
        else:
            u = np.where(team & (u > 0.0), u, 0.0)
            p, eps = cfg.spacing_power, cfg.spacing_eps(n_team)
            s, ds_du = u**p + eps * u**2, p * u ** (p - 1) + 2.0 * eps * u
            h = np.where(team, np.maximum(dn - np.sqrt(dist2), 0.0), 0.0)
        gamma = gamma + cfg.kappa * _sum(s, axis=-1)
        # du/dq_i = -2 (q_i - q_j) / d_N^2
        grad_spacing = cfg.kappa * _sum((ds_du * (-2.0 / dn2))[..., None] * diff, axis=-2)
        grad_gamma = grad_gamma + grad_spacing
        hinge2 = cfg.kappa * _sum(h**2, axis=-1)

    delta2 = cfg.collision_radius_m**2
    span2 = cfg.sensing_radius_m**2 - delta2
    t = np.clip((dist2 - delta2) / span2, 0.0, 1.0)
    c = np.where(valid, 1.0 - (1.0 - t) ** 3, 1.0)
    # One-sided derivative 3 at t <= 0 so a vehicle inside the collision region is
    # still pushed out rather than left with a zero gradient.
    dc_dt = np.where(valid & (t < 1.0), 3.0 * (1.0 - t) ** 2, 0.0)
    obstacle = np.multiply.reduce(c, axis=-1)
    grad_obstacle = _sum((_exclusive_product(c) * dc_dt * (2.0 / span2))[..., None] * diff, axis=-2)

    k = cfg.k
    denom = gamma**k + obstacle
    safe = np.maximum(denom, 1e-300)
    phi = np.where(denom > 0.0, gamma / safe ** (1.0 / k), 1.0)
    descent = obstacle[..., None] * grad_gamma - (gamma / k)[..., None] * grad_obstacle
    grad_phi = (safe ** (-1.0 / k - 1.0))[..., None] * descent
    goal = np.sqrt(radial_err**2 + hinge2)
    return NFField(
        phi=np.asarray(phi),
        gamma=np.asarray(gamma),
        obstacle=np.asarray(obstacle),
        grad_phi=np.asarray(grad_phi),
        descent=np.asarray(descent),
        goal_distance_m=np.asarray(goal),
        spacing_descent=np.asarray(obstacle[..., None] * grad_spacing),
    )


def speed_scheduled(direction: Array, goal_distance_m: Array, cfg: MissionConfig) -> Array:
    """u = -direction / |direction| * min(v_max, L / tau); zero where direction is zero."""
    norm = np.linalg.norm(direction, axis=-1)
    speed = np.minimum(cfg.max_speed_m_s, goal_distance_m / cfg.tau_s)
    scale = np.where(norm > 0.0, speed / np.where(norm > 0.0, norm, 1.0), 0.0)
    u = -direction * scale[..., None]
    tiny = norm < 1e-150
    if np.any(tiny & np.any(direction != 0.0, axis=-1)):
        # Components near 1e-160 (a pair at one point) square to denormals: the norm is
        # then inexact or 0 and |u| exceeded v_max (hypothesis found it). Rescale first.
        big = np.max(np.abs(direction), axis=-1, keepdims=True)
        d = direction / np.where(big > 0.0, big, 1.0)
        n = np.linalg.norm(d, axis=-1)
        u_tiny = -d * np.where(n > 0.0, speed / np.where(n > 0.0, n, 1.0), 0.0)[..., None]
        u = np.where(tiny[..., None], u_tiny, u)
    return np.asarray(u)


def team_field(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> NFField:
    """Every vehicle's field when each sees all the others (fully connected team).

    q_ne_m: (..., N, 2); target_ne_m: (..., 2). Results have shape (..., N[, 2]).
    """
    others, valid = team_others(q_ne_m)
    return field(q_ne_m, others, valid, target_ne_m[..., None, :], q_ne_m.shape[-2], cfg)


def command(
    f: NFField, own_ne_m: Array, target_ne_m: Array, n_team: int, cfg: MissionConfig
) -> Array:
    """The memoryless velocity of ``cfg.law`` from a field: the shaped law's metric
    velocity (``shaping.metric_velocity``; its slew and closing-speed limit are
    ``shaping.CommandShaper``'s), or the unit law's -D/|D| min(v_max, L / tau)."""
    if cfg.law == "unit":
        return speed_scheduled(f.descent, f.goal_distance_m, cfg)
    return metric_velocity(
        f.descent, f.obstacle, own_ne_m, target_ne_m, n_team, cfg, f.spacing_descent
    )


def team_velocity(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """Memoryless commanded velocities (..., N, 2) of a fully connected team."""
    f = team_field(q_ne_m, target_ne_m, cfg)
    return command(f, q_ne_m, np.asarray(target_ne_m)[..., None, :], q_ne_m.shape[-2], cfg)


@dataclass(frozen=True)
class NFStep:
    """One vehicle's guidance output for one step (what the daemon commands and logs)."""

    vel_ne_m_s: Array
    phi: float
    grad_phi: Array
    n_team: int
    spacing_chord_m: float
    goal_distance_m: float


def nf_step(
    own_ne_m: Array,
    neighbours_ne_m: Array,
    target_ne_m: Array,
    cfg: MissionConfig,
    obstacles_ne_m: Array | None = None,
) -> NFStep:
    """The decentralized law for one vehicle: its position, the neighbours it hears.

    own_ne_m: (2,); neighbours_ne_m: (M, 2), M >= 0; target_ne_m: (2,). The team
    size used for the spacing parameter is M + 1, so it adapts when peers come and go.
    obstacles_ne_m: (K, 2), K >= 0: positions to avoid that are not team members (peers
    that fell silent, where they were last heard); they enter only the collision term.
    """
    own = np.asarray(own_ne_m, dtype=np.float64).reshape(2)
    nbrs = np.asarray(neighbours_ne_m, dtype=np.float64).reshape(-1, 2)
    target = np.asarray(target_ne_m, dtype=np.float64).reshape(2)
    obs = np.zeros((0, 2)) if obstacles_ne_m is None else np.asarray(obstacles_ne_m)
    obs = obs.astype(np.float64).reshape(-1, 2)
    n_team = nbrs.shape[0] + 1
    others = np.concatenate([nbrs, obs])
    valid = np.ones(others.shape[0], dtype=bool)
    team = np.arange(others.shape[0]) < nbrs.shape[0]
    f = field(own, others, valid, target, n_team, cfg, spacing=team)
    vel = command(f, own, target, n_team, cfg)
    return NFStep(
        vel_ne_m_s=vel,
        phi=float(f.phi),
        grad_phi=f.grad_phi,
        n_team=n_team,
        spacing_chord_m=slot_chord_m(n_team, cfg.radius_m),
        goal_distance_m=float(f.goal_distance_m),
    )
