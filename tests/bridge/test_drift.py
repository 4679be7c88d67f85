"""DriftEstimator: a steady velocity error is learned and cancelled; transients pass a low
pass; bad samples and parameters are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.drift import DriftEstimator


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
