"""The hypothesis bank: it represents the prior, and it resolves a start line's mirror
ambiguity that a single EKF gets wrong."""

from __future__ import annotations

import numpy as np

from bridge.estimation import RangeSet, StaticTarget, TargetEstimate, from_prior
from bridge.estimation.bank import (
    DECIDED_SD_M,
    bank_from_prior,
    bank_predict,
    bank_update,
    decided,
    hex_offsets,
    moment_match,
    reseed,
)
from bridge.estimation.ranging import slant_range_m
from bridge.guidance import MissionConfig

CFG = MissionConfig()


def test_bank_has_the_priors_moments() -> None:
    assert hex_offsets(3).shape == (37, 2)
    bank = bank_from_prior(np.array([10.0, -5.0]), 30.0, 0.0, StaticTarget())
    m = moment_match(bank)
    np.testing.assert_allclose(m.position_ne_m, [10.0, -5.0], atol=1e-9)
    np.testing.assert_allclose(m.cov, 900.0 * np.eye(2), atol=5.0)
    assert not decided(bank)
    np.testing.assert_allclose(bank.weights.sum(), 1.0)


def test_bank_keeps_both_mirror_points_until_the_line_is_left() -> None:
    # Two vehicles on a line measure for 5 s: the target and its mirror across the line
    # fit equally, and the prior mean is on the mirror's side. The bank keeps both (its
    # mean between them, a wide cross-line spread) until a third vehicle joins off the
    # line, whose ranges decide. (A single EKF fooled by a nearly collinear start, from a
    # real seed, is in tests/sitl/test_tracking.py.)
    truth = np.array([0.0, -20.0])
    line = np.array([[-40.0, 0.0, -20.0], [40.0, 0.0, -20.0]])
    third = np.array([[0.0, -70.0, -20.0]])
    model = StaticTarget()
    bank = bank_from_prior(np.array([0.0, 12.0]), 30.0, 0.0, model)
    rng = np.random.default_rng(2)
    for k in range(200):
        t = 0.1 * k
        ned = line if k < 50 else np.concatenate([line, third])
        s = slant_range_m(ned, truth)
        z = s + np.sqrt(CFG.b1 * (CFG.radius_m - s) ** 2 + CFG.sigma0_m2) * rng.standard_normal(
            s.shape
        )
        rs = RangeSet(np.full(len(ned), t), ned, z, np.ones_like(z))
        bank = bank_update(bank_predict(bank, t, model), rs, CFG)
        if k == 49:
            mid = moment_match(bank)
            # Ambiguous: the bank's mean sits between the two mirror points.
            assert abs(mid.position_ne_m[1]) < 15.0 and mid.cov_ne_m2[1, 1] > 100.0
    assert np.linalg.norm(moment_match(bank).position_ne_m - truth) < 1.0
    assert bool(decided(bank))


def test_reseed_restarts_only_the_lost_runs() -> None:
    model = StaticTarget()
    est = from_prior(np.array([[1.0, 2.0], [30.0, -4.0]]), 0.5, 3.0, model)
    bank = reseed(est, np.array([False, True]), 30.0, model)
    assert bank.comp.mean.shape == (2, 37, 2) and bank.t_s == 3.0
    # Run 0 keeps its estimate in every slot (it behaves as the single EKF, decided);
    # run 1 is a fresh prior of 30 m around its estimate (undecided).
    np.testing.assert_allclose(moment_match(bank).mean[0], [1.0, 2.0])
    np.testing.assert_allclose(moment_match(bank).cov[0], est.cov[0], atol=1e-12)
    np.testing.assert_allclose(moment_match(bank).mean[1], [30.0, -4.0], atol=1e-9)
    assert moment_match(bank).cov[1, 0, 0] > 800.0
    np.testing.assert_array_equal(decided(bank), [True, False])


def test_one_mode_is_decided_only_once_it_is_narrow() -> None:
    # One mode 5 m wide is one hypothesis but not yet one linearisation: it stays a
    # bank until it is narrower than DECIDED_SD_M (the module docstring says why).
    model = StaticTarget()
    wide = from_prior(np.array([[1.0, 2.0], [1.0, 2.0]]), 1.0, 0.0, model)
    cov = np.stack([np.diag([25.0, 1.0]), np.diag([1.0, 0.99 * DECIDED_SD_M**2])])
    est = TargetEstimate(t_s=0.0, mean=wide.mean, cov=cov)
    bank = reseed(est, np.array([False, False]), 30.0, model)  # K copies of each
    np.testing.assert_array_equal(decided(bank), [False, True])
