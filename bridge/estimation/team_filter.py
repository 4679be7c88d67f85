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

Every run of a batch is on its own. A run that has decided while others have not is a
single EKF from then on (its bank rows are still updated, and ignored), updated and
watched for being lost as a lone filter is; a lost run's rows of the bank are seeded
afresh while the others' stay. Row by row the arithmetic does not depend on the batch,
so a run's estimate is, bit for bit, what a bridge's filter (which holds one run)
computes from the same ranges, whatever its batch-mates do. (Before, decided runs
stayed a mixture, and no run could be found lost, until every run of the batch had
decided: one run in 4400 of a 3-vehicle batch ended 1.65 m off with NEES 1684, where
alone it re-seeded at 28 s and ended 0.04 m off.) The bank is dropped once every run
is single.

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
        # While the bank is open: the runs already single EKFs (in self.est; their bank
        # rows are updated and ignored).
        self.single = np.zeros(runs, dtype=bool)
        self.alarm = np.zeros(runs, dtype=int)
        self.reseeds = np.zeros(runs, dtype=int)
        self.fused = 0

    @property
    def t_s(self) -> float:
        return self.est.t_s

    def step(self, z: RangeSet, t_s: float) -> None:
        """Fuse the ranges ``z``, all taken at ``t_s`` (>= the estimate's time)."""
        m = z.range_m.shape[-1]
        single = self.single if self.bank is not None else np.ones_like(self.single)
        est, lost = self.est, np.zeros_like(single)
        if np.any(single):  # the single EKFs, updated as a lone one is (row by row)
            est, _, nis = update_with_likelihood(predict(est, t_s, self.spec.model), z, self.cfg)
            lost = self._watch(nis, m, single)
        if self.bank is not None:
            bank = bank_update(bank_predict(self.bank, t_s, self.spec.model), z, self.cfg)
            mixed = moment_match(bank)  # for a run that decides now, its collapse
            newly = ~single & decided(bank, mixed)
            est = _where(single, est, mixed) if np.any(single) else mixed
            single = single | newly
            if np.all(single) and not np.any(lost):
                self.est, self.bank, self.single, self.t_decided_s = est, None, single, t_s
                self.fused += m
                return
            self.bank = bank
        if np.any(lost):
            fresh = self._reseed(est, lost)
            self.bank = fresh if self.bank is None else _where_bank(lost, fresh, self.bank)
            est = _where(lost, moment_match(self.bank), est)
            single = single & ~lost
        self.est, self.single = est, single
        self.fused += m

    def _watch(self, nis: Array, m: int, watched: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Count the instants in a row a ``watched`` run's NIS per range is too high;
        the runs lost now (their count reset, their re-seed counted)."""
        high = watched & (nis > LOST_NIS_PER_RANGE * m)
        self.alarm = np.where(high, self.alarm + 1, 0)
        lost = self.alarm >= LOST_EPOCHS
        self.reseeds += lost
        self.alarm[lost] = 0
        return np.asarray(lost)

    def _reseed(self, est: TargetEstimate, lost: NDArray[np.bool_]) -> Bank:
        return reseed(
            est,
            lost,
            self.spec.prior_sigma_m,
            self.spec.model,
            self.spec.velocity_prior_sigma_m_s,
            rings=max(self.spec.bank_rings, 1),
        )

    def fuse(self, z: RangeSet) -> None:
        """Fuse ranges taken at any times >= the estimate's, instant by instant."""
        for t in np.unique(z.t_s):
            self.step(z.select(z.t_s == t), float(t))

    def at(self, t_s: float) -> tuple[Array, Array]:
        """(position, velocity) of the estimate carried to ``t_s`` at constant velocity
        (what guidance flies on between measurements)."""
        pos = self.est.position_ne_m + self.est.velocity_ne_m_s * (t_s - self.est.t_s)
        return np.asarray(pos), np.asarray(self.est.velocity_ne_m_s)


def _where(mask: NDArray[np.bool_], a: TargetEstimate, b: TargetEstimate) -> TargetEstimate:
    """Run by run: ``a`` where ``mask`` (...), else ``b`` (both at one time)."""
    assert a.t_s == b.t_s, (a.t_s, b.t_s)
    return TargetEstimate(
        t_s=a.t_s,
        mean=np.where(mask[..., None], a.mean, b.mean),
        cov=np.where(mask[..., None, None], a.cov, b.cov),
    )


def _where_bank(mask: NDArray[np.bool_], a: Bank, b: Bank) -> Bank:
    """Run by run: bank ``a`` where ``mask`` (...), else ``b`` (same K)."""
    return Bank(
        log_w=np.where(mask[..., None], a.log_w, b.log_w),
        comp=TargetEstimate(
            t_s=a.t_s,
            mean=np.where(mask[..., None, None], a.comp.mean, b.comp.mean),
            cov=np.where(mask[..., None, None, None], a.comp.cov, b.comp.cov),
        ),
    )
