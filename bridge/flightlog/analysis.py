"""Flight-log analysis: decoded messages in, numpy arrays and the mission metrics out.

The metrics are those of guidance.md Section 5, computed by
``bridge.guidance.metrics.trajectory_metrics`` (the same code as ``nf-sitl sweep``) on the
logged mission-frame positions of ``/vehicle/<sysid>/state``.

Clocks: each bridge stamps its records with its own autopilot's time since boot, and
real SITL instances boot one after another; the vehicles' tracks are first moved onto
the lowest sysid's time line (:mod:`bridge.flightlog.clocks`; the largest shift is the
``clock_shift_max_s`` metric, 0 on the mock's shared clock).

Resampling: each vehicle's (north_m, east_m) is linearly interpolated onto one time base
t_k = t0 + k dt over the window where every vehicle has data (latest first sample to
earliest last sample; no extrapolation). dt defaults to the median state interval over
all vehicles. Time is seconds since mission start (``start_unix_ns`` of the log).

The target is the ground truth of ``/target/state``: for a fixed one its last sample; for
a moving one (a logged truth velocity is non-zero) the truth at each t_k
(``estimates.TruthTrack.at``), up to the first vehicle's last guidance step (its end
action does not follow the target), so the criteria and ``success`` are judged about where
the target was, the final ones about where it ended, and T_lb and the path ratio's slots about
where it was at t_0. A log with ``/vehicle/<sysid>/target_estimate`` topics adds the
estimation metrics of :mod:`bridge.flightlog.estimates`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.errors import ConfigError
from bridge.flightlog.clocks import clock_shifts_s
from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.estimates import (
    TrackingAnalysis,
    time_table,
    tracking_from_series,
    truth_from_series,
)
from bridge.flightlog.message import LogMessage
from bridge.flightlog.metadata import REQUIRED_MISSION_KEYS
from bridge.flightlog.reader import FlightLog
from bridge.flightlog.series import ALL_KINDS, LogSeries, collect, reads
from bridge.flightlog.stream import LogInfo, LogReader, Source
from bridge.guidance import MissionConfig
from bridge.guidance.metrics import (
    metric_series,
    summarize,
    time_lower_bound_s,
    trajectory_metrics,
)
from bridge.guidance.smoothness import criteria_series, smoothness

Array = NDArray[np.float64]

# What the metrics read (analyze_messages); analyze_file collects the latency's too.
ANALYSIS_KINDS = ALL_KINDS - {"setpoint", "mavlink"}


def guidance_start_s(messages: Iterable[LogMessage], start_unix_ns: int) -> float | None:
    """When the last vehicle took its first guidance step (s since mission start): from
    then on the whole team flies the law. None if a log has no guidance records."""
    return _guidance_start_s(collect(messages, {"guidance"}), start_unix_ns)


def _guidance_spans_s(
    series: LogSeries, start_unix_ns: int, shifts: Mapping[int, float] | None
) -> list[tuple[float, float]]:
    """Every vehicle's first and last guidance step (s since mission start), on the
    reference's time line when ``shifts`` are given."""
    sh = shifts or {}
    out = []
    for k, (lo, hi) in series.guidance_ns.items():
        d = sh.get(k, 0.0)
        out.append(((lo - start_unix_ns) / 1e9 + d, (hi - start_unix_ns) / 1e9 + d))
    return out


def _guidance_start_s(
    series: LogSeries, start_unix_ns: int, shifts: Mapping[int, float] | None = None
) -> float | None:
    spans = _guidance_spans_s(series, start_unix_ns, shifts)
    return max(lo for lo, _ in spans) if spans else None


def guidance_end_s(messages: Iterable[LogMessage], start_unix_ns: int) -> float | None:
    """When the first vehicle took its last guidance step (s since mission start): the
    end of the time the whole team flew the law (then come the end actions)."""
    return _guidance_end_s(collect(messages, {"guidance"}), start_unix_ns)


def _guidance_end_s(
    series: LogSeries, start_unix_ns: int, shifts: Mapping[int, float] | None = None
) -> float | None:
    spans = _guidance_spans_s(series, start_unix_ns, shifts)
    return min(hi for _, hi in spans) if spans else None


@dataclass(frozen=True)
class Track:
    """One vehicle's logged states: t_s (K,), ne_m (K, 2), down_m (K,), vel_ned_m_s (K, 3)."""

    sysid: int
    t_s: Array
    ne_m: Array
    down_m: Array
    vel_ned_m_s: Array


def vehicle_tracks(messages: Iterable[LogMessage], start_unix_ns: int) -> dict[int, Track]:
    """Tracks of every ``/vehicle/<sysid>/state`` topic, keyed by sysid (sorted)."""
    return tracks_from_series(collect(messages, {"state"}), start_unix_ns)


def tracks_from_series(series: LogSeries, start_unix_ns: int) -> dict[int, Track]:
    """:func:`vehicle_tracks` of collected series."""
    out: dict[int, Track] = {}
    for sysid in sorted(series.states):
        a = time_table(series.states[sysid], start_unix_ns)
        a = a[np.argsort(a[:, 0], kind="stable")]
        out[sysid] = Track(sysid, a[:, 0], a[:, 1:3], a[:, 3], a[:, 4:7])
    return out


def track_shifts_s(
    series: LogSeries, tracks: Mapping[int, Track], start_unix_ns: int
) -> dict[int, float]:
    """The clock shift of every vehicle whose clock is not the lowest sysid's (seconds to
    add to its times; :mod:`bridge.flightlog.clocks`)."""

    def table(rows_by: Mapping[int, Any]) -> dict[int, tuple[Array, Array]]:
        out = {}
        for k, rows in rows_by.items():
            a = time_table(rows, start_unix_ns)
            out[k] = (a[:, 0], a[:, 1:3])
        return out

    own = {k: (tr.t_s, tr.ne_m, tr.vel_ned_m_s[:, :2]) for k, tr in tracks.items()}
    return clock_shifts_s(table(series.views), table(series.views_of_ref), series.ref, own)


def common_time_base(tracks: Mapping[int, Track], dt_s: float | None = None) -> Array:
    """t (T,) over the window where every track has data (see module docstring)."""
    if not tracks:
        raise LogFormatError("no /vehicle/<sysid>/state messages in the log")
    t0 = max(float(tr.t_s[0]) for tr in tracks.values())
    t1 = min(float(tr.t_s[-1]) for tr in tracks.values())
    if t1 < t0:
        raise LogFormatError(
            f"vehicle states do not overlap in time (latest start {t0:.3f} s after "
            f"earliest end {t1:.3f} s)"
        )
    if dt_s is None:
        steps = np.concatenate([np.diff(tr.t_s) for tr in tracks.values()])
        steps = steps[steps > 0]
        dt_s = float(np.median(steps)) if steps.size else 1.0
    if not dt_s > 0:
        raise ConfigError("dt_s", dt_s, "must be > 0")
    n = math.floor((t1 - t0) / dt_s + 1e-9) + 1
    return np.asarray(t0 + dt_s * np.arange(n), dtype=np.float64)


def resample(tracks: Mapping[int, Track], t_s: Array) -> tuple[Array, Array]:
    """Positions q (T, N, 2) and reported horizontal velocities (T, N, 2) of the tracks
    at times t_s."""
    q = np.empty((t_s.size, len(tracks), 2))
    vel = np.empty((t_s.size, len(tracks), 2))
    for j, tr in enumerate(tracks.values()):
        for axis in (0, 1):
            q[:, j, axis] = np.interp(t_s, tr.t_s, tr.ne_m[:, axis])
            vel[:, j, axis] = np.interp(t_s, tr.t_s, tr.vel_ned_m_s[:, axis])
    return q, vel


def target_track(messages: Iterable[LogMessage], start_unix_ns: int) -> tuple[Array, Array]:
    """``/target/state`` as t_s (K,) and ne_m (K, 2)."""
    return _target_track(collect(messages, {"truth"}), start_unix_ns)


def _target_track(series: LogSeries, start_unix_ns: int) -> tuple[Array, Array]:
    a = time_table(series.truth, start_unix_ns)[:, :3]
    return a[:, 0], a[:, 1:3]


def target_ne_m(
    messages: Iterable[LogMessage], start_unix_ns: int, mission: Mapping[str, Any]
) -> Array:
    """The (fixed) target: the last logged estimate, else the mission's target_north_m/
    target_east_m, else an error."""
    return _target_ne_m(collect(messages, {"truth"}), start_unix_ns, mission)


def _target_ne_m(series: LogSeries, start_unix_ns: int, mission: Mapping[str, Any]) -> Array:
    _, ne = _target_track(series, start_unix_ns)
    if ne.shape[0]:
        return np.asarray(ne[-1], dtype=np.float64)
    if "target_north_m" in mission and "target_east_m" in mission:
        return np.array([float(mission["target_north_m"]), float(mission["target_east_m"])])
    raise LogFormatError(
        "no /target/state messages and no target_north_m/target_east_m in the mission metadata"
    )


def mission_config(
    mission: Mapping[str, Any], overrides: Mapping[str, Any] | None = None
) -> MissionConfig:
    """``MissionConfig`` from the mission metadata: every key named like a config field is
    used; radius_m, collision_radius_m and max_speed_m_s must be present (or overridden)."""
    merged = {**mission, **(overrides or {})}
    missing = [k for k in REQUIRED_MISSION_KEYS if k not in merged]
    if missing:
        raise LogFormatError(
            f"mission metadata lacks {', '.join(missing)} (pass them with --set KEY=VALUE)"
        )
    kwargs: dict[str, Any] = {}
    for f in fields(MissionConfig):
        if f.name in merged:
            value = merged[f.name]
            if value is None or isinstance(f.default, str):
                kwargs[f.name] = value  # None (spacing_linear's default) or a name (law)
                continue
            try:
                kwargs[f.name] = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f.name, value, "must be a number") from None
    return MissionConfig(**kwargs)


@dataclass(frozen=True)
class FlightAnalysis:
    """Everything ``nf-log analyze`` reports and plots."""

    t_s: Array  # (T,)
    sysids: list[int]
    q_ne_m: Array  # (T, N, 2)
    speed_m_s: Array  # (T, N) horizontal speed
    target_ne_m: Array  # (2,)
    cfg: MissionConfig
    vel_ne_m_s: Array  # (T, N, 2) reported horizontal velocity
    metrics: dict[str, Any]  # RunMetrics.as_dict() and Smoothness.as_dict(): the sweep's
    series: dict[str, Array]  # eta_d, radial_error, min_distance_m, ... each (T,)
    tracking: TrackingAnalysis | None = None  # when the log has target estimates
    truth_ne_m: Array | None = None  # (T, 2) the moving truth at t_s; None: fixed target


def analyze_messages(
    messages: Iterable[LogMessage],
    mission: Mapping[str, Any],
    start_unix_ns: int,
    *,
    dt_s: float | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> FlightAnalysis:
    """Resample the logged positions and compute the mission metrics."""
    series = collect(messages, ANALYSIS_KINDS)
    return analyze_series(series, mission, start_unix_ns, dt_s=dt_s, overrides=overrides)


def analyze_series(
    logged: LogSeries,
    mission: Mapping[str, Any],
    start_unix_ns: int,
    *,
    dt_s: float | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> FlightAnalysis:
    """:func:`analyze_messages` of collected series."""
    cfg = mission_config(mission, overrides)
    tracks = tracks_from_series(logged, start_unix_ns)
    shifts = track_shifts_s(logged, tracks, start_unix_ns)
    tracks = {k: replace(tr, t_s=tr.t_s + shifts.get(k, 0.0)) for k, tr in tracks.items()}
    t = common_time_base(tracks, dt_s)
    q, vel = resample(tracks, t)
    speed = np.hypot(vel[..., 0], vel[..., 1])
    truth = truth_from_series(logged, start_unix_ns)
    truth_t: Array | None = None
    if truth is not None and truth.moving:
        # Judged until the team stopped flying the law: a moving target drives on while
        # the end actions hold the vehicles, which a fixed one's criteria do not see.
        end = _guidance_end_s(logged, start_unix_ns, shifts)
        if end is not None and np.count_nonzero(t <= end) >= 2:
            t = t[t <= end]
            q, vel = q[: t.size], vel[: t.size]
            speed = speed[: t.size]
        truth_t = truth.at(t)
        tgt, tgt_start = truth_t[-1], truth_t[0]
        series = {
            k: np.asarray(v, dtype=np.float64) for k, v in metric_series(q, truth_t, cfg).items()
        }
        run = summarize(
            t,
            series["eta_d"],
            series["radial_error"],
            series["min_distance_m"],
            q[0],
            q[-1],
            tgt,
            cfg,
        )
        run = replace(run, t_lb_s=time_lower_bound_s(q[0], tgt_start, cfg))
    else:
        tgt = tgt_start = _target_ne_m(logged, start_unix_ns, mission)
        run = trajectory_metrics(t, q, tgt, cfg)
        series = {k: np.asarray(v, dtype=np.float64) for k, v in metric_series(q, tgt, cfg).items()}
    ok = criteria_series(series["eta_d"], series["radial_error"], series["spacing_error_deg"])
    t_guided = _guidance_start_s(logged, start_unix_ns, shifts)
    metrics = {
        **run.as_dict(),
        **smoothness(t, q, vel, ok, run.t_conv_s, tgt_start, cfg).as_dict(),
        # T_conv counts from mission start (take-off included); from the first step of
        # the law it is t_conv_s - guidance_start_s.
        "guidance_start_s": t_guided,
        "clock_shift_max_s": max((abs(v) for v in shifts.values()), default=0.0),
    }
    tracking = tracking_from_series(logged, mission, start_unix_ns, cfg, truth)
    if tracking is not None:
        metrics.update(tracking.metrics)
    return FlightAnalysis(
        t, list(tracks), q, speed, tgt, cfg, vel, metrics, series, tracking, truth_t
    )


def analyze_log(
    log: FlightLog, *, dt_s: float | None = None, overrides: Mapping[str, Any] | None = None
) -> FlightAnalysis:
    return analyze_messages(
        log.messages, log.mission, log.start_unix_ns, dt_s=dt_s, overrides=overrides
    )


def analyze_file(
    source: Source, *, dt_s: float | None = None, overrides: Mapping[str, Any] | None = None
) -> tuple[FlightAnalysis, LogSeries, LogInfo]:
    """:func:`analyze_log` of a file read as a stream: one pass, keeping only the series of
    :mod:`bridge.flightlog.series` (which :mod:`bridge.flightlog.latency` reads too), not
    the messages. Same results, bit for bit."""
    reader = LogReader(source)
    series = collect(reader.messages(wanted=reads))
    info = reader.info
    a = analyze_series(series, info.mission, info.start_unix_ns, dt_s=dt_s, overrides=overrides)
    return a, series, info


def json_safe(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """Metrics with non-finite floats as None (JSON has no inf/NaN)."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif isinstance(v, np.generic):
            out[k] = v.item()
        else:
            out[k] = v
    return out
