"""The autopilot's clock (``time_boot_ms``) as seen from the bridge, never stepping back.

Every stamped message says what the autopilot's clock read when it was sent; it arrives
some delay later. Re-anchoring on each message (sim = stamp + time since it arrived)
steps the estimate back whenever a message was delayed more than the one before it; at
``--speed 10`` a 80 ms scheduling stall on a busy machine is 0.8 s of simulated time, and
flight-log records went back by that much. Since the delay is never negative, each
message gives a lower bound on the offset between the two clocks,
``offset >= stamp - arrival``, and the least delayed message gives the best one. So the
estimate keeps the largest offset seen, which only moves forward in time.

Two things make it let go of that maximum: the clocks may run at slightly different rates
(``slew``: the kept offset decays by this fraction of elapsed time, 1 % by default, far
above a crystal's drift yet slow enough that the estimate still never goes back), and the
autopilot may reboot (a stamp more than ``reset_s`` older than the newest stamp seen
restarts it; the one step back this causes is reported). Late delivery cannot look like a
reboot: a delayed message carries a stamp older than the estimate, not older than the
messages that came before it. Pure: time is passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BootClock"]


@dataclass
class BootClock:
    """Estimate of the autopilot's time (s since its boot) from the local clock ``now_s``."""

    slew: float = 0.01
    reset_s: float = 5.0
    _offset_s: float | None = None
    _at_s: float = 0.0
    _newest_stamp_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.slew < 1.0:
            raise ValueError("slew must be in [0, 1): the estimate must never go back")
        if self.reset_s <= 0.0:
            raise ValueError("reset_s must be > 0")

    @property
    def synced(self) -> bool:
        return self._offset_s is not None

    def _kept(self, now_s: float) -> float:
        assert self._offset_s is not None
        return self._offset_s - self.slew * max(now_s - self._at_s, 0.0)

    def observe(self, time_boot_ms: int, now_s: float) -> bool:
        """Take a stamp received at ``now_s``; True if it restarted the clock (reboot)."""
        stamp = time_boot_ms / 1000.0
        offset = stamp - now_s
        if self._offset_s is None or stamp < self._newest_stamp_s - self.reset_s:
            rebooted = self._offset_s is not None
            self._offset_s, self._at_s, self._newest_stamp_s = offset, now_s, stamp
            return rebooted
        self._newest_stamp_s = max(self._newest_stamp_s, stamp)
        self._offset_s, self._at_s = max(offset, self._kept(now_s)), now_s
        return False

    def time_s(self, now_s: float) -> float | None:
        """The autopilot's time now; None before the first stamp."""
        if self._offset_s is None:
            return None
        return now_s + self._kept(now_s)
