"""Smoothness metrics on trajectories whose answers are known by construction."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.guidance import MissionConfig
from bridge.guidance.metrics import slots_ne_m, time_lower_bound_rotation
from bridge.guidance.smoothness import (
    StreamingSmoothness,
    criteria_series,
    reversals,
    smoothness,
)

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


def test_the_batch_stream_gives_what_the_offline_metrics_give() -> None:
    """StreamingSmoothness (the batch, no trajectories kept) against ``smoothness`` on the
    very same samples: random zig-zags, criteria that come and go, T_conv or none."""
    rng = np.random.default_rng(7)
    runs, n, steps, dt = 3, 4, 1200, 0.05
    t = np.arange(steps + 1) * dt
    # Velocities held for 0.5 to 3 s, 0 to 5 m/s in any direction: plenty of reversals.
    v = np.empty((steps, runs, n, 2))
    k = 0
    while k < steps:
        hold = int(rng.integers(10, 60))
        v[k : k + hold] = rng.uniform(-4.0, 4.0, size=(runs, n, 2))
        k += hold
    v[700:] *= 0.01  # then nearly still, so that "settled" can come out either way
    q0 = rng.uniform(-150.0, 150.0, size=(runs, n, 2))
    q = np.concatenate([q0[None], q0[None] + np.cumsum(v * dt, axis=0)])  # (T, R, N, 2)
    ok = np.zeros((runs, steps + 1), dtype=bool)
    ok[0, 800:] = True
    ok[1, 750:1000] = True
    ok[1, 1010:] = True
    t_conv = [40.0, None, 52.5]
    target = np.zeros((runs, 2))
    stream = StreamingSmoothness(runs, n, steps, dt)
    for k in range(steps):
        stream.feed(v[k])
    got = stream.finish(t, ok, t_conv, q0, target, CFG)
    for r in range(runs):
        vel = np.concatenate([v[:, r], v[-1:, r]])  # sample T-1 keeps the last step's
        want = smoothness(t, q[:, r], vel, ok[r], t_conv[r], target[r], CFG)
        assert got[r].reversals == want.reversals > 0
        assert got[r].path_ratio == pytest.approx(want.path_ratio, rel=1e-9)
        assert got[r].settled == want.settled
        if want.held_speed_m_s is None:
            assert got[r].held_speed_m_s is None
        else:
            assert got[r].held_speed_m_s == pytest.approx(want.held_speed_m_s, rel=1e-6)
    # Run 0 holds for 20 s still; run 1's criteria break at 50 s, leaving no 20 s window;
    # run 2's never hold.
    assert [g.settled for g in got] == [True, False, False]
    assert got[2].held_speed_m_s is None
