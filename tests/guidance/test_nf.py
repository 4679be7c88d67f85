"""Navigation function: gradient, range, goal set, boundary and symmetries."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.guidance import MissionConfig, nf_step
from bridge.guidance.metrics import min_pair_distance_m
from bridge.guidance.nf import field, team_field, team_velocity

CFG = MissionConfig()
coords = st.floats(-150.0, 150.0, allow_nan=False)


def on_circle(bearings_rad: np.ndarray, cfg: MissionConfig = CFG) -> np.ndarray:
    return cfg.radius_m * np.stack([np.cos(bearings_rad), np.sin(bearings_rad)], axis=1)


def separated(q: np.ndarray, margin: float) -> bool:
    return bool(min_pair_distance_m(q) > CFG.collision_radius_m + margin)


def phi_of_vehicle(q: np.ndarray, i: int, cfg: MissionConfig = CFG) -> float:
    others = np.delete(q, i, axis=0)
    valid = np.ones(len(others), dtype=bool)
    return float(field(q[i], others, valid, np.zeros(2), len(q), cfg).phi)


@settings(max_examples=200)
@given(
    st.integers(1, 8).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords)),
    st.sampled_from([2.0, 3.0]),
    st.sampled_from([0.0, 0.1, 1.0]),
)
@example(
    np.array([[12.0, 0.0], [18.0, 0.0], [6.0, 0.0], [0.0, 50.0], [24.0, 0.0], [0.0, 0.0]]),
    2.0,
    0.0,
)
def test_analytic_gradient_equals_central_differences(
    q: np.ndarray, power: float, linear: float
) -> None:
    assume(len(q) == 1 or separated(q, 0.5))
    cfg = MissionConfig(spacing_power=power, spacing_linear=linear)
    f = team_field(q, np.zeros(2), cfg)

    def central(i: int, h: float) -> np.ndarray:
        numeric = np.zeros(2)
        for axis in range(2):
            plus, minus = q.copy(), q.copy()
            plus[i, axis] += h
            minus[i, axis] -= h
            numeric[axis] = (phi_of_vehicle(plus, i, cfg) - phi_of_vehicle(minus, i, cfg)) / (2 * h)
        return numeric

    for i in range(len(q)):
        numeric = central(i, 1e-4)
        scale = max(1e-9, float(np.max(np.abs(numeric))))
        # The quotient's own error, estimated from a second step: hypothesis found a
        # vehicle exactly at a neighbour's hinge distance d_N, where the spacing term is
        # C^1 but not C^2 (power 2). There the true gradient is 0, the quotient's error is
        # O(h) (-8e-8 at h = 1e-4, twice that at 2e-4), and it, not the gradient, sets
        # what "equal" can mean. Elsewhere the estimate is ~1e-12 and changes nothing.
        fd_error = float(np.max(np.abs(numeric - central(i, 2e-4))))
        np.testing.assert_allclose(
            f.grad_phi[i], numeric, rtol=1e-4, atol=1e-4 * scale + 1e-11 + 2.0 * fd_error
        )


@given(st.integers(1, 10).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords)))
def test_phi_lies_in_unit_interval(q: np.ndarray) -> None:
    phi = team_field(q, np.zeros(2), CFG).phi
    assert np.all(phi >= 0.0) and np.all(phi <= 1.0 + 1e-12)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 8, 12, 16])
@pytest.mark.parametrize("rotation", [0.0, 0.7, -2.1])
def test_phi_is_zero_exactly_at_evenly_spaced_sweet_spot(n: int, rotation: float) -> None:
    gap = math.pi / 2 if n == 2 else 2 * math.pi / n
    q = on_circle(rotation + gap * np.arange(n))
    f = team_field(q, np.zeros(2), CFG)
    assert np.max(f.phi) < 1e-20
    assert np.max(np.abs(team_velocity(q, np.zeros(2), CFG))) < 1e-6


@settings(max_examples=200)
@given(st.integers(2, 12), st.data())
def test_phi_positive_elsewhere_on_the_circle(n: int, data: st.DataObject) -> None:
    bearings = np.array(data.draw(st.lists(st.floats(0.0, 2 * math.pi), min_size=n, max_size=n)))
    gaps = np.diff(np.sort(np.concatenate([bearings, [np.min(bearings) + 2 * math.pi]])))
    if n == 2:
        sep = abs(bearings[0] - bearings[1]) % (2 * math.pi)
        off = abs(min(sep, 2 * math.pi - sep) - math.pi / 2)
    else:
        off = float(np.max(np.abs(gaps - 2 * math.pi / n)))
    assume(off > 1e-3)
    phi = team_field(on_circle(bearings), np.zeros(2), CFG).phi
    assert np.max(phi) > 0.0


@pytest.mark.parametrize("n", [2, 3, 6])
def test_phi_tends_to_one_at_the_collision_boundary(n: int) -> None:
    base = on_circle(2 * math.pi * np.arange(n) / n)
    phis = []
    for gap in (1.0, 0.1, 1e-3, 1e-6):
        q = base.copy()
        q[1] = q[0] + np.array([0.0, CFG.collision_radius_m + gap])
        phis.append(team_field(q, np.zeros(2), CFG).phi[0])
    assert np.all(np.diff(phis) > 0)
    assert phis[-1] > 1 - 1e-5
    q = base.copy()
    q[1] = q[0] + np.array([0.0, CFG.collision_radius_m])
    assert team_field(q, np.zeros(2), CFG).phi[0] == pytest.approx(1.0)


@given(
    st.integers(2, 8).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords)),
    st.randoms(use_true_random=False),
)
def test_invariant_to_vehicle_order(q: np.ndarray, rnd) -> None:  # type: ignore[no-untyped-def]
    perm = list(range(len(q)))
    rnd.shuffle(perm)
    v = team_velocity(q, np.zeros(2), CFG)
    v_perm = team_velocity(q[perm], np.zeros(2), CFG)
    np.testing.assert_allclose(v_perm, v[perm], atol=1e-9)


@given(
    st.integers(1, 8).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords)),
    st.floats(-500, 500),
    st.floats(-500, 500),
    st.floats(-math.pi, math.pi),
)
def test_equivariant_to_translation_and_rotation(
    q: np.ndarray, dn: float, de: float, angle: float
) -> None:
    target = np.array([3.0, -7.0])
    assume(len(q) == 1 or separated(q, 0.5))
    assume(np.min(np.linalg.norm(q - target, axis=1)) > 1.0)
    v = team_velocity(q, target, CFG)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    shift = np.array([dn, de])
    q2 = (q - target) @ rot.T + target + shift
    v2 = team_velocity(q2, target + shift, CFG)
    np.testing.assert_allclose(v2, v @ rot.T, atol=1e-6)


@given(st.integers(1, 8).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords)))
def test_speed_never_exceeds_limit(q: np.ndarray) -> None:
    speed = np.linalg.norm(team_velocity(q, np.zeros(2), CFG), axis=-1)
    assert np.all(speed <= CFG.max_speed_m_s * (1 + 1e-12))
    assert np.all(np.isfinite(speed))


def test_per_vehicle_step_equals_team_evaluation() -> None:
    rng = np.random.default_rng(4)
    q = rng.uniform(-100, 100, size=(6, 2))
    target = np.array([5.0, 1.0])
    v = team_velocity(q, target, CFG)
    for i in range(6):
        step = nf_step(q[i], np.delete(q, i, axis=0), target, CFG)
        np.testing.assert_allclose(step.vel_ne_m_s, v[i], atol=1e-12)
        assert step.n_team == 6


def test_lone_vehicle_goes_to_the_circle_and_spacing_adapts_to_neighbours() -> None:
    alone = nf_step(np.array([120.0, 0.0]), np.empty((0, 2)), np.zeros(2), CFG)
    assert alone.vel_ne_m_s[0] < 0 and abs(alone.vel_ne_m_s[1]) < 1e-9
    assert alone.n_team == 1 and math.isinf(alone.spacing_chord_m)
    two = nf_step(np.array([50.0, 0.0]), np.array([[0.0, 50.0]]), np.zeros(2), CFG)
    three = nf_step(np.array([50.0, 0.0]), np.array([[0.0, 50.0]] * 2), np.zeros(2), CFG)
    assert two.phi == pytest.approx(0.0, abs=1e-15)  # 90 deg apart: the N = 2 optimum
    assert three.spacing_chord_m == pytest.approx(100 * math.sin(math.pi / 3))
    assert three.phi > 0.0  # 90 deg is too close for a team of three


def test_an_obstacle_is_avoided_but_not_counted_in_the_spacing() -> None:
    """A silent peer kept as an obstacle enters G_i only: same team size, same chord."""
    own, target = np.array([50.0, 0.0]), np.zeros(2)
    mates = np.array([[-25.0, 43.3], [-25.0, -43.3]])  # a team of three, evenly spaced
    plain = nf_step(own, mates, target, CFG)
    far = nf_step(own, mates, target, CFG, obstacles_ne_m=np.array([[0.0, -50.0]]))
    assert far.n_team == plain.n_team == 3 and far.spacing_chord_m == plain.spacing_chord_m
    np.testing.assert_array_equal(far.vel_ne_m_s, plain.vel_ne_m_s)  # beyond R_s: no effect
    # Off the circle, heading south to it, with the obstacle 8 m ahead and a little east.
    off = np.array([60.0, 0.0])
    ghost = np.array([[52.0, 0.5]])
    ahead = (ghost[0] - off) / np.linalg.norm(ghost[0] - off)
    free = nf_step(off, mates, target, CFG)
    near = nf_step(off, mates, target, CFG, obstacles_ne_m=ghost)
    assert near.n_team == 3 and near.phi > free.phi
    assert near.vel_ne_m_s @ ahead < free.vel_ne_m_s @ ahead  # slows towards it
    assert near.vel_ne_m_s[1] < -0.5 and abs(free.vel_ne_m_s[1]) < 1e-9  # veers west of it
    # Counted as a team member instead, it would change the spacing parameter.
    member = nf_step(own, np.concatenate([mates, ghost]), target, CFG)
    assert member.n_team == 4 and member.spacing_chord_m < plain.spacing_chord_m


def test_pair_ends_ninety_degrees_apart_from_opposite_sides() -> None:
    q = np.array([[120.0, 1.0], [-130.0, -2.0]])  # nearly opposite: the worst geometry
    for _ in range(8000):
        q = q + 0.05 * team_velocity(q, np.zeros(2), CFG)
    sep = math.degrees(abs(math.atan2(q[0, 1], q[0, 0]) - math.atan2(q[1, 1], q[1, 0])))
    sep = min(sep % 360, 360 - sep % 360)
    assert sep == pytest.approx(90.0, abs=0.05)
    assert np.allclose(np.hypot(q[:, 0], q[:, 1]), 50.0, atol=0.05)
