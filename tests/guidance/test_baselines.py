"""Baselines B0/B1: their derivatives against finite differences, and their behaviour."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.guidance import MissionConfig
from bridge.guidance.baselines import (
    fim_team_velocity,
    log_det_gradient,
    log_det_radial_curvature,
    log_obstacle_gradient,
)
from bridge.guidance.fisher import fim_det, info_weight_dr, info_weight_drr
from bridge.guidance.metrics import min_pair_distance_m

CFG = MissionConfig()
coords = st.floats(-150.0, 150.0, allow_nan=False)
teams = st.integers(2, 7).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords))


@settings(max_examples=100)
@given(teams)
@example(np.array([[34.0, 0.0], [5.0, 0.0], [5.0, 3.90625e-03]]))
def test_log_det_gradient_equals_finite_differences(q: np.ndarray) -> None:
    x = np.zeros(2)
    assume(np.min(np.hypot(q[:, 0], q[:, 1])) > 1.0)
    assume(fim_det(q, x, CFG) > 1e-10)
    g = log_det_gradient(q, x, CFG)

    def central(i: int, a: int, h: float) -> float:
        p, m = q.copy(), q.copy()
        p[i, a] += h
        m[i, a] -= h
        return float((np.log(fim_det(p, x, CFG)) - np.log(fim_det(m, x, CFG))) / (2 * h))

    for i in range(len(q)):
        for a in range(2):
            num = central(i, a, 1e-5)
            # The quotient's own error, from a second step (as in test_nf): hypothesis
            # found three vehicles on one bearing within 0.05 deg, where det(sum F) is
            # a cancellation and the quotient's rounding error (1.1e-4 of it between
            # h = 1e-5 and 2e-5, growing as h shrinks) sets what "equal" can mean.
            fd_error = abs(num - central(i, a, 2e-5))
            assert abs(g[i, a] - num) <= 1e-4 * max(1.0, abs(num)) + 2.0 * fd_error


@settings(max_examples=100)
@given(teams)
def test_log_obstacle_gradient_equals_finite_differences(q: np.ndarray) -> None:
    assume(min_pair_distance_m(q) > CFG.collision_radius_m + 0.5)
    from bridge.guidance.nf import team_field

    g = log_obstacle_gradient(q, CFG)
    h = 1e-5
    for i in range(len(q)):
        for a in range(2):
            p, m = q.copy(), q.copy()
            p[i, a] += h
            m[i, a] -= h
            gp = np.log(team_field(p, np.zeros(2), CFG).obstacle[i])
            gm = np.log(team_field(m, np.zeros(2), CFG).obstacle[i])
            assert abs(g[i, a] - (gp - gm) / (2 * h)) <= 1e-4 * max(1.0, abs(g[i, a]))


@given(st.floats(0.0, 300.0))
def test_second_derivative_of_alpha(r: float) -> None:
    h = 1e-5
    num = (info_weight_dr(np.asarray(r + h), CFG) - info_weight_dr(np.asarray(r - h), CFG)) / (
        2 * h
    )
    assert abs(info_weight_drr(np.asarray(r), CFG) - num) <= 1e-4 * max(1.0, abs(num))


def test_radial_curvature_equals_finite_differences() -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(-120, 120, size=(5, 2))
    x = np.zeros(2)
    curv = log_det_radial_curvature(q, x, CFG)
    h = 1e-3
    for i in range(5):
        u = q[i] / np.linalg.norm(q[i])
        vals = []
        for s in (-h, 0.0, h):
            p = q.copy()
            p[i] += s * u
            vals.append(np.log(fim_det(p, x, CFG)))
        num = (vals[0] - 2 * vals[1] + vals[2]) / h**2
        assert abs(curv[i] - abs(num)) <= 1e-3 * max(1e-6, abs(num))


def test_fim_ascent_reaches_the_radius_but_not_even_spacing() -> None:
    # Bunched on one side of the circle: the paper's point is that the determinant
    # barely sees bearings, so ascent fixes the range quickly and the spacing slowly.
    b = np.radians([0.0, 25.0, 50.0, 75.0, 100.0])
    q = 80.0 * np.stack([np.cos(b), np.sin(b)], axis=1)
    for _ in range(2000):  # 100 s
        q = q + 0.05 * fim_team_velocity(q, np.zeros(2), CFG)
    r = np.hypot(q[:, 0], q[:, 1])
    assert np.max(np.abs(r - CFG.radius_m)) < 0.5
    ang = np.sort(np.degrees(np.arctan2(q[:, 1], q[:, 0])) % 360)
    gaps = np.diff(np.r_[ang, ang[0] + 360])
    assert np.max(np.abs(gaps - 72.0)) > 10.0
    assert np.all(np.linalg.norm(fim_team_velocity(q, np.zeros(2), CFG), axis=1) <= 5.0 + 1e-9)
