"""The daemon's clock: simulation seconds that run at the autopilot's own rate.

Every timeout and rate of the bridge is in simulation seconds. Counting wall time x the
requested speed factor is wrong whenever the simulator does not reach that factor: a
real PX4 SIH asked for 5x ran at 4.63x here, and three of them with their bridges ran
slower still, so bridges counting wall x 5 saw their own position "0.6 s old" and a
heartbeat "3.2 s" late that were neither, and stopped commanding.

``RateClock`` therefore measures the rate of the autopilot's clock (``time_boot_ms``
over wall time, across a window of recent stamps) and runs at that rate; before any
stamp, and when stamps stop (a dead or stalled autopilot, which the link timeout must
still notice), it runs at the last rate known, first the nominal one. The reading is
continuous and never steps back: a new rate applies from the moment it is measured.
The phase of the autopilot's clock is :class:`bridge.boottime.BootClock`'s business.
Pure: wall time is passed in.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

__all__ = ["MonotonicRateClock", "RateClock"]


@dataclass
class RateClock:
    """Simulation seconds at the measured rate of the autopilot's clock.

    ``nominal``: the rate before it is measured (the requested speed factor).
    ``window_s``: stamps of the last this-many wall seconds are used;
    ``min_span_s``: the rate is measured once they span at least this much.
    The measured rate is kept within [``nominal`` / 50, 3 ``nominal``]."""

    nominal: float = 1.0
    window_s: float = 4.0
    min_span_s: float = 1.0
    _anchor_wall_s: float | None = None
    _anchor_t_s: float = 0.0
    _rate: float = field(init=False)
    _samples: deque[tuple[float, float]] = field(default_factory=deque)

    def __post_init__(self) -> None:
        if not self.nominal > 0.0:
            raise ValueError("nominal rate must be > 0")
        if not 0.0 < self.min_span_s < self.window_s:
            raise ValueError("need 0 < min_span_s < window_s")
        self._rate = self.nominal

    @property
    def rate(self) -> float:
        """Simulation seconds per wall second, as now used."""
        return self._rate

    def now(self, wall_s: float) -> float:
        if self._anchor_wall_s is None:
            self._anchor_wall_s = wall_s
        return self._anchor_t_s + self._rate * max(wall_s - self._anchor_wall_s, 0.0)

    def observe(self, stamp_s: float, wall_s: float) -> None:
        """Take one autopilot time stamp (s since its boot) received at ``wall_s``."""
        s = self._samples
        if s and stamp_s < s[-1][1] - 1.0:
            s.clear()  # the autopilot rebooted: its old stamps say nothing of its rate
        if s and stamp_s <= s[-1][1]:
            return  # a repeat or a late one: no new information
        s.append((wall_s, stamp_s))
        while s and s[0][0] < wall_s - self.window_s:
            s.popleft()
        span = s[-1][0] - s[0][0]
        if span < self.min_span_s:
            return
        rate = (s[-1][1] - s[0][1]) / span
        rate = min(max(rate, self.nominal / 50.0), 3.0 * self.nominal)
        t = self.now(wall_s)
        self._anchor_wall_s, self._anchor_t_s, self._rate = wall_s, t, rate


class MonotonicRateClock:
    """A ``RateClock`` read against ``time.monotonic`` (the daemon's edge)."""

    def __init__(self, nominal: float = 1.0) -> None:
        self.clock = RateClock(nominal)
        self.clock.now(time.monotonic())

    def __call__(self) -> float:
        return self.clock.now(time.monotonic())

    @property
    def rate(self) -> float:
        return self.clock.rate

    def observe(self, stamp_s: float) -> None:
        self.clock.observe(stamp_s, time.monotonic())
