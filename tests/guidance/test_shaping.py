"""The shaped command (bridge/guidance/shaping.py): its three parts, each against the
property it exists for, and the collision guarantee for a lagging, acceleration-limited
vehicle flown by the fitted ArduCopter model (mock_autopilot.dynamics)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.guidance import MissionConfig
from bridge.guidance.config import slot_angle_rad
from bridge.guidance.metrics import slots_ne_m
from bridge.guidance.nf import team_velocity
from bridge.guidance.shaping import (
    REVERSAL_DELTA_V_M_S,
    CommandShaper,
    _norm,
    closing_speed_limit,
    limit_closing,
    metric_velocity,
    slew,
    speed_profile,
    tangential_gain,
)
from bridge.guidance.smoothness import reversals
from mock_autopilot.dynamics import PRESETS, XYState, advance_xy

CFG = MissionConfig()
coord = st.floats(-80.0, 80.0, allow_nan=False)
vel = st.floats(-5.0, 5.0, allow_nan=False)


def test_closing_limit_is_the_speed_whose_reaction_and_braking_fill_half_the_room() -> None:
    d = np.array([5.0, 6.0, 10.0, 15.0, 40.0])
    v = closing_speed_limit(d, CFG)
    a, tau = CFG.accel_m_s2, CFG.response_s
    assert v[0] == 0.0
    np.testing.assert_allclose(v * tau + v**2 / (2 * a), (d - CFG.collision_radius_m) / 2)
    assert np.all(np.diff(v) > 0)


def test_speed_profile_is_linear_near_the_goal_then_brakes_at_a_and_saturates() -> None:
    tau, a = CFG.tau_s, CFG.accel_m_s2
    knee = a * tau * tau
    e = np.array([0.0, 0.5 * knee, knee, 2 * knee, 1000.0])
    s = speed_profile(e, CFG)
    np.testing.assert_allclose(s[:3], e[:3] / tau)
    assert s[3] == pytest.approx(math.sqrt(2 * a * (2 * knee - knee / 2)))
    assert s[4] == CFG.max_speed_m_s
    # Along the braking branch v dv/de = a: a vehicle that follows it decelerates at a.
    e2 = np.linspace(1.2 * knee, 3.0, 50)
    v2 = speed_profile(e2, CFG)
    np.testing.assert_allclose((v2 * np.gradient(v2, e2))[1:-1], a, rtol=1e-3)


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(coord, coord), st.tuples(vel, vel),
    st.lists(st.tuples(coord, coord), min_size=1, max_size=6),
)  # fmt: skip
def test_limit_closing_keeps_every_closing_component_under_its_limit(own, u, others) -> None:
    own_a, u_a, oth = np.array(own), np.array(u), np.array(others)
    out = limit_closing(u_a, own_a, oth, np.ones(len(others), dtype=bool), CFG)
    los = oth - own_a
    d = np.linalg.norm(los, axis=1)
    keep = d > 1e-9
    closing = (los[keep] / d[keep, None]) @ out
    assert np.all(closing <= closing_speed_limit(d[keep], CFG) + 1e-9)
    assert np.linalg.norm(out) <= np.linalg.norm(u_a) + 1e-9


def test_limit_closing_leaves_sliding_past_and_moving_apart_alone() -> None:
    own = np.zeros(2)
    other = np.array([[6.0, 0.0]])  # 1 m outside the collision radius, due north
    ok = np.ones(1, dtype=bool)
    for u in ((0.0, 5.0), (-5.0, 0.0), (-3.0, 4.0)):  # east, away, away and east
        np.testing.assert_array_equal(limit_closing(np.array(u), own, other, ok, CFG), u)
    out = limit_closing(np.array([5.0, 5.0]), own, other, ok, CFG)  # towards and east
    assert out[1] == pytest.approx(5.0)
    assert out[0] == pytest.approx(float(closing_speed_limit(6.0, CFG)))
    # A masked-out entry (padding) imposes nothing.
    np.testing.assert_array_equal(
        limit_closing(np.array([5.0, 0.0]), own, other, np.zeros(1, dtype=bool), CFG), (5.0, 0.0)
    )


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(vel, vel), min_size=30, max_size=120))
def test_a_slewed_command_never_reverses_whatever_it_is_asked(desired) -> None:
    assert CFG.accel_m_s2 < REVERSAL_DELTA_V_M_S
    dt = 0.05
    prev = np.zeros(2)
    out = []
    for d in desired:
        nxt = slew(prev, np.array(d), dt, CFG)
        assert np.linalg.norm(nxt - prev) <= CFG.accel_m_s2 * dt + 1e-12
        prev = nxt
        out.append(nxt)
    # Hold each request for 20 steps so the command has time to turn right round.
    series = np.repeat(np.array(out)[:, None, :], 1, axis=1)
    t = np.arange(len(out)) * dt
    assert reversals(t, series) == 0


def test_slew_reaches_a_request_within_reach_exactly() -> None:
    np.testing.assert_array_equal(slew(np.zeros(2), np.array([0.05, 0.0]), 0.05, CFG), (0.05, 0))


def test_metric_velocity_is_zero_on_the_goal_and_points_back_to_it_nearby() -> None:
    for n in (2, 3, 5, 8, 16):
        q = slots_ne_m(n, 0.3, np.zeros(2), CFG)
        np.testing.assert_allclose(team_velocity(q, np.zeros(2), CFG), 0.0, atol=1e-9)
        moved = q.copy()
        moved[0] *= 1.0 + 0.2 / CFG.radius_m  # 20 cm outside
        u = team_velocity(moved, np.zeros(2), CFG)[0]
        radial = q[0] / np.linalg.norm(q[0])
        if n == 2:  # the two-sided N = 2 hinge pulls radially too: inwards, faster
            assert float(u @ radial) < -0.2 / CFG.tau_s
        else:  # linear near the goal: the 20 cm come back at about 0.2 m / tau
            assert float(u @ radial) == pytest.approx(-0.2 / CFG.tau_s, rel=0.1)


def test_tangential_gain_restores_the_chord_push_along_the_circle() -> None:
    for n in (2, 3, 5, 8, 16):
        assert tangential_gain(n) == pytest.approx(1.0 / math.cos(slot_angle_rad(n) / 2))
    assert tangential_gain(1) == 1.0
    # A zero direction (a vehicle at its goal) gives a zero command, never NaN.
    np.testing.assert_array_equal(
        metric_velocity(np.zeros(2), np.ones(()), np.array([50.0, 0.0]), np.zeros(2), 3, CFG),
        (0.0, 0.0),
    )


@pytest.mark.parametrize("n", [3, 5, 8, 12])
def test_the_spacing_push_moves_a_vehicle_along_the_circle_only(n: int) -> None:
    """On the circle, a neighbour closer than d_N (and beyond R_s, so that only the
    spacing term acts) pushes along the chord. The shaped law takes the push's share
    along the circle only; the chord push of the law before also threw it outwards."""
    q = slots_ne_m(n, 0.3, np.zeros(2), CFG)
    a0, a1 = (math.atan2(p[1], p[0]) for p in q[:2])
    a1 = a0 + 0.7 * (a1 - a0)  # 30 % of the gap closed: still farther than R_s
    q[1] = CFG.radius_m * np.array([math.cos(a1), math.sin(a1)])
    assert np.linalg.norm(q[1] - q[0]) > CFG.sensing_radius_m
    radial = q[0] / np.linalg.norm(q[0])
    u = team_velocity(q, np.zeros(2), CFG)[0]
    assert np.linalg.norm(u) > 0.5
    assert abs(float(u @ radial)) < 1e-9 * np.linalg.norm(u)
    chord = team_velocity(q, np.zeros(2), replace(CFG, spacing_push="chord"))[0]
    assert float(chord @ radial) > 0.05 * np.linalg.norm(chord)


def test_a_crowded_team_keeps_the_chord_push() -> None:
    """Slots closer than R_s + delta_1 (N = 16 at b2 = 50 m: 19.5 m): "auto" is the chord
    push there, which the fitted models measured faster for crowded teams."""
    assert [CFG.tangential_spacing(n) for n in (2, 3, 15, 16)] == [False, True, True, False]
    assert replace(CFG, spacing_push="tangential").tangential_spacing(16)
    assert not replace(CFG, spacing_push="chord").tangential_spacing(5)
    q = slots_ne_m(16, 0.0, np.zeros(2), CFG) * 1.01
    np.testing.assert_array_equal(
        team_velocity(q, np.zeros(2), CFG),
        team_velocity(q, np.zeros(2), replace(CFG, spacing_push="chord")),
    )


def test_a_line_start_spreads_round_the_circle_without_crossing_it() -> None:
    """The README's mission on q' = u: five vehicles 10 m apart in a line, 10 m outside a
    30 m circle. Pushed along the chords, the middle one was squeezed 6 m into the circle
    by the neighbours behind it and thrown back out past the circle, and the team took
    2.5 T_lb; pushed along the circle it stays within 1 m of the circle's inside, and the
    team converges within 2 T_lb."""
    from sitl.batch import simulate

    line = np.stack([np.full(5, -40.0), 10.0 * np.arange(-2.0, 3.0)], axis=1)[None]
    cfg = replace(CFG, radius_m=30.0)
    out = {}
    for push in ("auto", "chord"):
        r = simulate("nf", 5, [0], replace(cfg, spacing_push=push), duration_s=80.0,
                     record_every=1, starts_ne_m=line)  # fmt: skip
        (m,) = r.metrics
        assert r.trajectories is not None and m.success and m.t_conv_s is not None
        middle_r = np.linalg.norm(r.trajectories[0, :, 2], axis=-1)
        out[push] = (float(middle_r.min()), m.t_conv_s / m.t_lb_s)
    assert out["auto"][0] > cfg.radius_m - 1.0 and out["auto"][1] <= 2.0
    assert out["chord"][0] < cfg.radius_m - 3.0 and out["chord"][1] > 2.0


def _fly_at_each_other(cfg: MissionConfig, shaped: bool, n: int = 2) -> float:
    """n vehicles on a 40 m circle, each *asking* for full speed straight at the centre
    (no NF at all: the worst request), flown by the ArduCopter model (a_max 2.85 m/s^2,
    lag 0.47 s); the positions they are flown on are 0.1 s old. Closest pair, metres."""
    model = PRESETS["arducopter-sitl"]
    ang = 2 * np.pi * np.arange(n) / n
    q = 40.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    xy = XYState.at_rest((n,))
    shaper = CommandShaper(cfg)
    dt, lag = 0.02, 5
    history = [q.copy()] * lag
    closest = math.inf
    for _ in range(1500):
        seen = history[-lag]
        desired = -cfg.max_speed_m_s * seen / np.linalg.norm(seen, axis=1, keepdims=True)
        if shaped:
            cmd = shaper.step_team(desired, seen, dt)
        else:
            cmd = slew(shaper.last if shaper.last is not None else np.zeros_like(desired),
                       desired, dt, cfg)  # fmt: skip
            shaper.last = cmd
        xy, disp = advance_xy(model, xy, cmd, dt)
        q = q + disp
        history.append(q.copy())
        d = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.eye(n) * 1e9
        closest = min(closest, float(d.min()))
    return closest


@pytest.mark.parametrize("n", [2, 3, 6])
def test_vehicles_that_lag_their_command_never_reach_the_collision_radius(n: int) -> None:
    # response_s = 2 s >= 4 x the 0.47 s lag: near delta_1 the limit is a gain
    # 1 / (2 response_s) on the room left, critically damped or slower for the lagging
    # vehicle, which closes on delta_1 from above without crossing it (to within the
    # 20 ms hold of each command: micrometres), the 0.1 s position age included.
    assert CFG.response_s >= 4 * PRESETS["arducopter-sitl"].tau_s
    closest = _fly_at_each_other(CFG, shaped=True, n=n)
    assert closest >= CFG.collision_radius_m - 1e-4, closest


@pytest.mark.parametrize(("response_s", "below_m"), [(0.0, 2.0), (0.7, 0.5)])
def test_a_margin_short_of_the_vehicles_lag_lets_them_collide(response_s, below_m) -> None:
    # The slew alone lets them meet ...
    assert _fly_at_each_other(CFG, shaped=False) < CFG.collision_radius_m - 2.0
    # ... and so does a limit that leaves too little for the lag and the positions' age.
    short = replace(CFG, response_s=response_s)
    assert _fly_at_each_other(short, shaped=True) < CFG.collision_radius_m - below_m


def test_a_vehicle_near_the_target_leaves_it_at_speed() -> None:
    # The gradient form of the radial term vanishes at the target; the shaped law uses
    # the radial error in metres instead, so a vehicle there is not left crawling.
    u = team_velocity(np.array([[1.0, 0.0]]), np.zeros(2), CFG)[0]
    assert u[0] == pytest.approx(CFG.max_speed_m_s) and abs(u[1]) < 1e-12


def test_six_vehicles_with_one_starting_near_the_target_all_reach_the_circle() -> None:
    # Seed 14, N = 6: one vehicle passes close to the target, which is d_N = b2 from
    # every slot, so no spacing hinge pushes it out; with the gradient form of the radial
    # term it stayed there (eta_D 0.960, radial error 1.0 after 600 s).
    from sitl.batch import simulate

    (m,) = simulate("nf", 6, [14], CFG, duration_s=200.0).metrics
    assert m.success and m.radial_error < 0.01


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.floats(min_value=-1e150, max_value=1e150, allow_nan=False, allow_subnormal=True),
        min_size=6,
        max_size=6,
    )
)
def test_the_hot_path_norm_is_numpys_to_the_bit(values: list[float]) -> None:
    """shaping._norm replaces np.linalg.norm(v, axis=-1, keepdims=True) in the per-step
    path (its Python checks cost more than the arithmetic on a few elements): the same
    result to the bit, tiny, huge and zero rows included."""
    v = np.asarray(values, dtype=np.float64).reshape(3, 2)
    assert np.array_equal(_norm(v), np.linalg.norm(v, axis=-1, keepdims=True))


@settings(max_examples=200, deadline=None)
@given(
    n_near=st.integers(min_value=1, max_value=10),
    radius=st.floats(min_value=50.0, max_value=160.0),
    seed=st.integers(min_value=0, max_value=2**31),
    beyond=st.floats(min_value=0.01, max_value=200.0),
)
def test_a_peer_beyond_reach_changes_nothing(
    n_near: int, radius: float, seed: int, beyond: float
) -> None:
    """reach_m is where the law stops looking: one more peer anywhere beyond it gives the
    same NF step and the same shaped command, to the bit, wherever it is (the bridge reads
    such peers' reports less often)."""
    from bridge.guidance.nf import nf_step
    from bridge.guidance.shaping import reach_m

    cfg = replace(CFG, radius_m=radius)
    rng = np.random.default_rng(seed)
    n_team = n_near + 2
    own = rng.uniform(-1.5 * radius, 1.5 * radius, 2)
    near = own + rng.uniform(-40.0, 40.0, (n_near, 2))
    reach = reach_m(n_team, cfg)
    # The last command at full speed straight at the first placement: the worst case for
    # the closing-speed limit. The second placement is anywhere else beyond reach.
    a0 = rng.uniform(0.0, 2.0 * math.pi)
    last = cfg.max_speed_m_s * np.array([math.cos(a0), math.sin(a0)])
    out = []
    for a, d in ((a0, reach + 1e-6), (rng.uniform(0.0, 2.0 * math.pi), reach + beyond)):
        far = own + d * np.array([math.cos(a), math.sin(a)])
        nbrs = np.vstack([near, far])
        step = nf_step(own, nbrs, np.zeros(2), cfg)
        shaper = CommandShaper(cfg)
        shaper.last = last
        cmd = shaper.step(step.vel_ne_m_s, own, nbrs, np.ones(len(nbrs), dtype=bool), 0.1)
        out.append((step.vel_ne_m_s, step.grad_phi, step.phi, cmd))
    for x, y in zip(out[0], out[1], strict=True):
        np.testing.assert_array_equal(x, y)
