"""Metrics of guidance.md Sec. 5 against known truths and brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.guidance import MissionConfig
from bridge.guidance.metrics import (
    _bottleneck,
    convergence_time_s,
    min_pair_distance_m,
    slots_ne_m,
    spacing_error_deg,
    time_lower_bound_s,
    trajectory_metrics,
)

CFG = MissionConfig()


@settings(max_examples=60)
@given(st.integers(1, 6).flatmap(lambda n: arrays(np.float64, (n, n), elements=st.floats(0, 100))))
def test_bottleneck_assignment_equals_brute_force(cost: np.ndarray) -> None:
    n = cost.shape[0]
    brute = min(max(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n)))
    assert _bottleneck(cost) == pytest.approx(brute)


def test_time_lower_bound_known_cases() -> None:
    target = np.array([20.0, -30.0])
    q = slots_ne_m(5, 0.4, target, CFG)
    assert time_lower_bound_s(q[[3, 1, 4, 0, 2]], target, CFG) == pytest.approx(0.0, abs=1e-6)
    at_target = np.tile(target, (4, 1)) + 1e-9
    assert time_lower_bound_s(at_target, target, CFG) == pytest.approx(50.0 / 5.0, rel=1e-6)
    # Pushed radially out by 25 m: no rotation or assignment does better than 25 m.
    out = target + (slots_ne_m(6, 1.0, target, CFG) - target) * 1.5
    assert time_lower_bound_s(out, target, CFG) == pytest.approx(25.0 / 5.0, rel=1e-4)


def test_remembered_lower_bound_follows_the_values_not_the_array() -> None:
    # The search is remembered by the starts' values: the same array changed in place
    # must give the new answer, and equal values in another array the same one.
    target = np.array([20.0, -30.0])
    q = slots_ne_m(5, 0.4, target, CFG)
    assert time_lower_bound_s(q, target, CFG) == pytest.approx(0.0, abs=1e-6)
    q *= 1.5  # in place: 25 m further out than the slots, about the origin
    pushed = time_lower_bound_s(q, target, CFG)
    assert pushed > 1.0
    assert time_lower_bound_s(q.copy(), target.copy(), CFG) == pushed
    assert time_lower_bound_s(q, target, MissionConfig(radius_m=80.0)) != pushed


def test_spacing_error_known_values() -> None:
    def at(deg: list[float]) -> np.ndarray:
        b = np.radians(deg)
        return 50.0 * np.stack([np.cos(b), np.sin(b)], axis=1)

    assert spacing_error_deg(at([0, 120, 240]), np.zeros(2)) == pytest.approx(0.0, abs=1e-9)
    assert spacing_error_deg(at([0, 110, 240]), np.zeros(2)) == pytest.approx(10.0)
    assert spacing_error_deg(at([10, 100]), np.zeros(2)) == pytest.approx(0.0, abs=1e-9)
    assert spacing_error_deg(at([0, 180]), np.zeros(2)) == pytest.approx(90.0)
    assert spacing_error_deg(at([350, 80]), np.zeros(2)) == pytest.approx(0.0, abs=1e-9)


def test_convergence_time_is_the_last_entry_into_the_good_set() -> None:
    t = np.arange(6.0)
    eta = np.array([0.5, 0.9995, 0.99, 0.9999, 1.0, 1.0])
    rad = np.array([0.5, 0.0, 0.0, 0.001, 0.002, 0.0])
    assert convergence_time_s(t, eta, rad) == 3.0
    assert convergence_time_s(t, eta, np.r_[rad[:-1], 0.2]) is None
    assert convergence_time_s(t, np.ones(6), np.zeros(6)) == 0.0


def test_trajectory_metrics_count_collision_samples_and_success() -> None:
    b = 2 * math.pi * np.arange(4) / 4
    good = 50.0 * np.stack([np.cos(b), np.sin(b)], axis=1)
    start = good * 2.0
    close = good.copy()
    close[1] = close[0] + np.array([0.0, 3.0])  # 3 m apart: inside delta_1 = 5 m
    q = np.stack([start, close, close, good, good])
    m = trajectory_metrics(np.arange(5.0), q, np.zeros(2), CFG)
    assert m.collisions == 2
    assert m.min_distance_m == pytest.approx(3.0)
    assert m.success is False
    assert m.t_conv_s == 3.0
    assert m.eta_d == pytest.approx(1.0) and m.spacing_error_deg == pytest.approx(0.0, abs=1e-9)
    m_ok = trajectory_metrics(np.arange(3.0), np.stack([start, good, good]), np.zeros(2), CFG)
    assert m_ok.success is True and m_ok.collisions == 0
    assert m_ok.t_lb_s == pytest.approx(50.0 / 5.0, rel=1e-4)
    assert set(m_ok.as_dict()) == {
        "eta_d",
        "info_ratio",
        "radial_error",
        "spacing_error_deg",
        "min_distance_m",
        "collisions",
        "t_conv_s",
        "t_lb_s",
        "success",
    }


def test_min_pair_distance_broadcasts() -> None:
    q = np.zeros((3, 2, 2))
    q[:, 1, 0] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(min_pair_distance_m(q), [1.0, 2.0, 3.0])
    assert math.isinf(float(min_pair_distance_m(np.zeros((1, 2)))))
