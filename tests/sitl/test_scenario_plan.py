"""Scenarios, the flight plan (pure) and the tracker, without starting anything."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bridge.config import config_from_scenario
from bridge.errors import ConfigError
from bridge.frames import MissionFrame
from bridge.teamview import FlightTracker
from sitl.fly import make_signing_key
from sitl.plan import Ports, peers_broadcast_by_default, plan_flight
from sitl.scenario import Scenario, load_scenario, parse_scenario

SCENARIOS = sorted(Path(__file__).parents[2].joinpath("sitl", "scenarios").glob("*.toml"))


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_example_scenarios_load(path: Path) -> None:
    s = load_scenario(path)
    assert s.n >= 1 and s.sim.personality in ("px4", "ardupilot")


def test_builtin_default_equals_the_written_default() -> None:
    written = load_scenario(Path(__file__).parents[2] / "sitl/scenarios/default.toml")
    assert written == load_scenario(None)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[mision]\nradius_m = 3", "mision"),
        ("[mission]\nradius = 3", "mission.radius"),
        ("[sim]\nvehicles = 0", "sim.vehicles"),
        ("[sim]\npersonality = 'inav'", "sim.personality"),
        ("[sim]\ndynamics = 'px5-sih'", "sim.dynamics"),
        ("[sim]\nspeed = -1", "sim.speed"),
        ("[sim]\nvehicles = 40", "n"),
        ("[sim]\nspacing_m = 4", "sim.spacing_m"),
        ("[harness]\nsettle = 3", "harness.settle"),
        ("[mission]\nradius_m = -5", "radius_m"),
        ("[[vehicles]]\nconnect = 'udpin:0.0.0.0:14540'", "vehicles"),
        ("[mission\n", "scenario"),
    ],
)
def test_bad_scenarios_name_the_key(text: str, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario(text)
    assert info.value.field == field


def test_px4_sih_bridges_fly_the_drift_compensation_unless_the_scenario_says(
    tmp_path: Path,
) -> None:
    """Real PX4 SIH and the mock on its model: the drift measured from positions (the
    scenario's own [bridge] drift_compensation wins); elsewhere none."""
    ports = Ports(base=30000, gcs=31000, peer_base=31500)

    def drift(s: Scenario) -> tuple[bool, str]:
        plan = plan_flight(s, ports, tmp_path, 1)
        plan.scenario_path.write_text(plan.scenario_toml)
        cfg = config_from_scenario(plan.scenario_path, 0)
        return cfg.drift_compensation, cfg.drift_source

    base = load_scenario(None)
    assert drift(base) == (False, "velocity")  # the mock, q' = u
    assert drift(base.with_overrides(dynamics="px4-sih")) == (True, "position")
    assert drift(base.with_overrides(dynamics="arducopter-sitl")) == (False, "velocity")
    assert drift(base.with_overrides(simulator="px4")) == (True, "position")
    assert drift(base.with_overrides(simulator="ardupilot")) == (False, "velocity")
    off = parse_scenario('name = "off"\n[bridge]\ndrift_compensation = false\n')
    assert drift(off.with_overrides(simulator="px4")) == (False, "velocity")


def test_plan_wires_ports_and_every_bridge_reads_its_own_vehicle(tmp_path: Path) -> None:
    s = load_scenario(None).with_overrides(vehicles=4, speed=10.0)
    ports = Ports(base=30000, gcs=31000, peer_base=31500)
    plan = plan_flight(s, ports, tmp_path, start_unix_ns=123)
    mock = plan.mock.argv
    assert mock[mock.index("--base-port") + 1] == "30000"
    assert mock[mock.index("--gcs-port") + 1] == "31000"
    assert mock[mock.index("--speed") + 1] == "10"
    assert len(plan.bridges) == 4
    plan.scenario_path.write_text(plan.scenario_toml)
    for i, b in enumerate(plan.bridges):
        assert b.argv[b.argv.index("--vehicle") + 1] == str(i)
        assert b.argv[b.argv.index("--time-scale") + 1] == "10"
        cfg = config_from_scenario(plan.scenario_path, i)
        # The mock sends instance i's stream to base+i: the bridge must listen there.
        assert cfg.connect.endswith(f":{30000 + i}")
        assert cfg.peer_listen is not None and cfg.peer_listen.port == 31500 + i
        assert sorted(p.port for p in cfg.peers) == [31500 + j for j in range(4) if j != i]
        assert cfg.mission.radius_m == 50.0
        assert cfg.log_path == tmp_path / f"vehicle-{i}.mcap"
    assert "nf-bridge" in plan.bridges[0].shell()


def test_broadcast_peers_share_one_port_and_listen_on_no_other(tmp_path: Path) -> None:
    s = load_scenario(None).with_overrides(vehicles=4)
    ports = Ports(base=30000, gcs=31000, peer_base=31500)
    plan = plan_flight(s, ports, tmp_path, start_unix_ns=1, peer_broadcast=True)
    plan.scenario_path.write_text(plan.scenario_toml)
    for i in range(4):
        cfg = config_from_scenario(plan.scenario_path, i)
        assert cfg.peers == () and cfg.peer_listen is None
        assert cfg.peer_broadcast_port == 31504 and cfg.peer_broadcast_addr == "127.255.255.255"
    # The harness's default, unless the scenario chose a transport or the peers are
    # impaired (the impairment proxies sit in front of unicast sockets).
    assert peers_broadcast_by_default(s, impaired_peers=False)
    assert not peers_broadcast_by_default(s, impaired_peers=True)
    chosen = parse_scenario("[peers]\nunicast = true\n")
    assert not peers_broadcast_by_default(chosen, impaired_peers=False)


def test_tracker_holds_the_criteria_for_the_settle_time() -> None:
    s = load_scenario(None).with_overrides(vehicles=3)
    lat0, lon0 = s.mission["target"]
    frame = MissionFrame(lat0, lon0, 488.0)
    tr = FlightTracker(3, frame, np.zeros(2), s.mission_config(), 20.0, settle_s=5.0)

    def report(t: float, bearings_deg: list[float], radius: float = 50.0) -> None:
        for k, b in enumerate(bearings_deg):
            n, e = radius * math.cos(math.radians(b)), radius * math.sin(math.radians(b))
            lat, lon, alt = frame.to_geodetic(n, e, -20.0)
            tr.on_position(k + 1, t, lat, lon, alt, 20.0)
            tr.on_heartbeat(k + 1, "OFFBOARD", True)

    report(0.0, [0, 120, 240])
    st0 = tr.evaluate()
    assert st0.ok and st0.eta_d == pytest.approx(1.0, abs=1e-6) and not tr.done(st0)
    report(4.0, [0, 120, 240])
    assert not tr.done(tr.evaluate())
    report(5.5, [0, 120, 240])
    assert tr.done(tr.evaluate())
    report(6.0, [0, 100, 240])  # a gap error resets the clock
    st = tr.evaluate()
    assert not st.ok and st.held_s == 0.0 and st.spacing_error_deg == pytest.approx(20, abs=0.1)


def test_watchdogs_scale_with_speed_unless_strict(tmp_path: Path) -> None:
    ports = Ports(base=30000, gcs=31000, peer_base=31500)
    real = plan_flight(load_scenario(None), ports, tmp_path, 1)
    assert "--param" not in real.mock.argv and "--link-timeout" not in real.bridges[0].argv
    fast = plan_flight(load_scenario(None).with_overrides(speed=10.0), ports, tmp_path, 1)
    assert fast.mock.argv[fast.mock.argv.index("--param") + 1] == "COM_OF_LOSS_T=10"
    b = fast.bridges[0].argv
    assert b[b.index("--link-timeout") + 1] == "30" and b[b.index("--position-timeout") + 1] == "10"
    ardu = load_scenario(None).with_overrides(speed=4.0, personality="ardupilot")
    assert "GUID_TIMEOUT=12" in plan_flight(ardu, ports, tmp_path, 1).mock.argv
    strict = plan_flight(load_scenario(None).with_overrides(speed=10.0), ports, tmp_path, 1, True)
    assert "--param" not in strict.mock.argv and "--link-timeout" not in strict.bridges[0].argv


def test_tracker_reads_decoded_mavlink_messages() -> None:
    from bridge.mavlink.codec import MavlinkCodec

    frame = MissionFrame(47.4, 8.5, 488.0)
    tr = FlightTracker(2, frame, np.zeros(2), load_scenario(None).mission_config(), 20.0, 0.0)
    rx = MavlinkCodec(255, 190)
    for sysid, east in ((1, 50.0), (2, -50.0)):
        tx = MavlinkCodec(sysid, 1)
        lat, lon, alt = frame.to_geodetic(0.0, east, -20.0)
        gpi = tx.mav.global_position_int_encode(
            12_000, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 20_000, 0, 0, 0, 0
        )
        nofix = tx.mav.global_position_int_encode(13_000, 0, 0, 0, 0, 0, 0, 0, 0)
        hb = tx.mav.heartbeat_encode(2, 12, 129, 393216, 4, 3)  # armed, OFFBOARD
        onboard = MavlinkCodec(sysid, 191)
        other = onboard.mav.heartbeat_encode(18, 8, 0, 0, 4, 3)  # not the autopilot
        for raw in (tx.encode(gpi), tx.encode(hb), tx.encode(nofix), onboard.encode(other)):
            for msg in rx.parse_buffer(raw):
                tr.on_message(msg)
    st = tr.evaluate()
    assert st.sim_time_s == pytest.approx(12.0)  # from time_boot_ms; the no-fix one skipped
    assert st.seen == 2 and st.airborne == 2 and st.modes == {1: "OFFBOARD", 2: "OFFBOARD"}
    assert st.min_distance_m == pytest.approx(100.0, abs=0.05)


def test_the_vehicle_model_reaches_the_mock(tmp_path: Path) -> None:
    ports = Ports(base=20000, gcs=20100, peer_base=21000)
    default = plan_flight(load_scenario(None), ports, tmp_path, 1).mock.argv
    assert default[default.index("--dynamics") + 1] == "integrator"
    assert "--tau-s" not in default  # the model's own lag, unless the scenario sets one
    s = parse_scenario("[sim]\ndynamics = 'px4-sih'\ntau_s = 0.3")
    argv = plan_flight(s, ports, tmp_path, 1).mock.argv
    assert argv[argv.index("--dynamics") + 1] == "px4-sih"
    assert argv[argv.index("--tau-s") + 1] == "0.3"


def test_signing_plan_gives_every_bridge_and_the_mock_one_fresh_key(tmp_path: Path) -> None:
    first = make_signing_key(tmp_path)
    signing = make_signing_key(tmp_path)
    assert signing.key_hex != first.key_hex  # fresh per run
    assert signing.key_file.stat().st_mode & 0o777 == 0o600
    assert signing.key_file.read_text().strip() == signing.key_hex
    assert len(bytes.fromhex(signing.key_hex)) == 32
    s = load_scenario(None).with_overrides(vehicles=2)
    ports = Ports(base=30000, gcs=31000, peer_base=31500)
    plan = plan_flight(s, ports, tmp_path, 1, signing=signing)
    mock = plan.mock.argv
    assert mock[mock.index("--signing-key") + 1] == signing.key_hex
    plan.scenario_path.write_text(plan.scenario_toml)
    for i in range(2):
        cfg = config_from_scenario(plan.scenario_path, i)
        assert cfg.signing_key == bytes.fromhex(signing.key_hex)
        assert signing.key_hex not in repr(cfg)
    unsigned = plan_flight(s, ports, tmp_path, 1)
    assert "--signing-key" not in unsigned.mock.argv and "security" not in unsigned.scenario_toml
