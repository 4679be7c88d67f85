"""DriftEstimator: a steady velocity error is learned and cancelled; transients pass a low
pass; bad samples and parameters are refused. PositionRate: the velocity of the reported
position, never across a gap, a duplicate or a step back in time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.drift import DriftEstimator, PositionRate, low_pass_clamped


def fly(
    est: DriftEstimator | None, wind: np.ndarray, u_nf: np.ndarray, seconds: float
) -> np.ndarray:
    """A vehicle that drifts with ``wind`` on top of what it is sent; 10 Hz samples."""
    sent = u_nf.copy()
    for k in range(round(seconds * 10)):
        measured = sent + wind
        w_hat = np.zeros(2) if est is None else est.update(0.1 * k, measured, sent)
        sent = u_nf - w_hat
    return sent + wind  # the ground velocity it ends up with


def test_a_steady_drift_is_cancelled_whatever_is_commanded() -> None:
    wind = np.array([0.3, -0.2])
    u_nf = np.array([1.0, 0.5])
    est = DriftEstimator(tau_s=5.0)
    ground = fly(est, wind, u_nf, 60.0)
    np.testing.assert_allclose(est.estimate_ne_m_s, wind, atol=1e-4)
    np.testing.assert_allclose(ground, u_nf, atol=1e-4)  # moves as the law asks again
    without = fly(None, wind, u_nf, 60.0)
    assert np.linalg.norm(without - u_nf) == pytest.approx(math.hypot(0.3, 0.2))


def test_the_estimate_follows_a_first_order_low_pass() -> None:
    est = DriftEstimator(tau_s=5.0)
    for k in range(51):  # 5 s of a 1 m/s error
        est.update(0.1 * k, np.array([1.0, 0.0]), np.zeros(2))
    assert est.estimate_ne_m_s[0] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)


def test_a_tracking_autopilot_leaves_it_near_zero() -> None:
    """Velocity followed with a 0.3 s lag, no drift: a speed change is a short transient."""
    est = DriftEstimator(tau_s=5.0)
    v = np.zeros(2)
    peak = 0.0
    for k in range(600):
        sent = np.array([5.0, 0.0]) if k < 300 else np.array([0.0, -5.0])
        v = v + (sent - v) * (1 - math.exp(-0.1 / 0.3))
        peak = max(peak, float(np.hypot(*est.update(0.1 * k, v, sent))))
    assert peak < 0.4  # of a 5 to 7 m/s step
    assert np.hypot(*est.estimate_ne_m_s) < 0.01  # and it decays again


def test_the_estimate_is_clamped_and_reset() -> None:
    est = DriftEstimator(tau_s=1.0, max_m_s=2.0)
    for k in range(200):
        est.update(0.1 * k, np.array([9.0, 0.0]), np.zeros(2))
    assert np.hypot(*est.estimate_ne_m_s) == pytest.approx(2.0)
    est.update(20.0, np.array([math.nan, 0.0]), np.zeros(2))  # a bad sample changes nothing
    assert np.hypot(*est.estimate_ne_m_s) == pytest.approx(2.0)
    est.reset()
    assert est.estimate_ne_m_s.tolist() == [0.0, 0.0]
    est.update(30.0, np.array([9.0, 0.0]), np.zeros(2))  # first sample after a reset
    assert est.estimate_ne_m_s.tolist() == [0.0, 0.0]


@pytest.mark.parametrize(
    ("kw", "field"), [({"tau_s": 0.0}, "tau_s"), ({"max_m_s": -1.0}, "max_m_s")]
)
def test_bad_parameters_are_refused(kw: dict[str, float], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        DriftEstimator(**kw)


def test_the_batch_step_is_the_estimators_step() -> None:
    """low_pass_clamped on (R, N, 2) arrays gives, per vehicle, DriftEstimator's estimate."""
    rng = np.random.default_rng(3)
    errs = rng.normal(0.0, 1.5, size=(40, 3, 4, 2))  # 40 samples of 3 runs x 4 vehicles
    batch = np.zeros((3, 4, 2))
    singles = [[DriftEstimator(tau_s=0.7, max_m_s=1.0) for _ in range(4)] for _ in range(3)]
    for k, err in enumerate(errs):
        if k:
            batch = low_pass_clamped(batch, err, 0.1, 0.7, 1.0)
        for r in range(3):
            for i in range(4):
                singles[r][i].update(0.1 * k, err[r, i], np.zeros(2))
    expect = np.array([[e.estimate_ne_m_s for e in row] for row in singles])
    np.testing.assert_allclose(batch, expect, rtol=1e-12, atol=1e-15)
    assert np.max(np.hypot(batch[..., 0], batch[..., 1])) <= 1.0 + 1e-12
    assert np.max(np.hypot(batch[..., 0], batch[..., 1])) > 0.9  # the clamp was reached


def test_position_rate_differences_successive_fixes() -> None:
    rate = PositionRate(max_gap_s=1.0)
    assert rate.update(10.0, np.array([0.0, 0.0])) is None  # nothing to difference yet
    np.testing.assert_allclose(rate.update(10.1, np.array([0.03, -0.02])), [0.3, -0.2])
    np.testing.assert_allclose(rate.update(10.3, np.array([0.13, -0.02])), [0.5, 0.0])


@pytest.mark.parametrize(
    ("t_s", "why"),
    [
        (10.1, "a duplicate"),
        (9.9, "a step back (reorder, reboot)"),
        (11.2, "a gap"),
        (10.2, "a jump of 7 m in 0.1 s: an estimator's reset"),
    ],
)
def test_position_rate_restarts_rather_than_differencing_across(t_s: float, why: str) -> None:
    rate = PositionRate(max_gap_s=1.0)
    rate.update(10.0, np.array([0.0, 0.0]))
    rate.update(10.1, np.array([0.1, 0.0]))
    assert rate.update(t_s, np.array([5.0, 5.0])) is None, why
    # ... and differences from that fix on.
    np.testing.assert_allclose(rate.update(t_s + 0.1, np.array([5.1, 5.0])), [1.0, 0.0])


def test_position_rate_ignores_a_bad_fix() -> None:
    rate = PositionRate()
    rate.update(1.0, np.array([0.0, 0.0]))
    assert rate.update(1.1, np.array([math.nan, 0.0])) is None
    np.testing.assert_allclose(rate.update(1.2, np.array([0.2, 0.0])), [1.0, 0.0])
