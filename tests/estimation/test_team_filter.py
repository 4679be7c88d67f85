"""TargetFilter on a batch: each run is, bit for bit, what a bridge's filter (one run)
computes from the same ranges, whatever its batch-mates do.

Two runs share the batch. Run A: three vehicles evenly on the circle about its target,
so its bank decides within seconds. Run B: three vehicles on a line, so its bank keeps
the target and the target's mirror image across the line for as long as they stay
there, and never decides.
"""

from __future__ import annotations

import numpy as np
import pytest

from bridge.estimation import ConstantVelocity, MotionModel, StaticTarget
from bridge.estimation.ranging import simulate_ranges
from bridge.estimation.team_filter import FilterSpec, TargetFilter
from bridge.guidance import MissionConfig

CFG = MissionConfig(radius_m=30.0)
# Both kinds of state: a fixed target's (predict is the identity) and a moving one's.
MODELS: list[MotionModel] = [StaticTarget(), ConstantVelocity(1e-4)]
DOWN = -10.0
TRUTH_A = np.array([0.0, 0.0])
TRUTH_B = np.array([30.0, 0.0])
_angles = np.radians([0.0, 120.0, 240.0])
ON_CIRCLE = np.stack([30.0 * np.cos(_angles), 30.0 * np.sin(_angles), np.full(3, DOWN)], -1)
ON_LINE = np.array([[0.0, -20.0, DOWN], [0.0, 0.0, DOWN], [0.0, 20.0, DOWN]])
PRIOR_OFFSET = np.array([5.0, -5.0])
DT_S = 0.1


def _fly(
    runs: list[tuple[np.ndarray, np.ndarray]], instants: int, model: MotionModel, seed: int = 1
) -> tuple[TargetFilter, list[np.ndarray], list[np.ndarray]]:
    """Fuse ``instants`` range epochs for runs of (vehicles (3, 3), truth at each instant
    (instants, 2)); the estimate's mean and covariance after each, (R, 2) and (R, 2, 2).
    Each run's noise comes from its own stream, so a run's ranges do not depend on the
    batch it is in."""
    prior = np.stack([truth[0] + PRIOR_OFFSET for _, truth in runs])
    f = TargetFilter(FilterSpec(prior_sigma_m=30.0, model=model), CFG, prior, 0.0)
    noise = [
        np.random.default_rng([seed, i]).standard_normal((instants, 3)) for i in range(len(runs))
    ]
    means, covs = [], []
    for k in range(instants):
        t = (k + 1) * DT_S
        ned = np.stack([q for q, _ in runs])
        truth = np.stack([tr[k] for _, tr in runs])
        n = np.stack([nz[k] for nz in noise])
        f.step(simulate_ranges(np.full(3, t), ned, truth, n, CFG), t)
        means.append(f.est.position_ne_m.copy())
        covs.append(f.est.cov_ne_m2.copy())
    return f, means, covs


def _still(truth: np.ndarray, instants: int) -> np.ndarray:
    return np.broadcast_to(truth, (instants, 2))


@pytest.mark.parametrize("model", MODELS, ids=["static", "cv"])
def test_a_decided_run_is_the_same_alone_and_beside_an_undecided_one(model: MotionModel) -> None:
    k = 200
    alone, mean_a, cov_a = _fly([(ON_CIRCLE, _still(TRUTH_A, k))], k, model)
    batch, mean_b, cov_b = _fly(
        [(ON_CIRCLE, _still(TRUTH_A, k)), (ON_LINE, _still(TRUTH_B, k))], k, model
    )
    assert alone.bank is None and alone.t_decided_s is not None and alone.t_decided_s < 5.0
    assert batch.bank is not None  # run B still holds both of its mirror points
    for t in range(k):
        np.testing.assert_array_equal(mean_b[t][0], mean_a[t][0])
        np.testing.assert_array_equal(cov_b[t][0], cov_a[t][0])
    assert np.linalg.norm(mean_b[-1][0] - TRUTH_A) < 1.0


@pytest.mark.parametrize("model", MODELS, ids=["static", "cv"])
def test_a_lost_run_is_reseeded_while_its_batch_mate_is_still_undecided(model: MotionModel) -> None:
    # Run A's target jumps 20 m at 10 s, after its bank has decided: its innovations
    # say so, it gets a fresh bank about its estimate and finds the target again, all
    # while run B's bank is still open (before, no run could be found lost until every
    # run of the batch had decided).
    k = 400
    jumped = TRUTH_A + np.array([14.0, 14.0])
    path = np.array([TRUTH_A if i < 100 else jumped for i in range(k)])
    f, mean, _ = _fly([(ON_CIRCLE, path), (ON_LINE, _still(TRUTH_B, k))], k, model)
    assert f.bank is not None
    assert f.reseeds.tolist() == [1, 0]
    assert np.linalg.norm(mean[99][0] - TRUTH_A) < 1.0  # tracked before the jump
    assert np.linalg.norm(mean[-1][0] - path[-1]) < 1.0  # and again after it
    # Alone, run A does the same, instant by instant.
    alone, mean_alone, _ = _fly([(ON_CIRCLE, path)], k, model)
    assert alone.reseeds.tolist() == [1]
    for t in range(k):
        np.testing.assert_array_equal(mean[t][0], mean_alone[t][0])
