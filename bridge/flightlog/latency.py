"""Command latency: how long a setpoint took to become the autopilot's target.

The bridge logs every SET_POSITION_TARGET_LOCAL_NED it sends (``/vehicle/<sysid>/setpoint``,
simulation time) and every datagram it receives (``/vehicle/<sysid>/mavlink``, raw). The
autopilot reports the target it is tracking in POSITION_TARGET_LOCAL_NED, stamped with its
own ``time_boot_ms`` (the log's time line). A reported target equal, in float32, to a sent
velocity identifies that setpoint; the latency is the report's time minus the time of the
latest send of those values before it. The guidance changes its command at every step, so
a match is unambiguous. Each step's value is sent once (re-sent only into a gap of
1/``resend_rate_hz``), so the figure runs from the send to the report that shows it: a
report shows the newest value, at most one guidance period old (0.1 s at 10 Hz) unless
the command queued. Only the guidance phase counts (sends and reports between a
vehicle's first and last guidance step); reports that match nothing are ignored. The
mock reports exactly what it was sent. A real PX4 reports its position controller's
setpoint (uORB vehicle_local_position_setpoint), which need not equal the command bit for
bit; then few or no reports match and the figure is missing rather than wrong.

Why it matters: on a machine too slow for ``--speed``, setpoints queued for seconds of
simulated time and the vehicles flew on stale commands (docs/sitl.md); a flight whose
commands arrive late does not test the guidance. Pure: it reads the series that
:func:`bridge.flightlog.series.collect` keeps (the sends, and the reports parsed from the
raw datagrams as they stream past), so a long log need not be held in memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.flightlog.reader import FlightLog
from bridge.flightlog.series import MSGID_POSITION_TARGET_LOCAL_NED, LogSeries, collect

__all__ = [
    "KEPT_UP_P99_S",
    "LATENCY_KINDS",
    "MSGID_POSITION_TARGET_LOCAL_NED",
    "LatencyStats",
    "command_latency",
    "latency_from_series",
    "latency_summary",
    "summary_from_series",
]

Array = NDArray[np.float64]

#: A flight "kept up" when the p99 command latency is at most this (simulated s): at the
#: default 5 m/s, 0.5 s of stale command is 2.5 m, a quarter of the 10 m band between the
#: collision radius (5 m) and the sensing radius (15 m) in which the law avoids others.
KEPT_UP_P99_S = 0.5

LATENCY_KINDS = frozenset({"guidance", "setpoint", "mavlink"})


@dataclass(frozen=True)
class LatencyStats:
    """Latency in simulated seconds over ``matched`` reports of one vehicle (or all)."""

    matched: int
    p50_s: float
    p99_s: float
    max_s: float

    def as_dict(self) -> dict[str, float | int]:
        return {"matched": self.matched, "p50_s": self.p50_s, "p99_s": self.p99_s,
                "max_s": self.max_s}  # fmt: skip


def _stats(values: Array) -> LatencyStats | None:
    if not values.size:
        return None
    a = np.asarray(values)
    return LatencyStats(
        matched=len(values),
        p50_s=float(np.percentile(a, 50)),
        p99_s=float(np.percentile(a, 99)),
        max_s=float(a.max()),
    )


def command_latency(log: FlightLog) -> tuple[dict[int, LatencyStats], LatencyStats | None]:
    """Per vehicle and over all vehicles; empty / None when nothing could be matched."""
    return latency_from_series(collect(log.messages, LATENCY_KINDS))


def latency_from_series(
    series: LogSeries,
) -> tuple[dict[int, LatencyStats], LatencyStats | None]:
    """:func:`command_latency` of collected series."""
    lat: dict[int, Array] = {}
    for sysid, (lo, hi) in series.guidance_t_s.items():
        sent, reports = series.setpoints.get(sysid), series.reports.get(sysid)
        if sent is None or reports is None:
            continue
        values = _latencies(*sent.arrays(), *reports.arrays(), lo, hi)
        if values.size:
            lat[sysid] = values
    per = {sysid: st for sysid in sorted(lat) if (st := _stats(lat[sysid])) is not None}
    every = [lat[sysid] for sysid in sorted(lat)]
    return per, _stats(np.concatenate(every)) if every else None


def _latencies(
    sent_t: Array,
    sent_v: NDArray[np.float32],
    report_t: Array,
    report_v: NDArray[np.float32],
    lo: float,
    hi: float,
) -> Array:
    """For each report (time, float32 velocity) within [lo, hi] whose velocity equals that
    of a send within [lo, hi] at or before it, the report's time minus the latest such
    send's. Equality is the float32 values' (0.0 equals -0.0, NaN equals nothing), as when
    the values are dict keys."""
    s = (lo <= sent_t) & (sent_t <= hi)
    r = (lo <= report_t) & (report_t <= hi)
    t = np.concatenate([sent_t[s], report_t[r]])
    vel = np.concatenate([sent_v[s], report_v[r]]) + np.float32(0.0)  # -0.0 + 0.0 is 0.0
    kind = np.concatenate([np.zeros(int(s.sum())), np.ones(int(r.sum()))])  # 0 send, 1 report
    usable = ~np.isnan(vel).any(axis=1)
    t, vel, kind = t[usable], vel[usable], kind[usable]
    if not np.any(kind == 1) or not np.any(kind == 0):
        return np.zeros(0)
    _, key = np.unique(np.ascontiguousarray(vel).view(np.uint32), axis=0, return_inverse=True)
    key = key.reshape(-1)
    # By velocity, then time, a send before a report at the same time (it counts).
    order = np.lexsort((kind, t, key))
    key, t, is_report = key[order], t[order], kind[order] == 1
    pos = np.arange(t.size)
    last_send = np.maximum.accumulate(np.where(is_report, -1, pos))
    group_start = np.searchsorted(key, key, side="left")
    matched = is_report & (last_send >= group_start)
    return np.asarray(t[matched] - t[last_send[matched]], dtype=np.float64)


def latency_summary(log: FlightLog) -> dict[str, object]:
    """``command_latency`` (over all vehicles, or None) and ``kept_up`` (None if unknown)."""
    return summary_from_series(collect(log.messages, LATENCY_KINDS))


def summary_from_series(series: LogSeries) -> dict[str, object]:
    """:func:`latency_summary` of collected series."""
    _, overall = latency_from_series(series)
    if overall is None:
        return {"command_latency": None, "kept_up": None}
    return {"command_latency": overall.as_dict(), "kept_up": overall.p99_s <= KEPT_UP_P99_S}
