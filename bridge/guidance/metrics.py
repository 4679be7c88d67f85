"""Mission metrics (guidance.md Sec. 5): the one definition the sweep, the SITL
harness and log analysis all use.

Sample-wise functions take positions (..., N, 2) and broadcast over leading axes;
``summarize`` turns the per-sample series of one run into its ``RunMetrics``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from bridge.guidance.config import MissionConfig, slot_angle_rad
from bridge.guidance.fisher import bearings_rad, eta_d, info_ratio, ranges_m

Array = NDArray[np.float64]

# Convergence thresholds of guidance.md Sec. 5 and the sweep's success rule.
ETA_D_MIN = 0.999
RADIAL_ERROR_MAX = 0.01
SPACING_ERROR_MAX_DEG = 1.0


def radial_error(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """max_i |r_i - b2| / b2, shape (...)."""
    return np.asarray(
        np.abs(ranges_m(q_ne_m, target_ne_m) - cfg.radius_m).max(axis=-1) / cfg.radius_m
    )


@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The (i, j), i < j, of a team of n (read-only: shared between calls)."""
    iu, ju = np.triu_indices(n, k=1)
    iu.flags.writeable = False
    ju.flags.writeable = False
    return iu, ju


def min_pair_distance_m(q_ne_m: Array) -> Array:
    """Smallest distance between any two vehicles, shape (...); inf for N = 1."""
    n = q_ne_m.shape[-2]
    if n < 2:
        return np.full(q_ne_m.shape[:-2], np.inf)
    iu, ju = _pairs(n)
    d = q_ne_m[..., iu, :] - q_ne_m[..., ju, :]
    return np.asarray(np.hypot(d[..., 0], d[..., 1]).min(axis=-1))


def spacing_error_deg(q_ne_m: Array, target_ne_m: Array) -> Array:
    """N >= 3: max over adjacent bearing gaps of |gap - 360/N|; N = 2: |separation - 90|.

    Shape (...); 0 for N = 1 (any bearing is optimal).
    """
    n = q_ne_m.shape[-2]
    if n < 2:
        return np.zeros(q_ne_m.shape[:-2])
    beta = np.degrees(bearings_rad(q_ne_m, target_ne_m))
    if n == 2:
        sep = np.abs(beta[..., 0] - beta[..., 1]) % 360.0
        sep = np.minimum(sep, 360.0 - sep)
        return np.asarray(np.abs(sep - 90.0))
    b = np.sort(beta, axis=-1)
    gaps = np.diff(np.concatenate([b, b[..., :1] + 360.0], axis=-1), axis=-1)
    return np.asarray(np.abs(gaps - 360.0 / n).max(axis=-1))


def slots_ne_m(n: int, rotation_rad: float, target_ne_m: Array, cfg: MissionConfig) -> Array:
    """The N D-optimal slots on the sweet spot, first one at ``rotation_rad``."""
    beta = rotation_rad + slot_angle_rad(n) * np.arange(n)
    return np.asarray(target_ne_m + cfg.radius_m * np.stack([np.cos(beta), np.sin(beta)], axis=-1))


def _bottleneck(cost: Array) -> float:
    """min over assignments of the max assigned cost (exact, by threshold search)."""
    values = np.unique(cost)
    lo, hi = 0, len(values) - 1
    while lo < hi:
        mid = (lo + hi) // 2
        # A perfect matching using only entries <= threshold exists iff the
        # min-sum assignment on the 0/1 "too expensive" matrix costs nothing.
        over = (cost > values[mid]).astype(np.float64)
        rows, cols = linear_sum_assignment(over)
        if over[rows, cols].sum() == 0:
            hi = mid
        else:
            lo = mid + 1
    return float(values[lo])


def time_lower_bound_s(
    q0_ne_m: Array, target_ne_m: Array, cfg: MissionConfig, rotations: int = 180
) -> float:
    """T_lb = min over slot rotations and assignments of max_i |q_i(0) - slot_i| / v_max.

    The rotation is searched on a grid over one symmetry period of the slot pattern
    and refined by golden-section search around the best grid point; the assignment
    is an exact bottleneck (min-max) assignment. For N = 1 it is |r - b2| / v_max.
    """
    return time_lower_bound_rotation(q0_ne_m, target_ne_m, cfg, rotations)[0]


def time_lower_bound_rotation(
    q0_ne_m: Array, target_ne_m: Array, cfg: MissionConfig, rotations: int = 180
) -> tuple[float, float]:
    """(T_lb, the slot rotation in rad that attains it); see ``time_lower_bound_s``.

    Remembered for the last 1024 inputs (it is a pure function of them): a run's T_lb and
    its path ratio's matching both need it, and the second search cost a 100-run, 600 s
    sweep at N = 8 3.5 % of its CPU time (17.9 s before, 17.25 s after, same results)."""
    q = np.ascontiguousarray(q0_ne_m, dtype=np.float64)
    target = np.ascontiguousarray(target_ne_m, dtype=np.float64)
    return _rotation_search(q.tobytes(), q.shape, target.tobytes(), target.shape, cfg, rotations)


@functools.lru_cache(maxsize=1024)
def _rotation_search(
    q_bytes: bytes,
    q_shape: tuple[int, ...],
    target_bytes: bytes,
    target_shape: tuple[int, ...],
    cfg: MissionConfig,
    rotations: int,
) -> tuple[float, float]:
    q0_ne_m = np.frombuffer(q_bytes, dtype=np.float64).reshape(q_shape)
    target_ne_m = np.frombuffer(target_bytes, dtype=np.float64).reshape(target_shape)
    n = q0_ne_m.shape[0]
    if n == 1:
        r = float(ranges_m(q0_ne_m, target_ne_m)[0])
        return abs(r - cfg.radius_m) / cfg.max_speed_m_s, 0.0
    period = 2.0 * math.pi if n == 2 else slot_angle_rad(n)

    def worst(rot: float) -> float:
        s = slots_ne_m(n, rot, target_ne_m, cfg)
        cost = np.linalg.norm(q0_ne_m[:, None, :] - s[None, :, :], axis=-1)
        return _bottleneck(cost)

    grid = np.linspace(0.0, period, rotations, endpoint=False)
    vals = np.array([worst(float(a)) for a in grid])
    i = int(np.argmin(vals))
    step = period / rotations
    lo, hi = grid[i] - step, grid[i] + step
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = worst(a), worst(b)
    for _ in range(30):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = worst(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = worst(b)
    best, rot = min((float(vals[i]), float(grid[i])), (fa, a), (fb, b))
    return best / cfg.max_speed_m_s, rot


@dataclass(frozen=True)
class RunMetrics:
    """One run's summary; field names are the ``nf-sitl sweep --json`` contract."""

    eta_d: float
    info_ratio: float
    radial_error: float
    spacing_error_deg: float
    min_distance_m: float
    collisions: int
    t_conv_s: float | None
    t_lb_s: float
    success: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def mission_met(eta: float, radial: float, spacing_deg: float, *, collided: bool) -> bool:
    """guidance.md's success rule: eta_D >= 0.999, radial error <= 1 %, spacing error
    <= 1 deg, and no pair ever closer than delta_1."""
    return (
        eta >= ETA_D_MIN
        and radial <= RADIAL_ERROR_MAX
        and spacing_deg <= SPACING_ERROR_MAX_DEG
        and not collided
    )


def convergence_time_s(t_s: Array, eta: Array, radial: Array) -> float | None:
    """First time after which eta_D >= 0.999 and radial error <= 1 % hold to the end."""
    ok = (eta >= ETA_D_MIN) & (radial <= RADIAL_ERROR_MAX)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(t_s[0] if bad.size == 0 else t_s[bad[-1] + 1])


def summarize(
    t_s: Array,
    eta_series: Array,
    radial_series: Array,
    min_distance_series_m: Array,
    q0_ne_m: Array,
    q_final_ne_m: Array,
    target_ne_m: Array,
    cfg: MissionConfig,
) -> RunMetrics:
    """Metrics of one run from its per-sample series (T,) and its first/last positions."""
    n = q_final_ne_m.shape[0]
    collisions = int(np.count_nonzero(min_distance_series_m < cfg.collision_radius_m))
    eta_end = float(eta_series[-1])
    radial_end = float(radial_series[-1])
    spacing_end = float(spacing_error_deg(q_final_ne_m, target_ne_m))
    min_d = float(np.min(min_distance_series_m))
    success = mission_met(eta_end, radial_end, spacing_end, collided=collisions > 0)
    return RunMetrics(
        eta_d=eta_end,
        info_ratio=float(info_ratio(q_final_ne_m, target_ne_m, cfg)),
        radial_error=radial_end,
        spacing_error_deg=spacing_end,
        min_distance_m=min_d if n > 1 else math.inf,
        collisions=collisions,
        t_conv_s=convergence_time_s(t_s, eta_series, radial_series),
        t_lb_s=time_lower_bound_s(q0_ne_m, target_ne_m, cfg),
        success=bool(success),
    )


def metric_series(q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig) -> dict[str, Array]:
    """Per-sample series of a trajectory q (T, N, 2): eta_d, radial_error, min_distance_m,
    spacing_error_deg, info_ratio; each (T,)."""
    tgt = np.broadcast_to(target_ne_m, (*q_ne_m.shape[:-2], 2))
    return {
        "eta_d": eta_d(q_ne_m, tgt, cfg),
        "radial_error": radial_error(q_ne_m, tgt, cfg),
        "min_distance_m": min_pair_distance_m(q_ne_m),
        "spacing_error_deg": spacing_error_deg(q_ne_m, tgt),
        "info_ratio": info_ratio(q_ne_m, tgt, cfg),
    }


def trajectory_metrics(
    t_s: Array, q_ne_m: Array, target_ne_m: Array, cfg: MissionConfig
) -> RunMetrics:
    """Metrics of a recorded trajectory: t (T,), q (T, N, 2), target (2,)."""
    t = np.asarray(t_s, dtype=np.float64)
    q = np.asarray(q_ne_m, dtype=np.float64)
    target = np.asarray(target_ne_m, dtype=np.float64).reshape(2)
    s = metric_series(q, target, cfg)
    return summarize(
        t, s["eta_d"], s["radial_error"], s["min_distance_m"], q[0], q[-1], target, cfg
    )
