"""The simulation clock: simulated seconds as a function of wall-clock seconds.

``sim = (wall - wall0) * speed``. Pure: the caller passes the wall time it read (the
shell uses ``time.monotonic()``), so tests can drive it by hand.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SimClock"]


@dataclass(frozen=True)
class SimClock:
    """Maps wall time to simulated time at a fixed speed factor."""

    wall0_s: float
    speed: float = 1.0

    def sim(self, wall_s: float) -> float:
        """Simulated seconds since start at wall time ``wall_s``."""
        return (wall_s - self.wall0_s) * self.speed

    def wall(self, sim_s: float) -> float:
        """Wall time at which the simulation reaches ``sim_s``."""
        return self.wall0_s + sim_s / self.speed
