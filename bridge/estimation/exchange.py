"""Own and peers' ranges in one time-ordered stream, so every bridge fuses the same data.

A bridge measures its own range and hears its peers' (each report carries who measured,
when, from where, and what). Reports arrive late and out of order. ``RangeExchange``
holds them for ``lag_s`` seconds and then releases everything older than ``now - lag_s``
as one ``RangeSet``, sorted by (time, sysid): the order, and so the floating-point sums
in ``ekf.update``, is the same on every bridge. Bridges that receive every report within
the lag therefore compute bit-identical estimates. A report older than what has already
been released cannot be fused any more (``ekf.fuse`` refuses the past): it is counted in
``late`` and dropped. A second report with the same (sysid, time) is a duplicate (a peer
heard twice) and is ignored.

Pure: no sockets, no clock; ``now_s`` is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.errors import ConfigError
from bridge.estimation.ranging import RangeSet


@dataclass(frozen=True)
class RangeReport:
    """One measurement: who (``sysid``), when (``t_s``, mission clock), where the vehicle
    was (``vehicle_ned_m``), the slant range and the variance the sensor reported."""

    sysid: int
    t_s: float
    vehicle_ned_m: tuple[float, float, float]
    range_m: float
    variance_m2: float


class RangeExchange:
    """Buffer reports for ``lag_s`` seconds and release them in a canonical order."""

    def __init__(self, lag_s: float, late_now: bool = False) -> None:
        if not math.isfinite(lag_s) or lag_s < 0:
            raise ConfigError("lag_s", lag_s, "must be >= 0 seconds")
        self.lag_s = lag_s
        # A fixed target does not care when a range was taken: a late report can still be
        # fused, at the next release's time, rather than lost (``late_now``).
        self.late_now = late_now
        self.released_until_s = -math.inf
        self.late = 0
        self.late_fused = 0
        self.duplicates = 0
        self._pending: dict[tuple[float, int], RangeReport] = {}
        self._late: dict[tuple[float, int], RangeReport] = {}
        self._late_seen: set[tuple[float, int]] = set()

    def add(self, report: RangeReport) -> bool:
        """Queue a report; False if it came too late (and is dropped) or is a duplicate."""
        key = (report.t_s, report.sysid)
        if report.t_s <= self.released_until_s:
            if not self.late_now:
                self.late += 1
                return False
            if key in self._late or key in self._late_seen:
                self.duplicates += 1
                return False
            if len(self._late_seen) > 100_000:  # bounded; a duplicate that old is harmless
                self._late_seen.clear()
            self._late[key] = report
            self.late_fused += 1
            return True
        if key in self._pending:
            self.duplicates += 1
            return False
        self._pending[key] = report
        return True

    def release(self, now_s: float) -> RangeSet:
        """Every queued report with t <= now - lag, sorted by (time, sysid); may be empty."""
        horizon = now_s - self.lag_s
        keys = sorted(k for k in self._pending if k[0] <= horizon)
        reports = [self._pending.pop(k) for k in keys]
        self.released_until_s = max(self.released_until_s, horizon)
        if self._late:
            # Late reports of a fixed target: fused now, after the on-time ones (all at or
            # before the horizon), in (time, sysid) order, at the horizon.
            at = self.released_until_s
            for k in sorted(self._late):
                r = self._late.pop(k)
                self._late_seen.add(k)
                reports.append(RangeReport(r.sysid, at, r.vehicle_ned_m, r.range_m, r.variance_m2))
        return RangeSet(
            t_s=np.array([r.t_s for r in reports], dtype=np.float64),
            vehicle_ned_m=np.array([r.vehicle_ned_m for r in reports], dtype=np.float64).reshape(
                -1, 3
            ),
            range_m=np.array([r.range_m for r in reports], dtype=np.float64),
            variance_m2=np.array([r.variance_m2 for r in reports], dtype=np.float64),
        )
