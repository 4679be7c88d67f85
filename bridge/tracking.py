"""A bridge's share of the team's target estimate (pure: time passed in, no I/O).

The bridge hears its own ranges (``bridge.mavlink.ranges``: the autopilot's clock) and
its peers' reports, and flies on the estimate. For every bridge to fuse the same data,
a measurement is stamped on the team clock and carries where the vehicle was:

- **Team clock**: the autopilot's UTC (SYSTEM_TIME ``time_unix_usec``, GNSS time on a
  real vehicle), in integer microseconds since ``TEAM_EPOCH_US``. A range taken at boot
  time ``b`` is at ``utc_at_sync + (b - boot_at_sync)``, the offset latched at the first
  SYSTEM_TIME (``on_system_time``); integers, so every bridge turns a report's stamp
  into the same float. Without SYSTEM_TIME a range is not used
  (``no_clock``): ranges on two unrelated boot clocks cannot be ordered.
- **Where**: the own position at the measurement's time, interpolated in the recent
  GLOBAL_POSITION_INT samples, or the newest one for a range up to ``POSITION_GAP_S``
  after it. A range later than that waits (at most ``PENDING_MAX`` of them) for the
  sample that follows it, and is placed between the two when it comes
  (``on_position``), if they are at most ``BRACKET_MAX_S`` apart: a range source faster
  than the position stream (a starved bridge, a lagging link) loses nothing.
  ``no_position`` counts the ranges that could not be placed.
- **Fusion**: ``RangeExchange`` releases reports ``lag_s`` after they were taken, in
  (time, sysid) order, into ``TargetFilter`` (``bridge.estimation.team_filter``): bridges
  that hear every report within the lag agree bit for bit.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from bridge.estimation.exchange import RangeExchange, RangeReport
from bridge.estimation.ranging import RangeSet
from bridge.estimation.team_filter import FilterSpec, TargetFilter
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import range_variance_m2
from bridge.mavlink.ranges import RangeReading

Array = NDArray[np.float64]

TEAM_EPOCH_US = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z: keeps stamps ~1e8 s
POSITION_GAP_S = 0.3  # how far outside the own samples a range may be and still be placed
HISTORY_S = 5.0
PENDING_MAX = 64  # ranges later than the newest own position, waiting for the next one
BRACKET_MAX_S = 1.0  # widest gap between two own positions to place a waiting range in


def team_seconds(team_us: int) -> float:
    return (team_us - TEAM_EPOCH_US) / 1e6


def _f32(x: float | np.floating) -> float:
    return float(np.float32(x))


def peer_report(sysid: int, team_us: int, range_m: float, variance_m2: float,
                ned_m: tuple[float, float, float]) -> RangeReport:  # fmt: skip
    """A peer's measurement as the exchange takes it (the wire's numbers, unchanged)."""
    return RangeReport(sysid, team_seconds(team_us), ned_m, range_m, variance_m2)


class Placed(NamedTuple):
    """An own range placed where the vehicle was: fused already; to send and to log."""

    report: RangeReport
    team_us: int  # the report's team-clock stamp, as the wire carries it
    time_boot_s: float  # the same instant on the autopilot's clock


@dataclass(frozen=True)
class Estimate:
    """What guidance and the log take from the filter at one time (team clock)."""

    t_s: float
    position_ne_m: Array
    velocity_ne_m_s: Array
    cov_ne_m2: Array
    decided: bool


class OnboardTracker:
    """Own ranges in, peers' reports in and out, the team's estimate out."""

    def __init__(
        self,
        sysid: int,
        spec: FilterSpec,
        cfg: MissionConfig,
        prior_mean_ne_m: Array,
        lag_s: float,
    ) -> None:
        self.sysid, self.spec, self.cfg = sysid, spec, cfg
        self.prior_mean = np.asarray(prior_mean_ne_m, dtype=np.float64).reshape(2)
        self.exchange = RangeExchange(lag_s, late_now=spec.model.dim == 2)
        self.filter: TargetFilter | None = None
        self._utc_minus_boot_us: int | None = None
        self._last_boot_ms: int | None = None
        self._positions: deque[tuple[float, Array]] = deque()
        self._pending: deque[tuple[RangeReading, int]] = deque()  # (range, team stamp us)
        self.no_clock = 0
        self.no_position = 0

    # -- inputs -----------------------------------------------------------------------------
    def on_system_time(self, time_unix_usec: int, time_boot_ms: int) -> None:
        """Latch UTC - boot time at the first SYSTEM_TIME (again after a reboot only).

        Latched, not followed: PX4 SITL's UTC is the host's wall clock, which above real
        time runs slower than its boot clock (0.26 s per boot second at 3.8x, measured),
        so following it would step the team clock back every second and make the
        exchange drop what came after as late. Latched, the team clock runs at the
        autopilot's own rate; at real time, as in flight, the two are the same."""
        if time_unix_usec <= 0:
            return
        rebooted = self._last_boot_ms is not None and time_boot_ms < self._last_boot_ms
        self._last_boot_ms = int(time_boot_ms)
        if self._utc_minus_boot_us is None or rebooted:
            self._utc_minus_boot_us = int(time_unix_usec) - int(time_boot_ms) * 1000

    def on_position(self, time_boot_s: float, ned_m: Array) -> list[Placed]:
        """A new own position; the waiting ranges it places (to fuse and send, as from
        :meth:`on_own_range`)."""
        p = self._positions
        before = p[-1][0] if p else None
        if before is not None and time_boot_s <= before:
            if before - time_boot_s <= HISTORY_S:
                return []  # duplicated or reordered on the link: keep the history in order
            p.clear()  # the autopilot rebooted: its clock starts again
            self.no_position += len(self._pending)
            self._pending.clear()
            before = None
        p.append((time_boot_s, np.asarray(ned_m, dtype=np.float64)))
        while p and p[0][0] < time_boot_s - HISTORY_S:
            p.popleft()
        placed = []
        while self._pending and self._pending[0][0].time_boot_s <= time_boot_s:
            reading, us = self._pending.popleft()
            if before is None or time_boot_s - before > BRACKET_MAX_S:
                self.no_position += 1  # a gap in the positions: where it was is a guess
                continue
            q = self.position_at(reading.time_boot_s)
            if q is None:
                self.no_position += 1
                continue
            placed.append(Placed(self._report(reading, us, q), us, reading.time_boot_s))
        return placed

    def team_us(self, time_boot_ms: int) -> int | None:
        if self._utc_minus_boot_us is None:
            return None
        return self._utc_minus_boot_us + int(time_boot_ms) * 1000

    def now_s(self, time_boot_s: float) -> float | None:
        """The team clock now, from the autopilot's boot time now."""
        us = self.team_us(round(time_boot_s * 1000.0))
        return None if us is None else team_seconds(us)

    def position_at(self, time_boot_s: float) -> Array | None:
        p = self._positions
        if not p or time_boot_s < p[0][0] - POSITION_GAP_S:
            return None
        if time_boot_s >= p[-1][0]:
            return p[-1][1] if time_boot_s - p[-1][0] <= POSITION_GAP_S else None
        for (t0, q0), (t1, q1) in itertools.pairwise(p):
            if t0 <= time_boot_s <= t1:
                w = 0.0 if t1 == t0 else (time_boot_s - t0) / (t1 - t0)
                return np.asarray(q0 + w * (q1 - q0))
        return p[0][1]

    def on_own_range(self, reading: RangeReading) -> Placed | None:
        """The range placed and fused (to send to the peers and to log); None
        if it cannot be placed, or not yet (it waits for the next own position)."""
        boot_ms = round(reading.time_boot_s * 1000.0)
        us = self.team_us(boot_ms)
        if us is None:
            self.no_clock += 1
            return None
        p = self._positions
        if p and reading.time_boot_s > p[-1][0] + POSITION_GAP_S:
            if len(self._pending) == PENDING_MAX:
                self._pending.popleft()
                self.no_position += 1
            self._pending.append((reading, us))  # placed by the next own position
            return None
        q = self.position_at(reading.time_boot_s)
        if q is None:
            self.no_position += 1
            return None
        return Placed(self._report(reading, us, q), us, reading.time_boot_s)

    def _report(self, reading: RangeReading, us: int, q: Array) -> RangeReport:
        # float32, as the peers receive it (bridge.mavlink.ranges): every bridge fuses
        # the same numbers, the measuring one included.
        report = RangeReport(
            sysid=self.sysid,
            t_s=team_seconds(us),
            vehicle_ned_m=(_f32(q[0]), _f32(q[1]), _f32(q[2])),
            range_m=_f32(reading.range_m),
            variance_m2=_f32(float(range_variance_m2(np.asarray(reading.range_m), self.cfg))),
        )
        self.exchange.add(report)
        return report

    def on_peer_report(self, report: RangeReport) -> bool:
        return self.exchange.add(report)

    # -- fusion -----------------------------------------------------------------------------
    def update(self, now_s: float) -> int:
        """Fuse what the exchange releases at team time ``now_s``; how many ranges."""
        z = self.exchange.release(now_s)
        m = z.t_s.size
        if m == 0:
            return 0
        if self.filter is None:
            self.filter = TargetFilter(self.spec, self.cfg, self.prior_mean[None, :], z.t_s[0])
        self.filter.fuse(
            RangeSet(
                t_s=z.t_s,
                vehicle_ned_m=z.vehicle_ned_m[None],
                range_m=z.range_m[None],
                variance_m2=z.variance_m2[None],
            )
        )
        return m

    def estimate(self, t_s: float | None = None) -> Estimate | None:
        """The estimate carried to ``t_s`` (default: its own time); None before any range."""
        f = self.filter
        if f is None:
            return None
        t = f.t_s if t_s is None else t_s
        pos, vel = f.at(t)
        return Estimate(
            t_s=t,
            position_ne_m=np.asarray(pos[0]),
            velocity_ne_m_s=np.asarray(vel[0]),
            cov_ne_m2=np.asarray(f.est.cov_ne_m2[0]),
            decided=f.bank is None,
        )
