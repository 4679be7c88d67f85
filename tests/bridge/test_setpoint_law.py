"""The bridge's setpoint law (bridge/setpoint_law.py): pure, time passed in."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bridge.config import BridgeConfig
from bridge.guidance import MissionConfig, nf_step
from bridge.guidance.config import unit_law
from bridge.setpoint_law import GuidanceInputs, SetpointLaw

TARGET = np.array([0.0, 0.0])
NONE = np.zeros((0, 2))


def config(mission: MissionConfig | None = None, **kw: object) -> BridgeConfig:
    return BridgeConfig(
        connect="udpin:127.0.0.1:14540",
        target_lat_deg=47.0,
        target_lon_deg=8.0,
        mission=mission or MissionConfig(),
        **kw,  # type: ignore[arg-type]
    )


def inputs(t_s: float, own: tuple[float, float], **kw: object) -> GuidanceInputs:
    base: dict[str, object] = dict(
        t_s=t_s, own_ne_m=np.array(own), rel_alt_m=20.0, neighbours_ne_m=NONE,
        obstacles_ne_m=NONE, target_ne_m=TARGET, target_vel_ne_m_s=np.zeros(2),
    )  # fmt: skip
    base.update(kw)
    return GuidanceInputs(**base)  # type: ignore[arg-type]


def test_unit_law_is_the_nf_step_with_altitude_hold_and_yaw_at_the_target() -> None:
    cfg = config(unit_law(MissionConfig()))
    law = SetpointLaw(cfg)
    own, nb = np.array([80.0, 10.0]), np.array([[-60.0, 5.0]])
    sp = law.guidance(inputs(1.0, (80.0, 10.0), neighbours_ne_m=nb, rel_alt_m=15.0))
    expected = nf_step(own, nb, TARGET, cfg.mission, NONE).vel_ne_m_s
    assert np.allclose(sp.vel_ned_m_s[:2], expected)
    assert sp.vel_ned_m_s[2] == pytest.approx(-min(0.5 * 5.0, cfg.climb_speed_m_s))  # climb
    assert sp.yaw_rad == pytest.approx(math.atan2(-10.0, -80.0))
    assert sp.team_warning is None


def test_target_velocity_is_fed_forward_and_the_speed_clamped() -> None:
    cfg = config(unit_law(MissionConfig(max_speed_m_s=5.0)))
    still = SetpointLaw(cfg).guidance(inputs(1.0, (50.0, 0.0)))  # on the circle: ~0 gradient
    ff = np.array([0.0, 3.0])
    moving = SetpointLaw(cfg).guidance(inputs(1.0, (50.0, 0.0), target_vel_ne_m_s=ff))
    assert np.allclose(moving.vel_ned_m_s[:2] - still.vel_ned_m_s[:2], ff, atol=1e-9)
    fast = SetpointLaw(cfg).guidance(inputs(1.0, (50.0, 0.0), target_vel_ne_m_s=np.array([9, 9])))
    assert math.hypot(*fast.vel_ned_m_s[:2]) == pytest.approx(5.0)


def test_shaped_law_slews_at_its_acceleration_limit_and_restarts_after_a_hover() -> None:
    cfg = config(MissionConfig())
    law = SetpointLaw(cfg)
    first = law.guidance(inputs(0.0, (150.0, 0.0))).vel_ned_m_s[:2]
    assert np.allclose(first, 0.0)  # dt 0 from rest: no room to accelerate yet
    second = law.guidance(inputs(0.1, (150.0, 0.0))).vel_ned_m_s[:2]
    assert np.linalg.norm(second - first) == pytest.approx(cfg.mission.accel_m_s2 * 0.1)
    law.hover(np.array([150.0, 0.0]), TARGET)
    again = law.guidance(inputs(5.0, (150.0, 0.0))).vel_ned_m_s[:2]
    assert np.allclose(again, 0.0)  # not 4.9 s of acceleration carried across the hover


def test_drift_is_learnt_only_while_a_guidance_command_is_in_force() -> None:
    cfg = config(unit_law(MissionConfig()), drift_compensation=True, drift_tau_s=1.0)
    wind = np.array([1.0, -0.5])
    law = SetpointLaw(cfg)
    sent = law.guidance(inputs(0.0, (50.0, 0.0))).vel_ned_m_s[:2]
    for k in range(1, 200):
        t = 0.1 * k
        sent = law.guidance(inputs(t, (50.0, 0.0), measured=(t, sent + wind))).vel_ned_m_s[:2]
    assert law.drift is not None
    assert np.allclose(law.drift.estimate_ne_m_s, wind, atol=0.02)
    before = law.drift.estimate_ne_m_s.copy()
    law.hover(np.array([50.0, 0.0]), TARGET)  # restarts the estimate
    assert np.allclose(law.drift.estimate_ne_m_s, 0.0)
    # A sample measured under the hover is not learnt from: the estimator restarts with
    # the next one (which only dates it) and learns from the one after.
    sent = law.guidance(inputs(30.0, (50.0, 0.0), measured=(30.0, before + 5.0))).vel_ned_m_s[:2]
    sent = law.guidance(inputs(30.1, (50.0, 0.0), measured=(30.1, sent + wind))).vel_ned_m_s[:2]
    assert np.allclose(law.drift.estimate_ne_m_s, 0.0)
    law.guidance(inputs(30.2, (50.0, 0.0), measured=(30.2, sent + wind)))
    assert 0.0 < law.drift.estimate_ne_m_s[0] < wind[0]


def test_a_team_that_does_not_fit_is_warned_once_per_size() -> None:
    # Radius 10 m with collision radius 5 m: six vehicles cannot be spaced on it.
    cfg = config(dataclasses.replace(MissionConfig(), radius_m=10.0))
    law = SetpointLaw(cfg)
    nb = np.array([[10.0 * math.cos(a), 10.0 * math.sin(a)] for a in np.arange(1, 6)])
    first = law.guidance(inputs(0.0, (10.0, 0.0), neighbours_ne_m=nb))
    assert first.team_warning is not None and "team of 6" in first.team_warning
    assert law.guidance(inputs(0.1, (10.0, 0.0), neighbours_ne_m=nb)).team_warning is None
    assert law.guidance(inputs(0.2, (10.0, 0.0))).team_warning is None  # a team of 1 fits
