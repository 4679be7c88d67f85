"""Mission configuration: every bad value is refused with an error naming the field."""

from __future__ import annotations

import math

import pytest

from bridge.errors import BridgeError, ConfigError
from bridge.guidance import MissionConfig, slot_chord_m


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("radius_m", 0.0),
        ("radius_m", -3.0),
        ("radius_m", math.nan),
        ("collision_radius_m", 0.0),
        ("max_speed_m_s", math.inf),
        ("max_speed_m_s", -1.0),
        ("k", 1.0),
        ("kappa", -0.1),
        ("b1", 0.7),
        ("sigma0_m2", 0.0),
        ("tau_s", 0.0),
        ("spacing_power", 4.0),
        ("spacing_linear", -0.1),
        ("sensing_radius_m", 4.0),
        ("radius_m", "50"),
        ("law", "smooth"),
        ("spacing_push", "radial"),
        ("accel_m_s2", 0.0),
        ("accel_m_s2", math.inf),
        ("response_s", -0.5),
    ],
)
def test_bad_values_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError) as info:
        MissionConfig(**{field: value})  # type: ignore[arg-type]
    assert info.value.field == field
    assert field in str(info.value)
    assert isinstance(info.value, ValueError) and isinstance(info.value, BridgeError)


def test_infeasible_team_names_the_largest_that_fits() -> None:
    cfg = MissionConfig(radius_m=20.0, collision_radius_m=5.0)
    largest = cfg.max_team_size()
    assert slot_chord_m(largest, 20.0) >= 10.0 > slot_chord_m(largest + 1, 20.0)
    cfg.check_team(largest)
    with pytest.raises(ConfigError) as info:
        cfg.check_team(largest + 1)
    assert info.value.field == "n"
    assert f"largest team that fits this radius is {largest}" in str(info.value)


def test_n2_chord_is_the_90_degree_chord() -> None:
    assert slot_chord_m(2, 50.0) == pytest.approx(50.0 * math.sqrt(2.0))
    assert slot_chord_m(6, 50.0) == pytest.approx(50.0)


def test_the_spacing_weight_is_isotropic_by_default_and_fixed_when_given() -> None:
    cfg = MissionConfig()
    for n in (3, 5, 8, 16):
        assert cfg.spacing_eps(n) == pytest.approx((slot_chord_m(n, 50.0) / 50.0) ** 2)
    assert MissionConfig(spacing_linear=0.1).spacing_eps(5) == 0.1
