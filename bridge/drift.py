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

Where v_measured comes from (``source``):

- ``velocity``: the velocity the autopilot reports. It sees wind its loop does not reject.
- ``position``: the velocity of the reported position, (p_k - p_{k-1}) / (t_k - t_{k-1})
  on the autopilot's clock (:class:`PositionRate`). PX4 v1.16 SIH needs it: measured
  against SIH's ground truth at hover, its position estimate stays within 0.06 to 0.22 m
  of the vehicle, but its velocity estimate shows a third of the vehicle's motion (mean
  speed 0.08 to 0.09 m/s against 0.21 to 0.28 m/s). Its velocity loop holds that estimate
  at the command, so the vehicle itself wanders by metres, and only the position shows it
  (docs/mock_autopilot.md, "Vehicle models").

Pure: time and samples are passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bridge.guidance.vectors import clamp_norm

__all__ = [
    "DEFAULT_MAX_M_S",
    "DEFAULT_TAU_S",
    "DRIFT_SOURCES",
    "DriftEstimator",
    "PositionRate",
    "low_pass_clamped",
    "settings",
]

DRIFT_SOURCES = ("velocity", "position")
#: The low pass's time constant by source, s: wind is steady; the drift of PX4 SIH's
#: velocity estimate changes over seconds (docs/guidance.md, "Drift measured from
#: positions": 1 s against 2 s and 0.5 s).
DEFAULT_TAU_S = {"velocity": 5.0, "position": 1.0}
#: The largest drift cancelled by source, m/s: wind may be strong; PX4 SIH's drifts at
#: 0.2 to 0.3 m/s, and on its model a 0.5 m/s cap beat 1 and 2 (docs/guidance.md).
DEFAULT_MAX_M_S = {"velocity": 2.0, "position": 0.5}


def settings(source: str, tau_s: float | None, max_m_s: float | None) -> tuple[float, float]:
    """The low pass's time constant (s) and the cap (m/s) for ``source``: each as given,
    or the source's default where None. The bridge and the batch both read them here."""
    tau = DEFAULT_TAU_S[source] if tau_s is None else float(tau_s)
    cap = DEFAULT_MAX_M_S[source] if max_m_s is None else float(max_m_s)
    return tau, cap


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
                self.estimate_ne_m_s = low_pass_clamped(
                    self.estimate_ne_m_s, err, dt, self.tau_s, self.max_m_s
                )
        self._last_t_s = t_s
        return self.estimate_ne_m_s

    def reset(self) -> None:
        """Forget the estimate (control handed over, stale data, end of mission)."""
        self.estimate_ne_m_s = np.zeros(2)
        self._last_t_s = None


def low_pass_clamped(estimate: Vec, err: Vec, dt_s: float, tau_s: float, max_m_s: float) -> Vec:
    """One step of w_hat' = (err - w_hat) / tau over ``dt_s`` (exact for a held sample),
    then |w_hat| <= max: on (..., 2) arrays, so the batch runs the bridge's own step."""
    alpha = 1.0 - math.exp(-dt_s / tau_s)
    return clamp_norm(estimate + alpha * (err - estimate), max_m_s)


@dataclass
class PositionRate:
    """The velocity of the reported position: successive fixes (autopilot time, north/east
    m) differenced. A fix that is not newer than the last one (a duplicate, a reordered
    datagram, a reboot), comes more than ``max_gap_s`` after it, or lies further from it
    than ``max_speed_m_s`` allows (an estimator's reset jumps metres at once: differenced,
    it would read as tens of m/s and, low-passed, command the clamp in a wrong direction)
    gives no velocity and starts the difference afresh."""

    max_gap_s: float = 1.0
    max_speed_m_s: float = 15.0
    _last: tuple[float, Vec] | None = None

    def update(self, t_s: float, ne_m: Vec) -> Vec | None:
        """Take one fix; the velocity since the previous one, or None."""
        ne = np.asarray(ne_m, dtype=np.float64)
        if not (math.isfinite(t_s) and np.all(np.isfinite(ne))):
            return None
        last, self._last = self._last, (t_s, ne)
        if last is None or not 0.0 < t_s - last[0] <= self.max_gap_s:
            return None
        vel = (ne - last[1]) / (t_s - last[0])
        if float(np.hypot(vel[0], vel[1])) > self.max_speed_m_s:
            return None
        return np.asarray(vel)

    def reset(self) -> None:
        self._last = None
