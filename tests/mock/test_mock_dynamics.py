"""The vehicle models of mock_autopilot.dynamics: closed forms, exactness, noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.errors import ConfigError
from mock_autopilot import physics
from mock_autopilot.config import MockConfig
from mock_autopilot.dynamics import (
    PRESETS,
    Dynamics,
    Wander,
    XYState,
    advance_xy,
    advance_xy_floats,
    preset,
    wander_ne,
)

models = st.builds(
    Dynamics,
    name=st.just("h"),
    accel_max_m_s2=st.one_of(st.just(math.inf), st.floats(0.5, 12.0)),
    tau_s=st.one_of(st.just(0.0), st.floats(0.05, 2.0)),
    fast_gain=st.one_of(st.just(1.0), st.floats(0.3, 0.99)),
    tau_slow_s=st.floats(0.5, 10.0),
)
vec = st.tuples(st.floats(-6, 6), st.floats(-6, 6))


def _state(model: Dynamics, v: tuple[float, float], ref: tuple[float, float]) -> XYState:
    s = XYState.steady(model, np.array(v))
    s.ref = np.array(ref)
    return s


@settings(max_examples=60, deadline=None)
@given(models, vec, vec, vec, st.floats(0.01, 3.0), st.floats(0.05, 0.95))
def test_a_step_split_anywhere_gives_the_same_result(
    model: Dynamics,
    v0: tuple[float, float],
    ref0: tuple[float, float],
    u: tuple[float, float],
    dt: float,
    frac: float,
) -> None:
    one, d_one = advance_xy(model, _state(model, v0, ref0), np.array(u), dt)
    half, d_a = advance_xy(model, _state(model, v0, ref0), np.array(u), dt * frac)
    two, d_b = advance_xy(model, half, np.array(u), dt * (1 - frac))
    np.testing.assert_allclose(two.vel, one.vel, atol=1e-9)
    np.testing.assert_allclose(two.ref, one.ref, atol=1e-9)
    np.testing.assert_allclose(d_a + d_b, d_one, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(models, vec, vec, vec, st.floats(0.001, 2.0))
def test_float_and_array_forms_agree(
    model: Dynamics,
    v0: tuple[float, float],
    ref0: tuple[float, float],
    u: tuple[float, float],
    dt: float,
) -> None:
    s = _state(model, v0, ref0)
    new, disp = advance_xy(model, s, np.array(u), dt)
    flat = (*s.ref, *s.fast, *s.slow)
    f_new, f_disp = advance_xy_floats(model, tuple(float(x) for x in flat), u, dt)
    np.testing.assert_allclose(f_new, [*new.ref, *new.fast, *new.slow], atol=1e-12)
    np.testing.assert_allclose(f_disp, disp, atol=1e-12)


def test_known_truths_of_each_part() -> None:
    u = np.array([3.0, 0.0])
    # The integrator: v = u at once, p = u t.
    s, d = advance_xy(PRESETS["integrator"], XYState.at_rest(), u, 2.0)
    np.testing.assert_allclose(s.vel, u)
    np.testing.assert_allclose(d, [6.0, 0.0])
    # A pure first-order lag: v = u (1 - e^{-t/tau}), p = u (t - tau (1 - e^{-t/tau})).
    lag = Dynamics("lag", tau_s=0.5)
    s, d = advance_xy(lag, XYState.at_rest(), u, 1.0)
    assert s.vel[0] == pytest.approx(3.0 * (1 - math.exp(-2.0)))
    assert d[0] == pytest.approx(3.0 * (1.0 - 0.5 * (1 - math.exp(-2.0))))
    # A pure acceleration limit: v = a t until u, p = a t^2 / 2 then u (t - u/2a) ...
    acc = Dynamics("acc", accel_max_m_s2=2.0)
    s, d = advance_xy(acc, XYState.at_rest(), u, 1.0)
    assert s.vel[0] == pytest.approx(2.0) and d[0] == pytest.approx(1.0)
    s, d = advance_xy(acc, XYState.at_rest(), u, 2.0)
    assert s.vel[0] == pytest.approx(3.0) and d[0] == pytest.approx(3.0 * 2.0 - 9.0 / 4.0)
    # ... along the change of velocity as a vector (a turn takes |du| / a).
    s, _ = advance_xy(acc, XYState.steady(acc, u), np.array([0.0, 3.0]), 1.0)
    np.testing.assert_allclose(s.vel, [3.0 - 2.0 / math.sqrt(2), 2.0 / math.sqrt(2)])
    # Drag and a slow integrator: g u at first, then all of u.
    slow = Dynamics("slow", fast_gain=0.6, tau_slow_s=4.0)
    s, _ = advance_xy(slow, XYState.at_rest(), u, 4.0)
    assert s.vel[0] == pytest.approx(3.0 * (0.6 + 0.4 * (1 - math.exp(-1.0))))


@pytest.mark.parametrize("name", ["px4-sih", "arducopter-sitl"])
def test_presets_reach_the_command_and_respect_their_acceleration_limit(name: str) -> None:
    model = PRESETS[name]
    s: tuple[float, ...] = (0.0,) * 6
    v_prev = 0.0
    for _ in range(3000):  # 60 s in 20 ms steps
        s, _ = advance_xy_floats(model, s, (3.0, 0.0), 0.02)
        v = s[2] + s[4]  # fast + slow, north
        assert (v - v_prev) / 0.02 <= model.accel_max_m_s2 + 1e-9
        v_prev = v
    assert v_prev == pytest.approx(3.0, abs=0.01)


def test_the_mock_physics_uses_the_model() -> None:
    model = PRESETS["px4-sih"]
    state = physics.VehicleState(on_ground=False, down_m=-10.0)
    for _ in range(100):
        physics.advance(state, physics.Command(vn_m_s=3.0), 0.01, model=model)
    s, d = advance_xy(model, XYState.at_rest(), np.array([3.0, 0.0]), 1.0)
    assert (state.vn_m_s, state.north_m) == pytest.approx((s.vel[0], d[0]), abs=1e-9)
    assert state.vn_m_s < 2.2  # not the integrator's 3 m/s
    assert state.down_m == pytest.approx(-10.0)


def test_wander_is_a_pure_function_with_the_stated_spread() -> None:
    model = PRESETS["px4-sih"]
    a = wander_ne(model, 3, 1, 12.34)
    np.testing.assert_array_equal(a, wander_ne(model, 3, 1, 12.34))
    assert not np.allclose(a, wander_ne(model, 3, 2, 12.34))
    assert not np.allclose(a, wander_ne(model, 4, 1, 12.34))
    # The batch's Wander is the mock's wander_ne, vehicle i of seed s = instance i.
    batch = Wander(model, [3, 4], 3).at(12.34)
    np.testing.assert_allclose(batch[0, 1], a)
    np.testing.assert_allclose(batch[1, 2], wander_ne(model, 4, 2, 12.34))
    # Over a long time and many vehicles its standard deviation is wander_m.
    t = np.arange(0.0, 600.0, 1.0)
    w = Wander(model, list(range(20)), 4)
    samples = np.stack([w.at(float(x)) for x in t])
    assert np.std(samples) == pytest.approx(model.wander_m, rel=0.1)
    # Smooth: over 0.1 s it moves by a small fraction of its spread.
    steps = np.stack([w.at(0.1) - w.at(0.0)])
    assert np.sqrt(np.mean(steps**2)) < 0.1 * model.wander_m
    assert not wander_ne(PRESETS["integrator"], 0, 0, 5.0).any()


def test_configuration_names_the_bad_field() -> None:
    with pytest.raises(ConfigError, match="dynamics"):
        preset("px5")
    with pytest.raises(ConfigError, match="dynamics"):
        MockConfig(dynamics="px5")
    with pytest.raises(ConfigError, match="fast_gain"):
        Dynamics("x", fast_gain=1.5)
    with pytest.raises(ConfigError, match="tau_slow_s"):
        Dynamics("x", fast_gain=0.5)
    # Explicit --tau-s / --pos-noise-m replace the preset's values, nothing else.
    cfg = MockConfig(dynamics="px4-sih", tau_s=0.1, pos_noise_m=0.0).vehicle_config(0)
    assert cfg.model.tau_s == 0.1 and cfg.model.pos_noise_m == 0.0
    assert cfg.model.fast_gain == PRESETS["px4-sih"].fast_gain
    assert MockConfig().vehicle_config(0).model.instant
