"""The velocity setpoint a bridge sends: the navigation-function law and what wraps it.

Pure: no sockets, no clocks, no logging; time (the autopilot's, in seconds) is passed in.
The daemon calls :meth:`SetpointLaw.guidance` once per own position sample; top to bottom:

1. ``u = nf_step(q_i, neighbours, target)``: the decentralised NF gradient step
   (``bridge/guidance``; docs/guidance.md), plus the target's estimated velocity as
   feed-forward when it moves;
2. law ``shaped`` only: :class:`~bridge.guidance.shaping.CommandShaper` limits the
   acceleration and the closing speed towards every other vehicle (docs/guidance.md);
3. ``--drift-compensation`` only: ``u - w_hat``, the drift estimate of
   :class:`~bridge.drift.DriftEstimator`, updated from the own velocity measured while
   the previous guidance setpoint was in force (the autopilot's, or that of its reported
   position: ``--drift-source``);
4. the vertical channel holds the mission altitude; both channels are clamped
   (:func:`~bridge.safety.limit_velocity`); the nose points at the target.

Hover and climb setpoints (start-up, stale position, end action) restart the shaping and
the drift estimate, so that they never integrate across a command that was not theirs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.config import BridgeConfig
from bridge.drift import DriftEstimator
from bridge.errors import ConfigError
from bridge.frames import yaw_towards_rad
from bridge.guidance import NFStep, nf_step
from bridge.guidance.shaping import CommandShaper
from bridge.safety import altitude_hold_vz_m_s, limit_velocity

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class GuidanceInputs:
    """What one guidance step sees. Positions in the mission frame (m, north/east)."""

    t_s: float  # autopilot time of the step
    own_ne_m: Vec
    rel_alt_m: float | None
    neighbours_ne_m: Vec  # (K, 2): the team's other members
    obstacles_ne_m: Vec  # (L, 2): vehicles no longer in the team, still avoided
    target_ne_m: Vec
    target_vel_ne_m_s: Vec  # feed-forward (zero for a fixed target)
    #: the latest own velocity sample (its time, north/east m/s), for the drift estimate
    measured: tuple[float, Vec] | None = None


@dataclass(frozen=True)
class GuidanceSetpoint:
    vel_ned_m_s: Vec
    yaw_rad: float
    step: NFStep
    #: set when the team size changed and the mission does not fit it (warn, fly on)
    team_warning: str | None = None


class SetpointLaw:
    """The guidance setpoint and the state it carries from one step to the next."""

    def __init__(self, cfg: BridgeConfig) -> None:
        self.cfg = cfg
        self.mission = cfg.mission
        self.shaper = CommandShaper(cfg.mission) if cfg.mission.law == "shaped" else None
        self.drift = (
            DriftEstimator(cfg.drift_time_constant_s, cfg.drift_limit_m_s)
            if cfg.drift_compensation
            else None
        )
        self._shaped_at_s: float | None = None
        self._drift_at_s = -np.inf
        #: the horizontal guidance command in force; None after a hover or climb setpoint
        self._in_force_ne: Vec | None = None
        self._team_checked: int | None = None

    def reset(self) -> None:
        """A setpoint other than guidance goes out (or none): restart shaping and drift."""
        self._in_force_ne = None
        if self.drift is not None:
            self.drift.reset()
            self._drift_at_s = -np.inf
        if self.shaper is not None:
            self.shaper.reset()
            self._shaped_at_s = None

    def yaw_rad(self, own_ne_m: Vec | None, target_ne_m: Vec) -> float:
        return 0.0 if own_ne_m is None else yaw_towards_rad(own_ne_m, target_ne_m)

    def vz_m_s(self, rel_alt_m: float | None) -> float:
        if rel_alt_m is None:
            return 0.0
        c = self.cfg
        return altitude_hold_vz_m_s(rel_alt_m, c.altitude_m, c.altitude_gain_1_s, c.climb_speed_m_s)

    def hover(self, own_ne_m: Vec | None, target_ne_m: Vec) -> tuple[Vec, float]:
        """Zero velocity, not even the altitude hold (closing a loop on an old altitude
        oscillates)."""
        self.reset()
        return np.zeros(3), self.yaw_rad(own_ne_m, target_ne_m)

    def climb(self, own_ne_m: Vec, rel_alt_m: float | None, target_ne_m: Vec) -> tuple[Vec, float]:
        """Hold position horizontally, climb or descend to the mission altitude."""
        self.reset()
        return np.array([0.0, 0.0, self.vz_m_s(rel_alt_m)]), self.yaw_rad(own_ne_m, target_ne_m)

    def guidance(self, g: GuidanceInputs) -> GuidanceSetpoint:
        warning = self._check_team(len(g.neighbours_ne_m) + 1)
        step = nf_step(g.own_ne_m, g.neighbours_ne_m, g.target_ne_m, self.mission, g.obstacles_ne_m)
        vel_ne = np.asarray(step.vel_ne_m_s, dtype=np.float64) + g.target_vel_ne_m_s
        if self.shaper is not None:
            dt = 0.0 if self._shaped_at_s is None else g.t_s - self._shaped_at_s
            self._shaped_at_s = g.t_s
            others = np.concatenate(
                [np.reshape(g.neighbours_ne_m, (-1, 2)), np.reshape(g.obstacles_ne_m, (-1, 2))]
            )
            valid = np.ones(others.shape[0], dtype=bool)
            vel_ne = self.shaper.step(vel_ne, g.own_ne_m, others, valid, dt)
        vel_ne = self._compensate(vel_ne, g.measured)
        vel = np.array([vel_ne[0], vel_ne[1], self.vz_m_s(g.rel_alt_m)], dtype=np.float64)
        vel = limit_velocity(vel, self.mission.max_speed_m_s, self.cfg.climb_speed_m_s)
        self._in_force_ne = vel[:2].copy()
        return GuidanceSetpoint(vel, self.yaw_rad(g.own_ne_m, g.target_ne_m), step, warning)

    def _compensate(self, vel_ne_m_s: Vec, measured: tuple[float, Vec] | None) -> Vec:
        """u_sent = u_nf - w_hat (bridge/drift.py), updated with each new own-velocity
        sample against the guidance setpoint in force when it was measured."""
        if self.drift is None:
            return vel_ne_m_s
        if (
            self._in_force_ne is not None
            and measured is not None
            and measured[0] > self._drift_at_s
        ):
            self.drift.update(measured[0], measured[1], self._in_force_ne)
            self._drift_at_s = measured[0]
        return np.asarray(vel_ne_m_s - self.drift.estimate_ne_m_s)

    def _check_team(self, n_team: int) -> str | None:
        if n_team == self._team_checked:
            return None
        self._team_checked = n_team
        try:
            self.mission.check_team(n_team)
        except ConfigError as exc:
            return f"team of {n_team} does not fit: {exc}"
        return None
