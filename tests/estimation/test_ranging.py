"""Slant-range model and its FIM: eq. 7 in three dimensions, consistent with fisher.py."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.estimation.ranging import (
    RangeSet,
    simulate_ranges,
    slant_fim,
    slant_jacobian,
    slant_range_m,
    slant_variance_m2,
)
from bridge.guidance import MissionConfig
from bridge.guidance.fisher import vehicle_fim

CFG = MissionConfig()
coords = st.floats(-300.0, 300.0, allow_nan=False)


@given(
    arrays(np.float64, (4, 2), elements=coords).filter(lambda q: np.all(np.hypot(*q.T) > 1.0)),
    arrays(np.float64, (2,), elements=st.floats(-0.5, 0.5)),
)
def test_on_the_ground_it_is_fisher_vehicle_fim(q: np.ndarray, x: np.ndarray) -> None:
    ned = np.concatenate([q, np.zeros((4, 1))], axis=1)
    np.testing.assert_allclose(slant_fim(ned, x, CFG), vehicle_fim(q, x, CFG), rtol=1e-9)


@given(
    st.floats(-200, 200),
    st.floats(-200, 200),
    st.floats(0.0, 60.0),
    st.floats(0.01, 0.5),
)
def test_slant_fim_is_eq7_by_finite_differences(n: float, e: float, alt: float, b1: float) -> None:
    cfg = MissionConfig(b1=b1)
    ned = np.array([[n, e, -alt]])
    x = np.array([3.0, -4.0])
    if math.hypot(n - 3.0, e + 4.0) < 1.0:
        return
    eps = 1e-5

    def h(xx: np.ndarray) -> float:
        return float(slant_range_m(ned, xx)[0])

    def sigma(xx: np.ndarray) -> float:
        return float(slant_variance_m2(ned, xx, cfg)[0])

    gh = np.array([(h(x + d) - h(x - d)) / (2 * eps) for d in np.eye(2) * eps])
    gs = np.array([(sigma(x + d) - sigma(x - d)) / (2 * eps) for d in np.eye(2) * eps])
    s = sigma(x)
    expected = np.outer(gh, gh) / s + np.outer(gs, gs) / (2 * s**2)
    np.testing.assert_allclose(slant_fim(ned, x, cfg)[0], expected, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(slant_jacobian(ned, x)[0], gh, rtol=1e-6, atol=1e-9)


def test_altitude_costs_information_as_documented() -> None:
    # ranging.py: at b2 = 50 m and 20 m altitude a measurement carries 0.39 of the
    # information it would at s = b2, and 0.84 at the radius where s = b2.
    at_b2 = float(slant_fim(np.array([[50.0, 0.0, 0.0]]), np.zeros(2), CFG)[0, 0, 0])
    high = float(slant_fim(np.array([[50.0, 0.0, -20.0]]), np.zeros(2), CFG)[0, 0, 0])
    inner = float(slant_fim(np.array([[math.sqrt(2100.0), 0.0, -20.0]]), np.zeros(2), CFG)[0, 0, 0])
    assert at_b2 == 1.0
    assert round(high, 2) == 0.39
    assert round(inner, 2) == 0.84


def test_simulated_noise_has_eq4_variance() -> None:
    rng = np.random.default_rng(1)
    ned = np.array([[80.0, 0.0, -20.0], [0.0, 50.0, -20.0]])
    k = 20000
    z = simulate_ranges(
        np.zeros(2),
        np.broadcast_to(ned, (k, 2, 3)),
        np.zeros((k, 2)),
        rng.standard_normal((k, 2)),
        CFG,
    )
    s = slant_range_m(ned, np.zeros(2))
    var = CFG.b1 * (CFG.radius_m - s) ** 2 + CFG.sigma0_m2
    np.testing.assert_allclose(z.variance_m2[0], var)
    assert np.all(np.abs(z.range_m.mean(axis=0) - s) < 4 * np.sqrt(var / k))
    np.testing.assert_allclose(z.range_m.var(axis=0), var, rtol=0.05)


def test_range_set_refuses_mismatched_shapes() -> None:
    import pytest

    from bridge.errors import ConfigError

    with pytest.raises(ConfigError, match="shapes"):
        RangeSet(np.zeros(2), np.zeros((3, 3)), np.zeros(3), np.zeros(3))
