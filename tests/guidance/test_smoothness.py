"""Smoothness metrics on trajectories whose answers are known by construction."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.guidance import MissionConfig
from bridge.guidance.metrics import slots_ne_m, time_lower_bound_rotation
from bridge.guidance.smoothness import criteria_series, reversals, smoothness

CFG = MissionConfig(radius_m=50.0, collision_radius_m=5.0, max_speed_m_s=5.0)
T = np.arange(0.0, 10.0, 0.1)


def test_a_full_reversal_counts_the_samples_one_second_before_it() -> None:
    v = np.zeros((T.size, 2, 2))
    v[:, 0, 0] = np.where(T < 5.0, 2.0, -2.0)  # north, then south at t = 5 s
    v[:, 1, 1] = 2.0  # the other flies east throughout
    # Samples t_k in [4, 5) pair with a t_k + 1 s after the reversal: 10 at 10 Hz.
    assert reversals(T, v) == 10


@pytest.mark.parametrize(
    ("after", "why"),
    [((-0.5, 0.0), "slow after the turn"), ((0.0, 2.0), "a 90 deg turn"), ((2.0, 0.0), "none")],
)
def test_slow_or_gentle_turns_are_not_reversals(after: tuple[float, float], why: str) -> None:
    v = np.zeros((T.size, 1, 2))
    v[:, 0] = np.where((T < 5.0)[:, None], (2.0, 0.0), after)
    assert reversals(T, v) == 0, why


def _straight_run(q0: np.ndarray, target: np.ndarray, still_from_s: float, speed: float = 0.0):
    """Each vehicle flies straight to its slot (T_lb's rotation) and arrives at
    ``still_from_s``; then drifts tangentially at ``speed``."""
    n = q0.shape[0]
    _, rot = time_lower_bound_rotation(q0, target, CFG)
    slots = slots_ne_m(n, rot, target, CFG)
    # Pair by the min-sum matching (for these starts, start i with its nearest slot).
    order = [int(np.argmin(np.linalg.norm(slots - q, axis=1))) for q in q0]
    goal = slots[order]
    frac = np.clip(T / still_from_s, 0.0, 1.0)[:, None, None]
    q = q0[None] + frac * (goal - q0)[None]
    vel = np.where((still_from_s > T)[:, None, None], (goal - q0)[None] / still_from_s, 0.0)
    if speed:
        tangent = np.stack([-(goal - target)[:, 1], (goal - target)[:, 0]], axis=1)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        vel = vel + np.where((still_from_s <= T)[:, None, None], speed * tangent[None], 0.0)
    return q, vel


def test_straight_flight_that_stops_is_settled_with_a_path_ratio_of_one() -> None:
    target = np.zeros(2)
    q0 = np.array([[60.0, 0.0], [0.0, 65.0], [-58.0, 0.0], [0.0, -70.0]])
    q, vel = _straight_run(q0, target, still_from_s=4.0)
    ok = criteria_series(np.ones(T.size), np.zeros(T.size), np.zeros(T.size)) & (T >= 4.0)
    s = smoothness(np.arange(0.0, 10.0, 0.1), q, vel, ok, 4.0, target, CFG)
    assert s.path_ratio == pytest.approx(1.0, abs=1e-6)
    assert s.held_speed_m_s == 0.0 and s.reversals == 0
    assert s.settled is False  # only 6 s of data after the hold: 20 s are needed
    t_long = np.arange(0.0, 40.0, 0.1)
    q_long = np.concatenate([q, np.repeat(q[-1:], t_long.size - T.size, axis=0)])
    v_long = np.concatenate([vel, np.zeros((t_long.size - T.size, 4, 2))])
    ok_long = t_long >= 4.0
    assert smoothness(t_long, q_long, v_long, ok_long, 4.0, target, CFG).settled is True


def test_a_team_that_keeps_moving_is_not_settled_and_says_how_fast() -> None:
    target = np.zeros(2)
    q0 = np.array([[60.0, 0.0], [-58.0, 0.0]])
    t = np.arange(0.0, 40.0, 0.1)
    q = np.repeat(q0[None], t.size, axis=0)
    vel = np.zeros((t.size, 2, 2))
    vel[:, 1, 1] = 0.2  # vehicle 1 creeps at 0.2 m/s
    s = smoothness(t, q, vel, np.ones(t.size, dtype=bool), 0.0, target, CFG)
    assert s.held_speed_m_s == pytest.approx(0.2)
    assert s.settled is False
    # A gap in the criteria breaks every 20 s window that spans it.
    vel[:, 1, 1] = 0.0
    ok = np.ones(t.size, dtype=bool)
    ok[::150] = False  # every 15 s
    assert smoothness(t, q, vel, ok, 0.0, target, CFG).settled is False
    assert smoothness(t, q, vel, np.ones(t.size, dtype=bool), 0.0, target, CFG).settled is True
