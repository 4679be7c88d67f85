"""The target EKF: covariance properties, order independence, known-truth convergence,
the likelihood against its direct formula, and time-order errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.estimation import (
    ConstantVelocity,
    CoordinatedTurn,
    RangeSet,
    StaticTarget,
    from_prior,
    fuse,
    nees,
    predict,
    update,
)
from bridge.estimation.ekf import (
    EstimationError,
    StaleMeasurement,
    expected_variance_m2,
    update_with_likelihood,
)
from bridge.estimation.ranging import slant_range_m
from bridge.guidance import MissionConfig

CFG = MissionConfig()


def ring(n: int, radius: float = 50.0, alt: float = 20.0, phase: float = 0.0) -> np.ndarray:
    b = phase + 2 * np.pi * np.arange(n) / n
    return np.stack([radius * np.cos(b), radius * np.sin(b), np.full(n, -alt)], axis=-1)


def ranges_at(t: float, ned: np.ndarray, z: np.ndarray) -> RangeSet:
    return RangeSet(np.full(ned.shape[-2], t), ned, z, np.ones_like(z))


vehicles = arrays(np.float64, (5, 3), elements=st.floats(-200.0, 200.0)).map(
    lambda a: np.concatenate([a[:, :2], -np.abs(a[:, 2:]) / 4], axis=1)
)


@settings(max_examples=60, deadline=None)
@given(
    vehicles,
    arrays(np.float64, (5,), elements=st.floats(-20.0, 20.0)),
    st.floats(1.0, 80.0),
    st.sampled_from([StaticTarget(), ConstantVelocity(0.05)]),
    st.floats(0.0, 3.0),
)
def test_covariance_stays_symmetric_psd_and_shrinks(
    ned: np.ndarray, noise: np.ndarray, sigma: float, model: object, dt: float
) -> None:
    est = from_prior(np.array([5.0, -3.0]), sigma, 0.0, model)  # type: ignore[arg-type]
    for k in range(3):
        t = dt * (k + 1)
        est = predict(est, t, model)  # type: ignore[arg-type]
        prior = est.cov
        z = slant_range_m(ned, np.zeros(2)) + noise
        est = update(est, ranges_at(t, ned, z), CFG)
        np.testing.assert_array_equal(est.cov, est.cov.T)
        assert np.all(np.linalg.eigvalsh(est.cov) > 0)
        # Information only adds: prior - posterior is PSD.
        assert np.min(np.linalg.eigvalsh(prior - est.cov)) > -1e-9 * np.max(np.abs(prior))


@settings(max_examples=40, deadline=None)
@given(vehicles, arrays(np.float64, (5,), elements=st.floats(-5.0, 5.0)), st.permutations(range(5)))
def test_fusing_in_any_order_gives_the_same_estimate(
    ned: np.ndarray, noise: np.ndarray, perm: list[int]
) -> None:
    # What lets bridges that hear their peers' ranges in different orders agree.
    est = from_prior(np.array([2.0, 1.0]), 30.0, 0.0, StaticTarget())
    z = slant_range_m(ned, np.array([10.0, -7.0])) + noise
    a = update(est, ranges_at(0.0, ned, z), CFG)
    p = np.array(perm)
    b = update(est, ranges_at(0.0, ned[p], z[p]), CFG)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-9, atol=1e-12)


def test_noiseless_ranges_converge_on_the_truth() -> None:
    truth = np.array([12.0, -9.0])
    ned = ring(4, phase=0.3) + np.r_[truth, 0.0]
    est = from_prior(np.zeros(2), 30.0, 0.0, StaticTarget())
    for k in range(100):
        est = update(
            predict(est, 0.1 * k, StaticTarget()),
            ranges_at(0.1 * k, ned, slant_range_m(ned, truth)),
            CFG,
        )
    np.testing.assert_allclose(est.position_ne_m, truth, atol=1e-3)


def test_measurement_at_the_prediction_leaves_the_mean() -> None:
    est = from_prior(np.array([4.0, 4.0]), 10.0, 0.0, StaticTarget())
    ned = ring(3) + np.r_[4.0, 4.0, 0.0]
    # z equal to the second-order predicted mean range: zero innovation.
    _, h, _ = expected_variance_m2(ned, est, CFG)
    out = update(est, ranges_at(0.0, ned, h), CFG)
    np.testing.assert_allclose(out.mean, est.mean, atol=1e-12)


def test_log_likelihood_is_the_gaussian_of_the_innovation() -> None:
    est = from_prior(np.array([3.0, -2.0]), 8.0, 0.0, StaticTarget())
    ned = ring(3, radius=70.0)
    z = np.array([72.0, 69.0, 75.0])
    r, h, g = expected_variance_m2(ned, est, CFG)
    s = g @ est.cov @ g.T + np.diag(r)
    nu = z - h
    direct = -0.5 * (
        nu @ np.linalg.solve(s, nu) + np.linalg.slogdet(s)[1] + 3 * math.log(2 * math.pi)
    )
    _, ll, nis = update_with_likelihood(est, ranges_at(0.0, ned, z), CFG)
    assert float(nis) == pytest.approx(float(nu @ np.linalg.solve(s, nu)), rel=1e-10)
    assert float(ll) == pytest.approx(direct, rel=1e-10)


def test_constant_velocity_prediction_and_tracking() -> None:
    model = ConstantVelocity(0.01)
    est = from_prior(np.array([0.0, 0.0]), 5.0, 0.0, model, velocity_sigma_m_s=2.0)
    est = type(est)(t_s=0.0, mean=np.array([1.0, 2.0, 3.0, -1.0]), cov=est.cov)
    p = predict(est, 2.0, model)
    np.testing.assert_allclose(p.position_ne_m, [7.0, 0.0])
    np.testing.assert_allclose(p.velocity_ne_m_s, [3.0, -1.0])
    # Noiseless ranges of a target moving at (1, 0.5) m/s: the filter learns the velocity.
    est = from_prior(np.zeros(2), 10.0, 0.0, model)
    for k in range(600):
        t = 0.1 * k
        x = np.array([1.0, 0.5]) * t
        ned = ring(4, phase=0.01 * k) + np.r_[x, 0.0]
        est = update(predict(est, t, model), ranges_at(t, ned, slant_range_m(ned, x)), CFG)
    np.testing.assert_allclose(est.velocity_ne_m_s, [1.0, 0.5], atol=0.02)
    np.testing.assert_allclose(est.position_ne_m, np.array([1.0, 0.5]) * 59.9, atol=0.05)


def test_fuse_processes_times_in_order_and_refuses_stale_measurements() -> None:
    model = ConstantVelocity(0.1)
    est = from_prior(np.zeros(2), 10.0, 0.0, model)
    ned = ring(3)
    z = slant_range_m(ned, np.array([1.0, 1.0]))
    mixed = RangeSet(np.array([0.2, 0.1, 0.2]), ned, z, np.ones(3))
    a = fuse(est, mixed, model, CFG)
    b = update(predict(est, 0.1, model), mixed.select(np.array([False, True, False])), CFG)
    b = update(predict(b, 0.2, model), mixed.select(np.array([True, False, True])), CFG)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12)
    with pytest.raises(StaleMeasurement):
        fuse(a, mixed, model, CFG)
    with pytest.raises(EstimationError, match="predict to the measurement time"):
        update(est, mixed, CFG)


def test_nees_of_a_known_error() -> None:
    est = from_prior(np.zeros(2), 2.0, 0.0, StaticTarget())
    assert float(nees(est, np.array([2.0, 2.0]))) == pytest.approx(2.0)


def test_coordinated_turn_follows_a_turning_target_exactly() -> None:
    # A target at 2 m/s turning at 3 deg/s: the model's prediction of the true state lands
    # on the true path (sitl.tracking.truth_path), and at zero rate it is the CV model.
    from sitl.tracking import truth_path

    model = CoordinatedTurn(0.0, 0.0)
    w = math.radians(3.0)
    x0, psi0 = np.array([[5.0, -2.0]]), np.array([0.7])
    p0, v0 = truth_path(x0, psi0, 2.0, w, 0.0)
    state = np.concatenate([p0, v0, [[w]]], axis=-1)
    for _ in range(50):
        state, _, _ = model.propagate(state, 0.1)
    p, v = truth_path(x0, psi0, 2.0, w, 5.0)
    np.testing.assert_allclose(state[0, :2], p[0], atol=1e-9)
    np.testing.assert_allclose(state[0, 2:4], v[0], atol=1e-12)
    cv = ConstantVelocity(0.0).transition(0.3)[0]
    flat = np.array([1.0, 2.0, 3.0, -1.0, 0.0])
    mean, jac, _ = model.propagate(flat, 0.3)
    np.testing.assert_allclose(mean[:4], cv @ flat[:4], atol=1e-12)
    np.testing.assert_allclose(jac[:4, :4], cv, atol=1e-7)
    # d(position)/d(rate) at zero rate is dt^2 / 2 times the velocity turned by 90 deg.
    np.testing.assert_allclose(jac[:2, 4], 0.045 * np.array([1.0, 3.0]), rtol=1e-4)


@settings(max_examples=30, deadline=None)
@given(
    arrays(np.float64, (5,), elements=st.floats(-5.0, 5.0)),
    st.floats(-0.3, 0.3),
    st.floats(0.01, 1.0),
)
def test_coordinated_turn_jacobian_matches_finer_differences(
    x: np.ndarray, w: float, dt: float
) -> None:
    x = x.copy()
    x[4] = w
    model = CoordinatedTurn()
    _, jac, q = model.propagate(x, dt)
    eps = 1e-6
    for i in range(5):
        d = np.zeros(5)
        d[i] = eps
        col = (model.propagate(x + d, dt)[0] - model.propagate(x - d, dt)[0]) / (2 * eps)
        np.testing.assert_allclose(jac[:, i], col, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(q) >= -1e-18)
