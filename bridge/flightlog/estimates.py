"""Flight-log analysis of range-only target estimation: decoded messages in, arrays and the
estimation metrics out (system.md, "Range sensing and the target estimate", contract names).

Inputs: ``/target/state`` (the ground truth: north_m, east_m, vn_m_s, ve_m_s),
``/vehicle/<sysid>/range`` (range_m, variance_m2 and the vehicle's north_m, east_m, down_m
when it measured) and ``/vehicle/<sysid>/target_estimate`` (north_m, east_m, vn_m_s,
ve_m_s, cov_ne_m2 row-major). Times are seconds since mission start.

The truth at time t (``TruthTrack.at``): linear interpolation between logged samples;
before the first or after the last, that sample moved on with its logged velocity (so a
fixed target stays where it is).

Metrics, each about the truth at the estimate's own time, of every vehicle's LAST
estimate:

- ``target_error_m``: mean over vehicles of |x_hat - x|; ``target_error_max_m`` the largest;
- ``nees``: mean over vehicles of e^T P^-1 e, e = x - x_hat, P = cov_ne_m2
  (``bridge.estimation.ekf.nees``); None if a P is singular;
- ``estimate_spread_m``: the largest distance between two vehicles' final estimates,
  each carried with its estimated velocity to the earliest of their times (0 for one
  vehicle): how far apart the bridges' estimates are;
- ``pcrlb_m``: sqrt(trace) of the position block of the posterior CRLB at the end
  (``bridge.estimation.pcrlb``), conditional on the flown path, with every range logged:

  * fixed target (all logged truth velocities 0): J = J_0 + sum_i F_i, F_i = eq. 7's FIM
    of measurement i (``ranging.slant_fim``) at the truth and the vehicle position it was
    taken from, J_0 = I / sigma^2 with sigma the mission record's
    ``target_prior_sigma_m`` (no key: J_0 = 0); bound = sqrt(trace J^-1); None while J is
    singular (e.g. every range from one bearing and no prior);
  * target at constant velocity: the recursion of ``pcrlb`` with
    ``ConstantVelocity(0)`` (the truth's own model, no process noise) from the prior
    J_0 = diag(1/sigma^2, 1/sigma_v^2) at mission start, sigma_v the record's
    ``target_velocity_prior_sigma_m_s``, predicted to the time of the latest final
    estimate; None without both prior keys;
  * a truth whose velocity changes (a turning target): None, the bound's model would not
    be the truth's.

A measurement is counted once even if logged twice (same vehicle, time, range and
position): a merged log in which bridges also logged the ranges they received from peers
does not double the information.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.estimation.ekf import ConstantVelocity, TargetEstimate, from_prior, nees
from bridge.estimation.pcrlb import Bound, bound_from_prior, bound_predict, bound_update
from bridge.estimation.ranging import RangeSet, slant_fim
from bridge.flightlog.message import LogMessage
from bridge.flightlog.series import LogSeries, Rows, collect
from bridge.guidance.config import MissionConfig

Array = NDArray[np.float64]

TRUTH_TOPIC = "/target/state"

PRIOR_SIGMA_KEY = "target_prior_sigma_m"
VELOCITY_PRIOR_SIGMA_KEY = "target_velocity_prior_sigma_m_s"

# Truth velocities closer than this (m/s, relative to 1 + speed) count as one: the target
# moved at constant velocity. Logged floats round-trip exactly, so a real turn is far above.
_CONSTANT_VELOCITY_TOL = 1e-6
# A 2x2 information matrix with cond above this is treated as singular (no bound).
_SINGULAR_COND = 1e12
# Measurements per block of the fixed-target bound (~0.5 MB an array).
_BOUND_BLOCK = 1 << 16


@dataclass(frozen=True)
class TruthTrack:
    """``/target/state``: t_s (K,), ne_m (K, 2), vel_ne_m_s (K, 2), in time order."""

    t_s: Array
    ne_m: Array
    vel_ne_m_s: Array

    @property
    def moving(self) -> bool:
        return bool(np.any(self.vel_ne_m_s != 0.0))

    @property
    def constant_velocity(self) -> bool:
        v = self.vel_ne_m_s
        tol = _CONSTANT_VELOCITY_TOL * (1.0 + float(np.max(np.hypot(v[:, 0], v[:, 1]))))
        return bool(np.all(np.abs(v - v[0]) <= tol))

    def at(self, t_s: Array | float) -> Array:
        """The true position at times t (...,) -> (..., 2) (see the module docstring)."""
        t = np.asarray(t_s, dtype=np.float64)
        out = np.stack([np.interp(t, self.t_s, self.ne_m[:, a]) for a in (0, 1)], axis=-1)
        first, last = self.t_s[0], self.t_s[-1]
        before, after = t < first, t > last
        out[before] = self.ne_m[0] + (t[before] - first)[..., None] * self.vel_ne_m_s[0]
        out[after] = self.ne_m[-1] + (t[after] - last)[..., None] * self.vel_ne_m_s[-1]
        return np.asarray(out)


def time_table(rows: Rows, start_unix_ns: int) -> Array:
    """Collected rows as one (K, 1 + width) array: seconds since mission start, then the
    values, in log-time order (stable)."""
    t_ns, values = rows.ordered()
    return np.column_stack([(t_ns - start_unix_ns) / 1e9, values]).reshape(-1, 1 + rows.width)


def truth_track(messages: Iterable[LogMessage], start_unix_ns: int) -> TruthTrack | None:
    """The ground truth of ``/target/state`` (velocity 0 where a log has none), or None."""
    return truth_from_series(collect(messages, {"truth"}), start_unix_ns)


def truth_from_series(series: LogSeries, start_unix_ns: int) -> TruthTrack | None:
    """:func:`truth_track` of collected series."""
    if not len(series.truth):
        return None
    a = time_table(series.truth, start_unix_ns)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return TruthTrack(a[:, 0], a[:, 1:3], a[:, 3:5])


@dataclass(frozen=True)
class EstimateTrack:
    """One bridge's ``target_estimate`` topic: t_s (K,), ne_m (K, 2), vel_ne_m_s (K, 2),
    cov_ne_m2 (K, 2, 2)."""

    sysid: int
    t_s: Array
    ne_m: Array
    vel_ne_m_s: Array
    cov_ne_m2: Array


def estimate_tracks(messages: Iterable[LogMessage], start_unix_ns: int) -> dict[int, EstimateTrack]:
    """Every ``/vehicle/<sysid>/target_estimate`` topic, keyed by sysid (sorted)."""
    return estimates_from_series(collect(messages, {"estimate"}), start_unix_ns)


def estimates_from_series(series: LogSeries, start_unix_ns: int) -> dict[int, EstimateTrack]:
    """:func:`estimate_tracks` of collected series."""
    out: dict[int, EstimateTrack] = {}
    for sysid in sorted(series.estimates):
        a = time_table(series.estimates[sysid], start_unix_ns)
        a = a[np.argsort(a[:, 0], kind="stable")]
        out[sysid] = EstimateTrack(
            sysid, a[:, 0], a[:, 1:3], a[:, 3:5], a[:, 5:9].reshape(-1, 2, 2)
        )
    return out


def logged_ranges(messages: Iterable[LogMessage], start_unix_ns: int) -> RangeSet:
    """Every ``/vehicle/<sysid>/range`` measurement, once each, in time order."""
    return ranges_from_series(collect(messages, {"range"}), start_unix_ns)


def ranges_from_series(series: LogSeries, start_unix_ns: int) -> RangeSet:
    """:func:`logged_ranges` of collected series. A repeat (same vehicle, log time, range
    and position as an earlier one in log-time order) is dropped."""
    t_ns, v = series.ranges.ordered()  # columns: sysid, north, east, down, range, variance
    # Equal keys made adjacent, each group in log-time order; the first of a group stays.
    key = (v[:, 3], v[:, 2], v[:, 1], v[:, 4], t_ns, v[:, 0])
    order = np.lexsort((np.arange(t_ns.size), *key))
    same = np.ones(t_ns.size, dtype=bool)
    for col in key:
        s = col[order]
        same[1:] &= s[1:] == s[:-1]
    same[0] = False
    keep = np.ones(t_ns.size, dtype=bool)
    keep[order[same]] = False
    if not keep.all():
        t_ns, v = t_ns[keep], v[keep]
    # Already in time order: no second sort, and no table beside the columns (a long
    # flight has ~300 000 ranges an hour).
    return RangeSet(
        t_s=np.asarray((t_ns - start_unix_ns) / 1e9, dtype=np.float64),
        vehicle_ned_m=np.ascontiguousarray(v[:, 1:4]),
        range_m=np.ascontiguousarray(v[:, 4]),
        variance_m2=np.ascontiguousarray(v[:, 5]),
    )


def _bound_2x2_m(info: Array) -> Array:
    """sqrt(trace(J^-1)) of 2x2 information matrices (..., 2, 2); NaN where singular."""
    tr = info[..., 0, 0] + info[..., 1, 1]
    det = info[..., 0, 0] * info[..., 1, 1] - info[..., 0, 1] * info[..., 1, 0]
    # cond of a symmetric PSD 2x2 from its eigenvalues' product (det) and sum (trace)
    disc = np.sqrt(np.maximum(tr**2 / 4.0 - det, 0.0))
    lo, hi = tr / 2.0 - disc, tr / 2.0 + disc
    ok = (lo > 0.0) & (hi < _SINGULAR_COND * lo)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.sqrt(tr / det)
    return np.asarray(np.where(ok, out, np.nan))


def fixed_target_bound(
    ranges: RangeSet, truth: TruthTrack, cfg: MissionConfig, prior_sigma_m: float | None
) -> tuple[Array, Array]:
    """(t (M,), bound (M,)): sqrt(trace((J_0 + sum_{i<=k} F_i)^-1)) after each measurement
    k, F_i at the truth at t_i; J_0 = I / sigma^2 (0 without a prior). NaN: singular.

    Computed in blocks of ``_BOUND_BLOCK`` measurements, the running sum carried from one
    to the next (the same additions in the same order as one cumulative sum), so its
    arrays stay a few MB however long the flight."""
    t = ranges.t_s
    out = np.empty(t.size)
    carry: Array | None = None
    for lo in range(0, t.size, _BOUND_BLOCK):
        hi = min(lo + _BOUND_BLOCK, t.size)
        fim = slant_fim(ranges.vehicle_ned_m[lo:hi, None, :], truth.at(t[lo:hi]), cfg)[:, 0]
        if carry is None:
            info = np.cumsum(fim, axis=0)
        else:
            info = np.cumsum(np.concatenate([carry, fim]), axis=0)[1:]
        carry = info[-1:]
        if prior_sigma_m is not None:
            info = info + np.eye(2) / prior_sigma_m**2
        out[lo:hi] = _bound_2x2_m(info)
    return t, out


def moving_target_bound(
    ranges: RangeSet,
    truth: TruthTrack,
    cfg: MissionConfig,
    prior_sigma_m: float,
    velocity_prior_sigma_m_s: float,
    *,
    t0_s: float = 0.0,
    t_end_s: float | None = None,
) -> tuple[Array, Array]:
    """(t (E,), bound (E,)) at each distinct measurement time, by ``pcrlb``'s recursion for
    a constant-velocity truth (no process noise) from the prior at ``t0_s`` (or the first
    measurement, if earlier); a last sample predicted to ``t_end_s`` if that is later."""
    model = ConstantVelocity(0.0)
    t_first = float(ranges.t_s[0]) if ranges.t_s.size else t0_s
    prior = from_prior(
        np.zeros(2), prior_sigma_m, min(t0_s, t_first), model, velocity_prior_sigma_m_s
    )
    bound: Bound = bound_from_prior(prior)
    times, starts = np.unique(ranges.t_s, return_index=True)
    ends = [*starts[1:], ranges.t_s.size]
    x_true = truth.at(times)
    t_out, out = [], []
    for t, i, j, x in zip(times, starts, ends, x_true, strict=True):
        bound = bound_predict(bound, float(t), model)
        bound = bound_update(bound, ranges.vehicle_ned_m[i:j], x, cfg)
        t_out.append(float(t))
        out.append(float(bound.position_bound_m()))
    if t_end_s is not None and t_end_s > bound.t_s:
        t_out.append(float(t_end_s))
        out.append(float(bound_predict(bound, t_end_s, model).position_bound_m()))
    return np.asarray(t_out, dtype=np.float64), np.asarray(out, dtype=np.float64)


@dataclass(frozen=True)
class TrackingAnalysis:
    """What the log says about the target estimate: per-vehicle estimates and their error
    |x_hat - x| at each estimate's time (``error_m[sysid]``, like ``estimates[sysid].t_s``),
    the bound after each measurement epoch (``pcrlb_t_s``, ``pcrlb_m``; empty when there is
    none) and the metrics of the module docstring."""

    estimates: dict[int, EstimateTrack]
    truth: TruthTrack
    ranges: RangeSet
    error_m: dict[int, Array]
    pcrlb_t_s: Array
    pcrlb_m: Array
    metrics: dict[str, Any]


def _optional_positive(mission: Mapping[str, Any], key: str) -> float | None:
    value = mission.get(key)
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _nan_to_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def analyze_tracking(
    messages: Iterable[LogMessage],
    mission: Mapping[str, Any],
    start_unix_ns: int,
    cfg: MissionConfig,
    truth: TruthTrack | None = None,
) -> TrackingAnalysis | None:
    """The estimation metrics, or None when the log has no ``target_estimate`` topics.

    Raises :class:`LogFormatError` (via the reader) for a malformed message; a log with
    estimates but no ``/target/state`` truth gives metrics of None.
    """
    series = collect(messages, {"estimate", "range", "truth"})
    return tracking_from_series(series, mission, start_unix_ns, cfg, truth)


def tracking_from_series(
    series: LogSeries,
    mission: Mapping[str, Any],
    start_unix_ns: int,
    cfg: MissionConfig,
    truth: TruthTrack | None = None,
) -> TrackingAnalysis | None:
    """:func:`analyze_tracking` of collected series."""
    estimates = estimates_from_series(series, start_unix_ns)
    if not estimates:
        return None
    if truth is None:
        truth = truth_from_series(series, start_unix_ns)
    ranges = ranges_from_series(series, start_unix_ns)
    if truth is None:
        metrics: dict[str, Any] = dict.fromkeys(
            ("target_error_m", "target_error_max_m", "nees", "pcrlb_m"), None
        )
        metrics["estimate_spread_m"] = _spread_m(estimates)
        empty = np.zeros(0)
        no_truth = TruthTrack(empty, np.zeros((0, 2)), np.zeros((0, 2)))
        return TrackingAnalysis(estimates, no_truth, ranges, {}, empty, empty, metrics)

    error: dict[int, Array] = {}
    final_err, final_nees = [], []
    for sysid, est in estimates.items():
        x = truth.at(est.t_s)
        error[sysid] = np.hypot(*(est.ne_m - x).T)
        final_err.append(float(error[sysid][-1]))
        last = TargetEstimate(t_s=float(est.t_s[-1]), mean=est.ne_m[-1], cov=est.cov_ne_m2[-1])
        try:
            final_nees.append(float(nees(last, x[-1])))
        except np.linalg.LinAlgError:
            final_nees.append(math.nan)

    t_end = max(float(e.t_s[-1]) for e in estimates.values())
    t_b, b = _bound_series(ranges, truth, cfg, mission, t_end)
    metrics = {
        "target_error_m": float(np.mean(final_err)),
        "target_error_max_m": float(np.max(final_err)),
        "nees": _nan_to_none(float(np.mean(final_nees))),
        "estimate_spread_m": _spread_m(estimates),
        "pcrlb_m": _nan_to_none(float(b[-1])) if b.size else None,
    }
    return TrackingAnalysis(estimates, truth, ranges, error, t_b, b, metrics)


def _bound_series(
    ranges: RangeSet,
    truth: TruthTrack,
    cfg: MissionConfig,
    mission: Mapping[str, Any],
    t_end_s: float,
) -> tuple[Array, Array]:
    empty = np.zeros(0)
    prior = _optional_positive(mission, PRIOR_SIGMA_KEY)
    if not truth.moving:
        if ranges.t_s.size == 0:
            if prior is None:
                return empty, empty
            return np.zeros(1), np.array([math.sqrt(2.0) * prior])
        return fixed_target_bound(ranges, truth, cfg, prior)
    vel_prior = _optional_positive(mission, VELOCITY_PRIOR_SIGMA_KEY)
    if not truth.constant_velocity or prior is None or vel_prior is None:
        return empty, empty
    return moving_target_bound(ranges, truth, cfg, prior, vel_prior, t_end_s=t_end_s)


def _spread_m(estimates: Mapping[int, EstimateTrack]) -> float:
    # At one time: each final estimate carried with its own velocity to the earliest of
    # their times (bridges log at their own instants; a moving target's estimates 0.1 s
    # apart differ by its speed x 0.1 s, not by disagreement).
    t_end = min(float(e.t_s[-1]) for e in estimates.values())
    final = np.array(
        [e.ne_m[-1] + e.vel_ne_m_s[-1] * (t_end - float(e.t_s[-1])) for e in estimates.values()]
    )
    d = final[:, None, :] - final[None, :, :]
    return float(np.max(np.hypot(d[..., 0], d[..., 1])))
