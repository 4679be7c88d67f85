"""Drift compensation: estimate a steady velocity-tracking error and cancel it.

The navigation function's guarantees (convergence, no collision) hold for the paper's
single integrator q' = u. A vehicle whose ground velocity differs from the command by a
steady drift w (wind that its velocity loop does not reject, a biased estimator) flies
q' = u + w instead, and the law has no integral action: each vehicle settles where its
command cancels w, and the one-sided spacing term leaves the team unevenly spaced
downwind (docs/sitl.md measured 4.8 deg after 600 s). This is a disturbance observer:

    e      = v_measured - u_sent                (the drift, seen through the autopilot)
    w_hat' = (e - w_hat) / tau                  (first-order low pass)
    u_sent = u_nf - w_hat,  |w_hat| <= max      (what the bridge commands)

Because ``e`` compares the measurement with what was actually sent, the estimate does
not depend on the compensation already applied; with the drift steady, w_hat -> w and
the vehicle again moves as q' = u_nf. An autopilot that tracks its velocity setpoint
(PX4 and ArduPilot do, with integral action) gives e ~ 0 in steady state, so there this
does nothing; its transients pass through a low pass of ``tau`` (5 s by default).
Pure: time and samples are passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["DriftEstimator"]

Vec = NDArray[np.float64]


@dataclass
class DriftEstimator:
    """Low-passed horizontal (N, E) velocity error, m/s, clamped to ``max_m_s``."""

    tau_s: float = 5.0
    max_m_s: float = 2.0
    estimate_ne_m_s: Vec = field(default_factory=lambda: np.zeros(2))
    _last_t_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau_s) and self.tau_s > 0):
            raise ValueError("tau_s must be a finite number > 0")
        if not (math.isfinite(self.max_m_s) and self.max_m_s >= 0):
            raise ValueError("max_m_s must be a finite number >= 0")

    def update(self, t_s: float, measured_ne_m_s: Vec, sent_ne_m_s: Vec) -> Vec:
        """Take one velocity sample at ``t_s`` against the command in force; return w_hat."""
        err = np.asarray(measured_ne_m_s, dtype=np.float64) - np.asarray(sent_ne_m_s)
        if not np.all(np.isfinite(err)):
            return self.estimate_ne_m_s
        if self._last_t_s is not None:
            dt = t_s - self._last_t_s
            if dt > 0:
                alpha = 1.0 - math.exp(-dt / self.tau_s)  # exact for a held sample
                w = self.estimate_ne_m_s + alpha * (err - self.estimate_ne_m_s)
                norm = float(np.hypot(*w))
                if norm > self.max_m_s:
                    w = w * (self.max_m_s / norm)
                self.estimate_ne_m_s = w
        self._last_t_s = t_s
        return self.estimate_ne_m_s

    def reset(self) -> None:
        """Forget the estimate (control handed over, stale data, end of mission)."""
        self.estimate_ne_m_s = np.zeros(2)
        self._last_t_s = None
