"""Fisher information: eq. (7)-(9) of the paper and the metrics built on them."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.guidance import MissionConfig
from bridge.guidance.fisher import (
    det_optimal,
    eta_d,
    fim_det,
    fim_det_pairs,
    info_ratio,
    info_weight,
    info_weight_dr,
    range_variance_m2,
    team_fim,
    vehicle_fim,
)

CFG = MissionConfig()
coords = st.floats(-300.0, 300.0, allow_nan=False)


def positions(n_min: int = 1, n_max: int = 12) -> st.SearchStrategy[np.ndarray]:
    return st.integers(n_min, n_max).flatmap(
        lambda n: arrays(np.float64, (n, 2), elements=coords).filter(
            lambda q: np.all(np.hypot(q[:, 0], q[:, 1]) > 1.0)
        )
    )


def test_alpha_matches_the_fim_derivation_by_finite_differences() -> None:
    # F_i = grad h grad h^T / sigma + grad sigma grad sigma^T / (2 sigma^2): build it
    # from numerical gradients w.r.t. the target and compare with alpha u u^T.
    q = np.array([[37.0, -21.0]])
    x = np.array([3.0, 4.0])
    eps = 1e-5

    def h(xx: np.ndarray) -> float:
        return float(np.linalg.norm(q[0] - xx))

    def sigma(xx: np.ndarray) -> float:
        return float(range_variance_m2(np.asarray(h(xx)), CFG))

    grad_h = np.array([(h(x + e) - h(x - e)) / (2 * eps) for e in np.eye(2) * eps])
    grad_s = np.array([(sigma(x + e) - sigma(x - e)) / (2 * eps) for e in np.eye(2) * eps])
    s = sigma(x)
    f_expected = np.outer(grad_h, grad_h) / s + np.outer(grad_s, grad_s) / (2 * s**2)
    np.testing.assert_allclose(vehicle_fim(q, x, CFG)[0], f_expected, rtol=1e-6)


@given(positions())
def test_team_fim_is_symmetric_psd_and_eq9_holds(q: np.ndarray) -> None:
    x = np.zeros(2)
    m = team_fim(q, x, CFG)
    np.testing.assert_allclose(m, m.T, atol=1e-15)
    assert np.min(np.linalg.eigvalsh(m)) >= -1e-12 * max(1.0, np.max(np.abs(m)))
    with np.errstate(divide="ignore"):  # one vehicle's FIM is singular: LU meets a 0 pivot
        det_direct = np.linalg.det(m)
    scale = max(1e-12, float(np.trace(m)) ** 2)
    assert abs(fim_det(q, x, CFG) - det_direct) <= 1e-9 * scale
    assert abs(fim_det_pairs(q, x, CFG) - det_direct) <= 1e-9 * scale


@given(positions(n_min=2))
def test_eta_d_equals_four_det_over_sum_alpha_squared(q: np.ndarray) -> None:
    x = np.zeros(2)
    r = np.hypot(q[:, 0], q[:, 1])
    s = info_weight(r, CFG).sum()
    with np.errstate(divide="ignore"):  # two vehicles in line with the target: singular
        expected = 4.0 * np.linalg.det(team_fim(q, x, CFG)) / s**2
    assert abs(float(eta_d(q, x, CFG)) - expected) < 1e-9
    assert 0.0 <= float(eta_d(q, x, CFG)) <= 1.0


@given(st.floats(0.0, 400.0))
def test_alpha_derivative_matches_finite_differences(r: float) -> None:
    eps = 1e-6
    numeric = (info_weight(np.asarray(r + eps), CFG) - info_weight(np.asarray(r - eps), CFG)) / (
        2 * eps
    )
    assert abs(info_weight_dr(np.asarray(r), CFG) - numeric) < 1e-5


@settings(max_examples=50)
@given(st.floats(0.01, 0.5), st.floats(0.01, 10.0), st.floats(0.0, 500.0))
def test_alpha_is_maximal_on_the_sweet_spot_when_b1_at_most_half(
    b1: float, sigma0: float, r: float
) -> None:
    cfg = MissionConfig(b1=b1, sigma0_m2=sigma0)
    assert info_weight(np.asarray(r), cfg) <= info_weight(np.asarray(cfg.radius_m), cfg) + 1e-12


def test_evenly_spaced_is_d_optimal_and_opposite_pair_is_worst() -> None:
    x = np.array([10.0, -5.0])
    for n in (3, 4, 5, 8, 12):
        beta = 0.3 + 2 * math.pi * np.arange(n) / n
        q = x + CFG.radius_m * np.stack([np.cos(beta), np.sin(beta)], axis=1)
        assert float(eta_d(q, x, CFG)) > 1 - 1e-12
        assert abs(float(info_ratio(q, x, CFG)) - 1.0) < 1e-12
        assert abs(float(fim_det(q, x, CFG)) - det_optimal(n, CFG)) < 1e-9
    pair = lambda sep: x + CFG.radius_m * np.array([[1.0, 0.0], [math.cos(sep), math.sin(sep)]])  # noqa: E731
    assert float(eta_d(pair(math.pi / 2), x, CFG)) > 1 - 1e-12
    assert float(eta_d(pair(math.pi), x, CFG)) < 1e-12
