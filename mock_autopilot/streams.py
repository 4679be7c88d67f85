"""Telemetry stream scheduling on simulated time (SET_MESSAGE_INTERVAL semantics).

Each stream has an interval in simulated seconds (0 = off). :meth:`StreamScheduler.due`
returns the streams whose time has come; the next deadline advances by whole intervals
so a stream keeps its phase, and a stream that fell behind (a slow wall-clock tick) is
sent once and re-phased rather than bursting.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

__all__ = ["MIN_INTERVAL_S", "StreamScheduler"]

#: Fastest stream accepted (simulated seconds); faster requests are clamped.
MIN_INTERVAL_S = 0.001


class StreamScheduler:
    """Per-message-name deadlines; pure (time is passed in)."""

    def __init__(self, rates_hz: Mapping[str, float], now_s: float) -> None:
        self._defaults = {name: _interval(hz) for name, hz in rates_hz.items()}
        self.interval_s: dict[str, float] = dict(self._defaults)
        self._next_s: dict[str, float] = {name: now_s for name in self._defaults}

    def knows(self, name: str) -> bool:
        return name in self._defaults

    def set_interval(self, name: str, interval_s: float | None, now_s: float) -> None:
        """Set ``name``'s interval: ``None`` = personality default, 0 = off."""
        if interval_s is None:
            value = self._defaults[name]
        elif interval_s <= 0.0:
            value = 0.0
        else:
            value = max(interval_s, MIN_INTERVAL_S)
        self.interval_s[name] = value
        self._next_s[name] = now_s

    def due(self, now_s: float) -> list[str]:
        """Names to send at ``now_s``, in table order."""
        out = []
        for name, interval in self.interval_s.items():
            if interval <= 0.0:
                continue
            nxt = self._next_s[name]
            if now_s + 1e-9 >= nxt:
                out.append(name)
                nxt += interval
                if nxt <= now_s:
                    nxt = now_s + interval
                self._next_s[name] = nxt
        return out

    def next_deadline(self) -> float:
        """Earliest deadline over active streams (``inf`` when all are off)."""
        times = [self._next_s[n] for n, i in self.interval_s.items() if i > 0.0]
        return min(times) if times else math.inf


def _interval(hz: float) -> float:
    return 1.0 / hz if hz > 0.0 else 0.0
