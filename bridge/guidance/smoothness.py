"""Smoothness metrics (system.md, "Smoothness metrics", contract names): how a team flies,
not only where it ends. Pure functions of sampled trajectories; the sweep computes them
from the simulated velocities, a flight from the velocities the autopilots report.

- ``reversals``: (vehicle, t) pairs where the horizontal velocity at t and at t + 1 s are
  both above 1 m/s and differ in direction by more than 120 deg, summed over the team.
- ``path_ratio``: horizontal path flown by the team from the start to T_conv (to the end
  if it never converged), over the sum of the straight-line distances of the
  assignment-optimal matching of starts to slots (T_lb's slot rotation).
- ``held_speed_m_s``: once the criteria (eta_D, radial and spacing error) first hold, the
  largest mean horizontal speed of any vehicle over the following 20 s (or to the end).
- ``settled``: the criteria held for 20 s continuously, with every vehicle's mean speed
  over those 20 s at most 0.1 m/s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from bridge.guidance.config import MissionConfig
from bridge.guidance.metrics import (
    ETA_D_MIN,
    RADIAL_ERROR_MAX,
    SPACING_ERROR_MAX_DEG,
    slots_ne_m,
    time_lower_bound_rotation,
)

Array = NDArray[np.float64]

REVERSAL_LAG_S = 1.0
REVERSAL_MIN_SPEED_M_S = 1.0
REVERSAL_ANGLE_DEG = 120.0
HOLD_WINDOW_S = 20.0
SETTLED_SPEED_M_S = 0.1


@dataclass(frozen=True)
class Smoothness:
    """The four contract metrics of one run."""

    reversals: int
    path_ratio: float
    held_speed_m_s: float | None  # None: the criteria never held
    settled: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def reversals(t_s: Array, vel_ne_m_s: Array) -> int:
    """Count of (vehicle, k) with |v(t_k)|, |v(t_k + 1 s)| > 1 m/s and an angle between
    them above 120 deg. t (T,) increasing; vel (T, N, 2). The later sample is the first
    one at or after t_k + 1 s."""
    return int(np.count_nonzero(reversal_mask(t_s, vel_ne_m_s)))


def reversal_mask(t_s: Array, vel_ne_m_s: Array) -> NDArray[np.bool_]:
    """(T, N): which (sample k, vehicle) start a reversal (``reversals`` counts them)."""
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(vel_ne_m_s, dtype=np.float64)
    later = np.searchsorted(t, t + REVERSAL_LAG_S - 1e-9)
    has = later < t.size
    a, b = v[has], v[later[has]]
    sa, sb = np.hypot(a[..., 0], a[..., 1]), np.hypot(b[..., 0], b[..., 1])
    out = np.zeros(v.shape[:2], dtype=bool)
    out[has] = reversed_pairs(a, sa, b, sb)
    return out


_COS_REVERSAL = math.cos(math.radians(REVERSAL_ANGLE_DEG))


def reversed_pairs(a: Array, sa: Array, b: Array, sb: Array) -> NDArray[np.bool_]:
    """Which velocity pairs (a, b), speeds sa, sb, are reversals: both faster than 1 m/s
    and cos(angle) = a.b / (|a||b|) below cos 120 deg (compared without dividing)."""
    dot = a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]
    fast = (sa > REVERSAL_MIN_SPEED_M_S) & (sb > REVERSAL_MIN_SPEED_M_S)
    return np.asarray(fast & (dot < _COS_REVERSAL * sa * sb))


def path_ratio(flown_m: float, best_m: float) -> float:
    """Path flown over the optimal matching's; 1 for a team already in its slots."""
    if best_m > 0:
        return flown_m / best_m
    return 1.0 if flown_m == 0 else math.inf


def optimal_matching_distance_m(q0_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> float:
    """Sum of straight-line distances of the min-sum matching of starts to the slots at
    T_lb's rotation."""
    n = q0_ne_m.shape[0]
    _, rotation = time_lower_bound_rotation(q0_ne_m, target_ne_m, cfg)
    slots = slots_ne_m(n, rotation, target_ne_m, cfg)
    if n == 1:
        r = float(np.hypot(*(q0_ne_m[0] - target_ne_m)))
        return abs(r - cfg.radius_m)
    cost = np.linalg.norm(q0_ne_m[:, None, :] - slots[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].sum())


def path_length_m(q_ne_m: Array) -> float:
    """Horizontal path of the whole team along q (T, N, 2)."""
    d = np.diff(q_ne_m, axis=0)
    return float(np.sum(np.hypot(d[..., 0], d[..., 1])))


def criteria_series(eta: Array, radial: Array, spacing_deg: Array) -> NDArray[np.bool_]:
    """Per sample: do eta_D, the radial and the spacing error meet the success rule?"""
    return np.asarray(
        (eta >= ETA_D_MIN) & (radial <= RADIAL_ERROR_MAX) & (spacing_deg <= SPACING_ERROR_MAX_DEG)
    )


def window_mean_speeds(t: Array, speed: Array) -> tuple[Array, NDArray[np.intp]]:
    """For every sample k: each vehicle's time-weighted mean speed over [t_k, t_k + 20 s]
    (or to the end), (T, N); and the index of the window's last sample, (T,)."""
    dt = np.diff(t)[:, None]
    cum = np.concatenate(
        [np.zeros((1, speed.shape[1])), np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt, axis=0)]
    )
    last = np.searchsorted(t, t + HOLD_WINDOW_S, side="right") - 1
    span = t[last] - t
    mean = np.where(
        (span > 0)[:, None],
        (cum[last] - cum) / np.where(span > 0, span, 1.0)[:, None],
        speed,
    )
    return np.asarray(mean), last


def hold_metrics(t_s: Array, speed_m_s: Array, ok: NDArray[np.bool_]) -> tuple[float | None, bool]:
    """(``held_speed_m_s``, ``settled``) from the team's horizontal speeds (T, N) and the
    criteria per sample (T,); held is None when the criteria never held."""
    t = np.asarray(t_s, dtype=np.float64)
    hits = np.flatnonzero(ok)
    if not hits.size:
        return None, False
    mean, last = window_mean_speeds(t, np.asarray(speed_m_s, dtype=np.float64))
    team_max = np.max(mean, axis=1)
    # A window starting at k: inside the data, the criteria at every sample of it.
    bad = np.concatenate([[0], np.cumsum(~np.asarray(ok, dtype=bool))])
    all_ok = bad[last + 1] - bad[: t.size] == 0
    inside = t[-1] - t >= HOLD_WINDOW_S
    settled = bool(np.any(inside & all_ok & (team_max <= SETTLED_SPEED_M_S)))
    return float(team_max[hits[0]]), settled


class StreamingSmoothness:
    """The four metrics for many runs at once, fed one step at a time (the batch keeps
    no trajectories): reversals by comparing each velocity with the one ``lag_steps``
    before it, the path flown as a running sum, the speeds for the hold metrics.

    ``feed(vel)`` takes the velocities (R, N, 2) over the step that ends at sample k+1;
    ``finish`` gives each run's ``Smoothness``. Equal to ``smoothness`` on the same
    samples (tested). The steps are kept ``block`` at a time and evaluated together: the
    same element-wise operations and last-axis reductions, and the running sum added in
    the same order, so the same numbers as one evaluation a step, at a fraction of the
    per-step Python cost (docs/benchmarks.md, "Per-step cost")."""

    def __init__(self, runs: int, n: int, steps: int, dt_s: float, block: int = 100) -> None:
        self.dt_s = dt_s
        self.lag = int(np.searchsorted(np.arange(steps + 2) * dt_s, REVERSAL_LAG_S - 1e-9))
        # The last ``lag`` velocities and speeds fed, oldest first.
        self._hist = np.zeros((0, runs, n, 2))
        self._hist_speed = np.zeros((0, runs, n))
        self._block = np.empty((block, runs, n, 2))
        self._used = 0
        self._k = 0  # steps fed, evaluated or not
        self.reversals = np.zeros(runs, dtype=np.int64)
        self.path_m = np.zeros((runs, steps + 1))
        self.speed = np.zeros((runs, steps + 1, n), dtype=np.float32)

    def feed(self, vel_ne_m_s: Array) -> None:
        self._block[self._used] = vel_ne_m_s
        self._used += 1
        self._k += 1
        if self._used == self._block.shape[0]:
            self._flush()

    def _flush(self) -> None:
        m = self._used
        if m == 0:
            return
        k0 = self._k - m
        vel = self._block[:m]
        sp = np.hypot(vel[..., 0], vel[..., 1])  # (m, R, N)
        self.speed[:, k0 : k0 + m] = sp.transpose(1, 0, 2)
        # path[k + 1] = path[k] + sum_i sp_i dt, one step after the other as before.
        steps = np.add.reduce(sp, axis=2) * self.dt_s  # (m, R)
        start = self.path_m[:, k0 : k0 + 1]
        self.path_m[:, k0 : k0 + m + 1] = np.cumsum(
            np.concatenate([start, steps.T], axis=1), axis=1
        )
        hist = np.concatenate([self._hist, vel])
        hist_speed = np.concatenate([self._hist_speed, sp])
        self._count_pairs(k0, hist, hist_speed, m)
        keep = hist.shape[0] - min(self.lag, hist.shape[0])
        self._hist, self._hist_speed = hist[keep:].copy(), hist_speed[keep:].copy()
        self._used = 0

    def _count_pairs(self, k0: int, hist: Array, hist_speed: Array, m: int) -> None:
        """Count the reversals between each of the ``m`` newest velocities of ``hist``
        (steps k0 .. k0 + m - 1) and the one ``lag`` steps before it, where there is one:
        both faster than 1 m/s and cos(angle) = a.b / (|a||b|) below cos 120 deg."""
        lag = self.lag
        if lag <= 0:
            return
        first = max(k0, lag)  # the first step with a velocity lag steps before it
        if first >= k0 + m:
            return
        base = k0 - (hist.shape[0] - m)  # the step of hist[0]
        new = slice(first - base, k0 + m - base)
        old = slice(first - lag - base, k0 + m - lag - base)
        pairs = reversed_pairs(hist[old], hist_speed[old], hist[new], hist_speed[new])
        self.reversals += np.add.reduce(pairs, axis=(0, 2), dtype=np.int64)

    def finish(
        self,
        t_s: Array,
        ok: NDArray[np.bool_],
        t_conv_s: Sequence[float | None],
        q0_ne_m: Array,
        target_ne_m: Array,
        cfg: MissionConfig,
    ) -> list[Smoothness]:
        """``ok`` (R, T) per run; T_conv, starts (R, N, 2) and targets (R, 2) per run.

        The last sample has no step after it: its velocity is the last step's, and the
        pair (T - 1 - lag, T - 1) is counted here, as ``reversals`` counts it."""
        self._flush()
        if self._k >= self.lag > 0:
            # Sample k's velocity is the last step's: one more pair, (k - lag, k).
            hist = np.concatenate([self._hist, self._hist[-1:]])
            hist_speed = np.concatenate([self._hist_speed, self._hist_speed[-1:]])
            self._count_pairs(self._k, hist, hist_speed, 1)
        out = []
        for r, tc in enumerate(t_conv_s):
            end = self._k if tc is None else int(np.searchsorted(t_s, tc, side="right")) - 1
            flown = float(self.path_m[r, max(min(end, self._k), 0)])
            best = optimal_matching_distance_m(q0_ne_m[r], target_ne_m[r], cfg)
            ratio = path_ratio(flown, best)
            # The speed of the last sample: the one of the step before it.
            speed = self.speed[r].astype(np.float64)
            speed[self._k] = speed[self._k - 1] if self._k else 0.0
            held, settled = hold_metrics(t_s, speed, ok[r])
            out.append(Smoothness(int(self.reversals[r]), ratio, held, settled))
        return out


def smoothness(
    t_s: Array,
    q_ne_m: Array,
    vel_ne_m_s: Array,
    ok: NDArray[np.bool_],
    t_conv_s: float | None,
    target_ne_m: Array,
    cfg: MissionConfig,
) -> Smoothness:
    """The four metrics of one run: t (T,), q and vel (T, N, 2), ``ok`` (T,) the criteria
    per sample (``criteria_series``), T_conv (None if it never converged)."""
    t = np.asarray(t_s, dtype=np.float64)
    q = np.asarray(q_ne_m, dtype=np.float64)
    v = np.asarray(vel_ne_m_s, dtype=np.float64)
    speed = np.hypot(v[..., 0], v[..., 1])
    end = t.size if t_conv_s is None else int(np.searchsorted(t, t_conv_s, side="right"))
    best = optimal_matching_distance_m(q[0], np.asarray(target_ne_m, dtype=np.float64), cfg)
    flown = path_length_m(q[: max(end, 1)])
    ratio = path_ratio(flown, best)
    held, settled = hold_metrics(t, speed, ok)
    return Smoothness(reversals(t, v), ratio, held, settled)
