"""The PCRLB: the fixed-target closed form, the recursion with a motion model, and the
bound against the filter's own covariance and errors on a small seeded batch."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.estimation import (
    ConstantVelocity,
    RangeSet,
    StaticTarget,
    bound_from_prior,
    bound_predict,
    bound_update,
    from_prior,
    predict,
    slant_fim,
    update,
)
from bridge.estimation.ranging import simulate_ranges
from bridge.guidance import MissionConfig

CFG = MissionConfig()


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (6, 4, 3), elements=st.floats(-150.0, 150.0)), st.floats(2.0, 50.0))
def test_fixed_target_bound_is_prior_plus_summed_fim(paths: np.ndarray, sigma: float) -> None:
    paths[..., 2] = -np.abs(paths[..., 2]) / 5
    truth = np.array([3.0, -1.0])
    prior = from_prior(np.zeros(2), sigma, 0.0, StaticTarget())
    b = bound_from_prior(prior)
    for k, ned in enumerate(paths):
        b = bound_update(bound_predict(b, 0.1 * k, StaticTarget()), ned, truth, CFG)
    info = np.eye(2) / sigma**2 + slant_fim(paths.reshape(-1, 3), truth, CFG).sum(axis=0)
    np.testing.assert_allclose(b.info, info, rtol=1e-12)
    np.testing.assert_allclose(b.position_bound_m(), np.sqrt(np.trace(np.linalg.inv(info))))


def test_recursion_with_zero_process_noise_equals_the_batch_information() -> None:
    # CV, q = 0: the state at t_k is F(t_k) x0, so the information about x0 is
    # prior + sum F^T H^T R^-1 H F.
    model = ConstantVelocity(0.0)
    prior = from_prior(np.zeros(2), 10.0, 0.0, model, velocity_sigma_m_s=2.0)
    b = bound_from_prior(prior)
    info0 = np.linalg.inv(prior.cov)
    x0 = np.array([1.0, 2.0, 0.5, -0.3])
    direct = info0.copy()
    rng = np.random.default_rng(0)
    for k in range(1, 8):
        t = 0.5 * k
        f, _ = model.transition(t)
        x = f @ x0
        ned = np.concatenate([rng.uniform(-80, 80, (3, 2)), np.full((3, 1), -20.0)], axis=1)
        b = bound_update(bound_predict(b, t, model), ned, x[:2], CFG)
        j = np.zeros((4, 4))
        j[:2, :2] = slant_fim(ned, x[:2], CFG).sum(axis=0)
        direct = direct + f.T @ j @ f
    # Express the recursive bound at t = 3.5 back at t = 0 and compare.
    f, _ = model.transition(3.5)
    np.testing.assert_allclose(f.T @ b.info @ f, direct, rtol=1e-8)


def test_bound_is_below_the_filter_on_a_seeded_batch() -> None:
    # 200 runs, fixed target at truth drawn from the prior, 4 vehicles on a ring around
    # the prior mean: the filter's covariance and its mean squared error sit above the bound.
    rng = np.random.default_rng(5)
    runs, sigma = 200, 5.0
    truth = sigma * rng.standard_normal((runs, 2))
    est = from_prior(np.zeros((runs, 2)), sigma, 0.0, StaticTarget())
    b = bound_from_prior(est)
    for k in range(40):
        ang = 0.05 * k + np.pi / 2 * np.arange(4)
        ned = np.stack([55 * np.cos(ang), 55 * np.sin(ang), np.full(4, -20.0)], axis=-1)
        ned = np.broadcast_to(ned, (runs, 4, 3))
        z = simulate_ranges(np.full(4, 0.1 * k), ned, truth, rng.standard_normal((runs, 4)), CFG)
        est = update(predict(est, 0.1 * k, StaticTarget()), z, CFG)
        b = bound_update(b, ned, truth, CFG)
    bound_tr = np.trace(b.covariance(), axis1=-2, axis2=-1)
    filt_tr = np.trace(est.cov_ne_m2, axis1=-2, axis2=-1)
    mse = np.sum((est.position_ne_m - truth) ** 2, axis=-1)
    assert np.mean(filt_tr) >= np.mean(bound_tr)
    assert np.all(filt_tr >= bound_tr * 0.999)
    # The MSE is a 200-sample estimate (std about 7 %): the bound holds with margin.
    assert np.mean(mse) >= 0.85 * np.mean(bound_tr)
    assert isinstance(z, RangeSet)
