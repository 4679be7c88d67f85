"""The target filter a team runs: bank until the ranges decide, then one EKF, re-seeded
when the ranges disagree with it. One implementation for the batch (many runs at once)
and for every bridge (one run).

- Start: the prior N(mean, sigma^2 I) split into a bank of EKFs on a hexagonal grid
  (``bank``), so that the mirror ambiguity of vehicles on a line (two places fit the
  ranges equally) and the N = 2 case are carried as hypotheses until motion decides
  them, instead of being settled by the linearisation on the wrong side.
- Decided (no weight outside 3 sigma of the leading component): the bank collapses to
  one EKF (``ekf``).
- Lost: if the normalised innovation squared per range stays above
  ``LOST_NIS_PER_RANGE`` for ``LOST_EPOCHS`` consecutive measurement instants (a
  consistent filter gives chi-square(M) / M, mean 1), a bank is seeded again around the
  estimate and the measurements decide anew.

Pure: numpy only, time an argument. Measurement instants are fused in time order;
ranges taken at one instant are fused jointly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.estimation.bank import (
    Bank,
    bank_from_prior,
    bank_predict,
    bank_update,
    collapse,
    decided,
    moment_match,
    reseed,
)
from bridge.estimation.ekf import (
    MotionModel,
    TargetEstimate,
    from_prior,
    predict,
    update_with_likelihood,
)
from bridge.estimation.ranging import RangeSet
from bridge.guidance.config import MissionConfig

Array = NDArray[np.float64]

# A consistent filter's NIS / M is chi-square(M) / M: above 4 with probability 2 % for
# M = 2 and far less for more; 10 instants in a row, never.
LOST_NIS_PER_RANGE = 4.0
LOST_EPOCHS = 10


@dataclass(frozen=True)
class FilterSpec:
    """What the filter assumes: the prior's spread, the motion model, the bank's size."""

    prior_sigma_m: float
    model: MotionModel
    velocity_prior_sigma_m_s: float = 3.0
    bank_rings: int = 3


class TargetFilter:
    """The team's estimate of the target, for ``R`` runs at once (``prior_mean`` (R, 2))."""

    def __init__(
        self, spec: FilterSpec, cfg: MissionConfig, prior_mean_ne_m: Array, t0_s: float
    ) -> None:
        self.spec, self.cfg = spec, cfg
        mean = np.asarray(prior_mean_ne_m, dtype=np.float64)
        self.prior = from_prior(
            mean, spec.prior_sigma_m, float(t0_s), spec.model, spec.velocity_prior_sigma_m_s
        )
        self.est: TargetEstimate = self.prior
        self.bank: Bank | None = None
        if spec.bank_rings > 0:
            self.bank = bank_from_prior(
                mean,
                spec.prior_sigma_m,
                float(t0_s),
                spec.model,
                spec.velocity_prior_sigma_m_s,
                rings=spec.bank_rings,
            )
            self.est = moment_match(self.bank)
        self.t_decided_s: float | None = None if self.bank is not None else float(t0_s)
        runs = mean.shape[:-1]
        self.alarm = np.zeros(runs, dtype=int)
        self.reseeds = np.zeros(runs, dtype=int)
        self.fused = 0

    @property
    def t_s(self) -> float:
        return self.est.t_s

    def step(self, z: RangeSet, t_s: float) -> None:
        """Fuse the ranges ``z``, all taken at ``t_s`` (>= the estimate's time)."""
        model = self.spec.model
        m = z.range_m.shape[-1]
        if self.bank is not None:
            self.bank = bank_update(bank_predict(self.bank, t_s, model), z, self.cfg)
            if np.all(decided(self.bank)):
                self.est, self.bank, self.t_decided_s = collapse(self.bank), None, t_s
            else:
                self.est = moment_match(self.bank)
        else:
            self.est, _, nis = update_with_likelihood(predict(self.est, t_s, model), z, self.cfg)
            self.alarm = np.where(nis > LOST_NIS_PER_RANGE * m, self.alarm + 1, 0)
            lost = self.alarm >= LOST_EPOCHS
            if np.any(lost):
                self.bank = reseed(
                    self.est,
                    lost,
                    self.spec.prior_sigma_m,
                    model,
                    self.spec.velocity_prior_sigma_m_s,
                    rings=max(self.spec.bank_rings, 1),
                )
                self.est = moment_match(self.bank)
                self.reseeds += lost
                self.alarm[lost] = 0
        self.fused += m

    def fuse(self, z: RangeSet) -> None:
        """Fuse ranges taken at any times >= the estimate's, instant by instant."""
        for t in np.unique(z.t_s):
            self.step(z.select(z.t_s == t), float(t))

    def at(self, t_s: float) -> tuple[Array, Array]:
        """(position, velocity) of the estimate carried to ``t_s`` at constant velocity
        (what guidance flies on between measurements)."""
        pos = self.est.position_ne_m + self.est.velocity_ne_m_s * (t_s - self.est.t_s)
        return np.asarray(pos), np.asarray(self.est.velocity_ne_m_s)
