"""The shaped command: how the NF's descent direction becomes a velocity a lagging,
acceleration-limited multirotor can fly without dithering, zig-zag or collision.

Three parts, in the order they are applied (docs/guidance.md, "Shaped command", has
the measurements behind every choice):

1. ``metric_velocity`` (memoryless). The descent direction D_i = G grad gamma -
   (gamma / k) grad G is scaled into metres, w = (b2^2 / 8) D_i: near the goal, with the
   isotropic hinge weight eps = (d_N / b2)^2 (``MissionConfig.spacing_eps``),
   gamma ~ (4 / b2^2) (e_r^2 + kappa sum h^2), so w is the error still to go in metres.
   The goal's radial part is taken as G (r - b2) r_hat everywhere (its gradient form
   vanishes at the target, where a vehicle would stall).
   The spacing term's own push is taken along the circle only (its radial share
   dropped; ``MissionConfig.tangential_spacing``, which keeps the whole chord push for
   crowded slots): spacing is a matter of bearings, and the radial share only pushed a
   vehicle off the circle, into it when its neighbours were behind it.
   Its tangential part is stretched by beta_N = 1 / cos(theta_N / 2): a neighbour's
   spacing push acts along the chord, which meets the circle at theta_N / 2, and only
   its tangential share moves a vehicle along the circle. The speed follows w with a
   square-root profile, linear (|w| / tau) near the goal and braking at ``accel_m_s2``
   further out, saturated at v_max. Where the pushes balance, w -> 0 and the vehicle
   stops: the unit law kept flying at L / tau in whatever direction the residue had.
2. ``slew`` (state: the last command). The command changes by at most
   ``accel_m_s2`` dt per step. A reversal (two velocities 1 s apart, both above 1 m/s,
   more than 120 deg apart) needs a change of at least sqrt(3) m/s within 1 s, so with
   accel_m_s2 < sqrt(3) no vehicle that follows its command can reverse. (Sampled every
   h seconds, "1 s later" is up to 1 + h s later: the bound holds while
   accel_m_s2 (1 + h) < sqrt(3), h < 0.15 s at the default 1.5 m/s^2, i.e. telemetry at
   7 Hz or more.)
3. ``limit_closing`` (memoryless, last, overrides the slew). Towards every other vehicle
   or obstacle at distance d, the command's closing component is at most
   v_c(d) = a (sqrt(tau_r^2 + (d - delta_1) / a) - tau_r), a = ``accel_m_s2``,
   tau_r = ``response_s``: the speed v at which v tau_r (the vehicle's lag and the age
   of the positions) plus v^2 / (2 a) (braking) is half the room d - delta_1. Two
   vehicles that both obey it stop before delta_1 even flying straight at each other,
   and following the limit down never needs more than a (dv/dt = -a v / (v + a tau_r)).
   Only the closing part is cut; sliding past and moving apart are free.

Pure numpy, time passed in; shapes (..., 2) for one or many vehicles.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.guidance.config import MissionConfig, slot_angle_rad, slot_chord_m

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

#: A reversal needs |v(t + 1 s) - v(t)| >= sqrt(3) m/s (both > 1 m/s, > 120 deg apart).
REVERSAL_DELTA_V_M_S = math.sqrt(3.0)


#: ``x.sum(axis=...)`` without its Python wrapper (bridge.guidance.nf._sum).
_sum = np.add.reduce


def _norm(v: Array) -> Array:
    """|v| over the last axis, kept: what ``np.linalg.norm(v, axis=-1, keepdims=True)``
    computes for real arrays, to the bit, without its Python-level checks (this runs
    several times a step for every vehicle)."""
    return np.sqrt(_sum(v * v, axis=-1, keepdims=True))


def tangential_gain(n_team: int) -> float:
    """beta_N = 1 / cos(theta_N / 2): 2 for N = 3, 1.24 for 5, 1.08 for 8, 1 alone."""
    if n_team < 2:
        return 1.0
    return 1.0 / math.cos(slot_angle_rad(n_team) / 2.0)


def speed_profile(error_m: Array, cfg: MissionConfig) -> Array:
    """Speed for an error still to go: e / tau up to the knee e = a tau^2 (speed a tau),
    then sqrt(2 a (e - a tau^2 / 2)) (constant braking at a), at most v_max. C^1."""
    tau, a = cfg.tau_s, cfg.accel_m_s2
    knee = a * tau * tau
    e = np.asarray(error_m, dtype=np.float64)
    braking = np.sqrt(2.0 * a * np.maximum(e - 0.5 * knee, 0.0))
    return np.asarray(np.minimum(cfg.max_speed_m_s, np.where(e <= knee, e / tau, braking)))


def metric_velocity(
    descent: Array,
    obstacle: Array,
    own_ne_m: Array,
    target_ne_m: Array,
    n_team: int,
    cfg: MissionConfig,
    spacing_descent: Array | None = None,
) -> Array:
    """Part 1: the memoryless command (..., 2) from the descent direction D_i (..., 2)
    and the obstacle term G_i (...,). ``spacing_descent`` (..., 2), the spacing term's
    part of D_i: where ``cfg.tangential_spacing(n_team)``, its radial share is taken out,
    so that the spacing term moves a vehicle along the circle only."""
    b2 = cfg.radius_m
    rel = np.asarray(own_ne_m, dtype=np.float64) - target_ne_m
    r = _norm(rel)
    radial = rel / np.where(r > 0.0, r, 1.0)
    descent = np.asarray(descent, dtype=np.float64)
    if spacing_descent is not None and cfg.tangential_spacing(n_team):
        descent = descent - _sum(spacing_descent * radial, axis=-1, keepdims=True) * radial
    # The goal's radial part of D, G grad rho^2 = G (4 rho / b2^2) (q - x), in metres is
    # G rho r / 2: r - b2 near the circle, but -r / 2 -> 0 towards the target, where a
    # vehicle would stall (N = 6: the centre is d_N from every slot, so no hinge pushes
    # it out either). It is replaced by G (r - b2) r_hat, the same sign everywhere.
    g = np.asarray(obstacle, dtype=np.float64)[..., None]
    rho = (r * r - b2 * b2) / (b2 * b2)
    goal_radial = g * (4.0 * rho / (b2 * b2)) * rel
    w = (b2 * b2 / 8.0) * (descent - goal_radial)
    w = w + g * (r - b2) * radial
    w_r = _sum(w * radial, axis=-1, keepdims=True) * radial
    w = w_r + tangential_gain(n_team) * (w - w_r)
    e = _norm(w)
    # Rescale before squaring: components near 1e-160 (a pair at one point) underflow.
    big = np.maximum.reduce(np.abs(w), axis=-1, keepdims=True)
    unit = w / np.where(big > 0.0, big, 1.0)
    n = _norm(unit)
    unit = unit / np.where(n > 0.0, n, 1.0)
    return np.asarray(-unit * speed_profile(e, cfg))


def closing_speed_limit(distance_m: Array, cfg: MissionConfig) -> Array:
    """v_c(d): the largest closing speed one vehicle may have towards another at d."""
    a, tau_r = cfg.accel_m_s2, cfg.response_s
    room = np.maximum(np.asarray(distance_m, dtype=np.float64) - cfg.collision_radius_m, 0.0)
    return np.asarray(a * (np.sqrt(tau_r * tau_r + room / a) - tau_r))


def reach_m(n_team: int, cfg: MissionConfig) -> float:
    """How far another vehicle can be and still change this one's command: the largest of
    R_s (the obstacle term is 1 beyond it), the slot chord d_N (the spacing term is 0
    beyond it) and the distance where the closing-speed limit reaches v_max (beyond it no
    command can exceed it: d = delta_1 + v^2 / a + 2 v tau_r, from v_c(d) = v). A peer
    farther than this plays no part in the step but for being counted in N. Unbounded for
    a team of two, whose spacing term pulls the pair towards d_N from any distance."""
    if n_team == 2:
        return math.inf
    v, a = cfg.max_speed_m_s, cfg.accel_m_s2
    closing = cfg.collision_radius_m + v * v / a + 2.0 * v * cfg.response_s
    chord = slot_chord_m(n_team, cfg.radius_m) if n_team >= 3 else 0.0
    return max(cfg.sensing_radius_m, chord, closing)


def limit_closing(
    u: Array, own_ne_m: Array, others_ne_m: Array, valid: Mask, cfg: MissionConfig
) -> Array:
    """Part 3: u (..., 2) with its closing component towards every valid other
    (others (..., M, 2), valid (..., M)) cut to v_c(d).

    Each other's excess is removed along its line of sight in turn; removing one can
    add closing speed towards another, so a final uniform scaling (which lowers every
    positive closing component in proportion) makes every limit hold at once.
    """
    out = np.array(u, dtype=np.float64, copy=True)
    los = np.asarray(others_ne_m, dtype=np.float64) - np.asarray(own_ne_m)[..., None, :]
    d = np.sqrt(_sum(los * los, axis=-1))
    los = los / np.where(d > 0.0, d, 1.0)[..., None]
    ok = np.asarray(valid, dtype=bool) & (d > 0.0)
    # No limit (inf) towards an entry that is not a valid other: max(c - inf, 0) is 0.
    limit = np.where(ok, closing_speed_limit(d, cfg), np.inf)
    # |out| never grows below (each pass removes part of its component along one line of
    # sight), so an other whose limit is above |u| for every vehicle cannot bind: its pass
    # would subtract zero, and it is skipped. Most steps of a team near its slots skip
    # every pass (the final scaling then changes nothing either).
    speed = np.sqrt(_sum(out * out, axis=-1))
    binds = limit <= (speed * (1.0 + 1e-9))[..., None]
    passes = np.flatnonzero(binds.any(axis=tuple(range(binds.ndim - 1))))
    if passes.size == 0:
        return out
    for j in passes:
        los_j = los[..., j, :]
        excess = np.maximum(_sum(out * los_j, axis=-1) - limit[..., j], 0.0)
        out = out - excess[..., None] * los_j
    closing = _sum(out[..., None, :] * los, axis=-1)
    over = closing > limit
    ratio = np.where(over, limit / np.where(over, closing, 1.0), 1.0)
    return np.asarray(out * np.minimum.reduce(ratio, axis=-1, initial=1.0)[..., None])


def team_others(q_ne_m: Array) -> tuple[Array, Mask]:
    """A fully connected team (..., N, 2): for every vehicle, every position (a view,
    (..., N, N, 2)) and which of them are others ((N, N), False on the diagonal)."""
    n = q_ne_m.shape[-2]
    others = np.broadcast_to(q_ne_m[..., None, :, :], (*q_ne_m.shape[:-1], n, 2))
    return np.asarray(others), _not_self(n)


@functools.lru_cache(maxsize=64)
def _not_self(n: int) -> Mask:
    """~eye(n), read-only: shared by every call for a team of n."""
    mask = ~np.eye(n, dtype=bool)
    mask.flags.writeable = False
    return mask


def slew(previous: Array, desired: Array, dt_s: float, cfg: MissionConfig) -> Array:
    """Part 2: move from the previous command towards the desired one by at most a dt."""
    prev = np.asarray(previous, dtype=np.float64)
    step = np.asarray(desired, dtype=np.float64) - prev
    size = _norm(step)
    room = cfg.accel_m_s2 * max(float(dt_s), 0.0)
    return np.asarray(prev + step * np.minimum(1.0, room / np.where(size > 0.0, size, 1.0)))


@dataclass
class CommandShaper:
    """Parts 2 and 3 with their one piece of state, the last command sent (..., 2).

    ``step`` is called once per guidance step with the desired (part 1) command, the
    positions the vehicle is flown on, and the time since the previous step. ``reset``
    when the command is not the guidance's (take-off, hold, a stale position), so the
    next guidance command starts from what the vehicle was last told.
    """

    cfg: MissionConfig
    last: Array | None = None

    def reset(self, command: Array | None = None) -> None:
        self.last = None if command is None else np.array(command, dtype=np.float64)

    def step(
        self, desired: Array, own_ne_m: Array, others_ne_m: Array, valid: Mask, dt_s: float
    ) -> Array:
        desired = np.asarray(desired, dtype=np.float64)
        prev = np.zeros_like(desired) if self.last is None else self.last
        if prev.shape != desired.shape:
            prev = np.zeros_like(desired)
        cmd = limit_closing(slew(prev, desired, dt_s, self.cfg), own_ne_m, others_ne_m, valid,
                            self.cfg)  # fmt: skip
        self.last = cmd
        return cmd

    def step_team(self, desired: Array, q_ne_m: Array, dt_s: float) -> Array:
        """``step`` for a fully connected team (..., N, 2): each avoids all the others."""
        others, valid = team_others(q_ne_m)
        return self.step(desired, q_ne_m, others, valid, dt_s)
