"""A bank of EKF hypotheses (a Gaussian-sum filter) for the first seconds of tracking.

Why: ranges are a ring-shaped likelihood. One range says "on this circle", two say "at
one of these two points" (mirror images across the line through the vehicles), and a
team that starts on a line (or N = 2, always on a line) has the mirror ambiguity until it
leaves the line. A single EKF started at the prior mean takes whichever side its
linearisation points to; the guidance then flies the team around that point, and a team
flying in line around the mirror point keeps the mirror consistent. Measured before the
bank: 3 to 4 of 100 seeds locked onto a wrong point (N = 2 and 3, 30 m prior).

What: the prior N(m, sigma^2 I) is split into K components on a hexagonal grid
(``rings`` rings of spacing ``spacing`` sigma, K = 1 + 3 rings (rings + 1)), each
N(m_k, (c sigma)^2 I) with weight w_k ~ exp(-|m_k - m|^2 / (2 (1 - c^2) sigma^2)), so
the mixture has the prior's mean and nearly its covariance. Each component is an EKF
(``ekf.update_with_likelihood``); weights follow Bayes' rule,
w_k <- w_k N(z; E[h_k], S_k), kept as normalised logarithms. The estimate is the
mixture's moment match (mean sum w_k m_k, covariance sum w_k (P_k + d_k d_k^T)).

The measurements decide: once the weight of every component further than 3 of the
leading component's standard deviations from it is below ``DECIDED_WEIGHT``, and the
moment match is narrower than ``DECIDED_SD_M`` along every axis, the bank is one mode
and its moment match, a single EKF, replaces it (``bridge.estimation.team_filter``).

Why the width: one mode is not yet one linearisation. Seen in a batch of 4400
three-vehicle runs (30 m prior, b2 = 30 m, 10 m altitude; each run collapsing on its
own, as a bridge's filter does): a run whose truth was 46 m from the prior mean had one
mode after 0.3 s; the single EKF that replaced it grew sure of a point 17 m off (NEES
124 at 2 s, 1800 at 14 s) and ended 0.48 m off with NEES 193. Over
the batch, final NEES exceeded chi-square(2)'s 99.9 % point (13.8) in 0.59 % of the runs.
Kept as a mixture until it is 3 m wide (1, 3 and 10 m were tried on 1000 of the seeds:
2, 2 and 4 runs above 13.8), 0.18 % of the 4400 did, and 1.18 % and 5.16 % exceeded its
99 % and 95 % points (1 % and 5 % for a consistent filter).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.errors import ConfigError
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

DECIDED_WEIGHT = 1e-6
DECIDED_MAHALANOBIS2 = 9.0
DECIDED_SD_M = 3.0


def hex_offsets(rings: int) -> Array:
    """Points of a unit hexagonal grid within ``rings`` rings of the origin, (K, 2)."""
    if rings < 0:
        raise ConfigError("rings", rings, "must be >= 0")
    pts = []
    for a in range(-rings, rings + 1):
        for b in range(-rings, rings + 1):
            if max(abs(a), abs(b), abs(a + b)) <= rings:
                pts.append((a + 0.5 * b, b * math.sqrt(3.0) / 2.0))
    return np.array(pts, dtype=np.float64)


@dataclass(frozen=True)
class Bank:
    """K hypotheses per run: ``log_w`` (..., K) normalised, ``comp`` with mean (..., K, S)."""

    log_w: Array
    comp: TargetEstimate

    @property
    def t_s(self) -> float:
        return self.comp.t_s

    @property
    def weights(self) -> Array:
        return np.asarray(np.exp(self.log_w))


def bank_from_prior(
    mean_ne_m: Array,
    sigma_m: float,
    t_s: float,
    model: MotionModel,
    velocity_sigma_m_s: float = 3.0,
    rings: int = 3,
    spacing: float = 1.0,
    component: float = 0.6,
) -> Bank:
    """Split the prior N(mean, sigma^2 I) into the hexagonal bank (module docstring)."""
    if not 0.0 < component < 1.0:
        raise ConfigError("component", component, "must be in (0, 1)")
    if spacing <= 0:
        raise ConfigError("spacing", spacing, "must be > 0")
    mean = np.asarray(mean_ne_m, dtype=np.float64)
    off = hex_offsets(rings) * spacing * sigma_m
    log_w = -np.sum(off**2, axis=-1) / (2.0 * (1.0 - component**2) * sigma_m**2)
    log_w = log_w - np.logaddexp.reduce(log_w)
    centres = mean[..., None, :] + off
    comp = from_prior(centres, component * sigma_m, t_s, model, velocity_sigma_m_s)
    return Bank(log_w=np.broadcast_to(log_w, centres.shape[:-1]).copy(), comp=comp)


def bank_predict(bank: Bank, t_s: float, model: MotionModel) -> Bank:
    return Bank(log_w=bank.log_w, comp=predict(bank.comp, t_s, model))


def bank_update(bank: Bank, ranges: RangeSet, cfg: MissionConfig) -> Bank:
    """Every component's EKF update and Bayes' rule on the weights."""
    per_comp = RangeSet(
        t_s=ranges.t_s,
        vehicle_ned_m=ranges.vehicle_ned_m[..., None, :, :],
        range_m=ranges.range_m[..., None, :],
        variance_m2=ranges.variance_m2[..., None, :],
    )
    comp, loglik, _ = update_with_likelihood(bank.comp, per_comp, cfg)
    log_w = bank.log_w + loglik
    log_w = log_w - np.logaddexp.reduce(log_w, axis=-1, keepdims=True)
    return Bank(log_w=log_w, comp=comp)


def moment_match(bank: Bank) -> TargetEstimate:
    """The mixture's mean and covariance as one Gaussian (..., S), (..., S, S)."""
    w = bank.weights
    mean = np.einsum("...k,...ks->...s", w, bank.comp.mean)
    d = bank.comp.mean - mean[..., None, :]
    cov = np.einsum("...k,...kij->...ij", w, bank.comp.cov + d[..., :, None] * d[..., None, :])
    return TargetEstimate(t_s=bank.t_s, mean=mean, cov=0.5 * (cov + np.swapaxes(cov, -1, -2)))


def decided(bank: Bank, mixed: TargetEstimate | None = None) -> NDArray[np.bool_]:
    """(...) True where the weight outside 3 sigma of the leading component is negligible
    and the mixture is narrower than ``DECIDED_SD_M`` (module docstring). ``mixed``: the
    bank's moment match, if the caller has it already."""
    top = np.argmax(bank.log_w, axis=-1)[..., None]
    m_top = np.take_along_axis(bank.comp.mean[..., :2], top[..., None], axis=-2)
    p_top = np.take_along_axis(bank.comp.cov_ne_m2, top[..., None, None], axis=-3)
    d = bank.comp.mean[..., :2] - m_top
    m2 = np.einsum("...ki,...ki->...k", d, np.linalg.solve(p_top, d[..., None])[..., 0])
    far = np.where(m2 > DECIDED_MAHALANOBIS2, bank.weights, 0.0).sum(axis=-1)
    mixed = moment_match(bank) if mixed is None else mixed
    widest_m2 = np.linalg.eigvalsh(mixed.cov_ne_m2)[..., -1]
    return np.asarray((far < DECIDED_WEIGHT) & (widest_m2 < DECIDED_SD_M**2))


def reseed(
    est: TargetEstimate,
    lost: NDArray[np.bool_],
    sigma_m: float,
    model: MotionModel,
    velocity_sigma_m_s: float = 3.0,
    rings: int = 3,
) -> Bank:
    """A bank again: where ``lost`` (...), a fresh prior N(x_hat, sigma^2 I) split as in
    ``bank_from_prior``; elsewhere K copies of the estimate, equal weights, which behave
    exactly as the single EKF and count as decided."""
    fresh = bank_from_prior(
        est.position_ne_m, sigma_m, est.t_s, model, velocity_sigma_m_s, rings=rings
    )
    k = fresh.log_w.shape[-1]
    keep_mean = np.broadcast_to(est.mean[..., None, :], fresh.comp.mean.shape)
    keep_cov = np.broadcast_to(est.cov[..., None, :, :], fresh.comp.cov.shape)
    sel = lost[..., None]
    mean = np.where(sel[..., None], fresh.comp.mean, keep_mean)
    cov = np.where(sel[..., None, None], fresh.comp.cov, keep_cov)
    log_w = np.where(sel, fresh.log_w, -np.log(k))
    return Bank(log_w=log_w, comp=TargetEstimate(t_s=est.t_s, mean=mean, cov=cov))
