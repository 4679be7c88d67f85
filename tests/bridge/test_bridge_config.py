"""Configuration: flags and scenario files, errors that name field and fix."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.cli import build_parser, config_from_args
from bridge.config import BridgeConfig, HostPort, config_from_scenario
from bridge.errors import ConfigError
from bridge.mavlink.link import LinkSpec, parse_url

SCENARIO = """
[mission]
target = [47.397742, 8.545594]
radius_m = 40.0
collision_radius_m = 4.0
max_speed_m_s = 4.0
altitude_m = 15.0
end_action = "land"

[peers]
rate_hz = 5
timeout_s = 1.5

[bridge]
time_scale = 10.0

[guidance]
kappa = 2.0

[mock]           # other parts' tables are ignored
vehicles = 2

[[vehicles]]
connect = "udpin:0.0.0.0:14540"
peer_listen = "127.0.0.1:15600"

[[vehicles]]
connect = "udpin:0.0.0.0:14541"
peer_listen = "127.0.0.1:15601"
log = "logs/v1.mcap"
"""


def test_flags() -> None:
    args = build_parser().parse_args(
        ["--connect", "udpin:0.0.0.0:14540", "--target", "47.1,8.2", "--radius", "30",
         "--peer", "127.0.0.1:15601", "--peer", "127.0.0.1:15602", "--end-action", "rtl",
         "--origin", "47,8,400", "--time-scale", "10"]
    )  # fmt: skip
    cfg = config_from_args(args)
    assert cfg.mission.radius_m == 30.0
    assert cfg.peers == (HostPort("127.0.0.1", 15601), HostPort("127.0.0.1", 15602))
    assert cfg.end_action == "rtl" and cfg.origin_lla == (47.0, 8.0, 400.0)
    assert cfg.time_scale == 10.0
    assert cfg.obstacle_memory_s == float("inf") and cfg.drift_compensation is False
    more = build_parser().parse_args(
        ["--connect", "udpin:0.0.0.0:14540", "--target", "47.1,8.2", "--obstacle-memory", "30",
         "--drift-compensation", "--drift-tau", "8", "--drift-max", "1.5"]
    )  # fmt: skip
    cfg = config_from_args(more)
    assert cfg.obstacle_memory_s == 30.0 and cfg.drift_compensation is True
    assert (cfg.drift_tau_s, cfg.drift_max_m_s) == (8.0, 1.5)
    assert (cfg.drift_source, cfg.drift_time_constant_s) == ("velocity", 8.0)
    by_position = build_parser().parse_args(
        ["--connect", "udpin:0.0.0.0:14540", "--target", "47.1,8.2", "--drift-compensation",
         "--drift-source", "position"]
    )  # fmt: skip
    cfg = config_from_args(by_position)
    # Each source has its own default time constant; a given one wins (above).
    assert (cfg.drift_source, cfg.drift_time_constant_s, cfg.drift_limit_m_s) == (
        "position",
        1.0,
        0.5,
    )
    plain = BridgeConfig(connect="udpin:0.0.0.0:14540", target_lat_deg=47, target_lon_deg=8)
    assert (plain.drift_time_constant_s, plain.drift_limit_m_s) == (5.0, 2.0)
    assert (cfg.mission.law, cfg.mission.accel_m_s2) == ("shaped", 1.5)  # the defaults
    law = build_parser().parse_args(
        ["--connect", "udpin:0.0.0.0:14540", "--target", "47.1,8.2", "--law", "unit",
         "--accel", "1.2", "--spacing-push", "chord"]
    )  # fmt: skip
    mission = config_from_args(law).mission
    assert (mission.law, mission.accel_m_s2, mission.spacing_push) == ("unit", 1.2, "chord")
    assert cfg.mission.spacing_push == "auto"


def test_scenario_and_override(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    cfg = config_from_scenario(f, 1, altitude_m=25.0)
    assert cfg.connect == "udpin:0.0.0.0:14541"
    assert cfg.peers == (HostPort("127.0.0.1", 15600),)  # every other vehicle
    assert cfg.peer_listen == HostPort("127.0.0.1", 15601)
    assert cfg.mission.radius_m == 40.0 and cfg.mission.kappa == 2.0
    assert cfg.altitude_m == 25.0 and cfg.end_action == "land" and cfg.time_scale == 10.0
    assert cfg.log_path == Path("logs/v1.mcap") and cfg.peer_rate_hz == 5
    args = build_parser().parse_args(["--scenario", str(f), "--vehicle", "0", "--radius", "60"])
    assert config_from_args(args).mission.radius_m == 60.0


def test_scenario_typo_names_the_key(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO.replace("radius_m = 40.0", "radius = 40.0"))
    with pytest.raises(ConfigError) as e:
        config_from_scenario(f, 0)
    assert e.value.field == "mission.radius"


def test_scenario_vehicle_out_of_range(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    with pytest.raises(ConfigError, match=r"vehicles 0\.\.1"):
        config_from_scenario(f, 2)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"resend_rate_hz": 3.0}, "resend_rate_hz"),
        ({"end_action": "crash"}, "end_action"),
        ({"time_scale": 0.0}, "time_scale"),
        ({"peer_timeout_s": 0.05}, "peer_timeout_s"),
        # Reports carry fixes: at 2 fixes a second a 0.4 s timeout drops every peer.
        ({"peer_timeout_s": 0.4, "position_rate_hz": 2.0}, "peer_timeout_s"),
        ({"geofence_radius_m": 10.0}, "geofence_radius_m"),
        ({"obstacle_memory_s": -1.0}, "obstacle_memory_s"),
        ({"drift_tau_s": 0.0}, "drift_tau_s"),
        ({"drift_max_m_s": float("inf")}, "drift_max_m_s"),
        ({"drift_max_m_s": 0.0}, "drift_max_m_s"),
        ({"drift_source": "gps"}, "drift_source"),
    ],
)
def test_invalid_values_name_the_field(kw: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError) as e:
        BridgeConfig(connect="udpin:0.0.0.0:14540", target_lat_deg=47, target_lon_deg=8, **kw)  # type: ignore[arg-type]
    assert e.value.field == field


def test_urls() -> None:
    assert parse_url("udpin:0.0.0.0:14540").kind == "udpin"
    assert parse_url("udpout:127.0.0.1:14580").port == 14580
    assert parse_url("tcp:127.0.0.1:5760").is_stream
    assert parse_url("udpin://:14540").host == "0.0.0.0"
    assert parse_url("/dev/ttyACM0,921600") == LinkSpec("serial", "/dev/ttyACM0", 921600)
    assert parse_url("serial:/dev/ttyUSB0:57600").port == 57600
    assert parse_url("/dev/ttyS1").port == 57600
    with pytest.raises(ConfigError, match="baud"):
        parse_url("/dev/ttyACM0,12345")
    with pytest.raises(ConfigError, match="scheme"):
        parse_url("http://x:1")


def test_cli_bad_flag_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli import main

    assert main(["--connect", "udpin:0.0.0.0:1", "--target", "95,8"]) == 2
    assert "latitude" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("kw", "field", "says"),
    [
        ({"altitude_m": "20"}, "altitude_m", "must be a number"),
        ({"resume_after_link_loss": 1}, "resume_after_link_loss", "must be true or false"),
        ({"vehicle_index": 1.5}, "vehicle_index", "a whole number or unset"),
        ({"end_action": ["hold"]}, "end_action", "one of 'hold', 'land', 'rtl'"),
        ({"log_path": 5}, "log_path", "a file path or unset"),
        ({"peers": ["127.0.0.1:1"]}, "peers", "a list of a HostPort"),
        ({"range_lag_s": True}, "range_lag_s", "a number or unset"),
    ],
)
def test_wrong_types_name_the_field_and_the_type(
    kw: dict[str, object], field: str, says: str
) -> None:
    with pytest.raises(ConfigError) as e:
        BridgeConfig(connect="udpin:0.0.0.0:14540", target_lat_deg=47, target_lon_deg=8, **kw)  # type: ignore[arg-type]
    assert e.value.field == field and says in str(e.value)


def test_scenario_values_of_the_wrong_type_are_config_errors(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO.replace("altitude_m = 15.0", "altitude_m = [15]"))
    with pytest.raises(ConfigError, match="altitude_m"):
        config_from_scenario(f, 0)
    f.write_text(SCENARIO.replace("time_scale = 10.0", "log_path = 0"))
    with pytest.raises(ConfigError, match=r"bridge\.log_path"):
        config_from_scenario(f, 0)
