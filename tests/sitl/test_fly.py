"""`nf-sitl fly` as a user runs it: real processes, real UDP, a real MCAP file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fly_helpers import fly_and_kill, nf_log_analyze, nf_sitl, no_process_mentions

from bridge.flightlog.reader import read_log

pytestmark = pytest.mark.slow


def test_fly_succeeds_and_the_log_gives_the_same_metrics(tmp_path: Path) -> None:
    out = tmp_path / "flight.mcap"
    p = nf_sitl("fly", "--vehicles", "3", "--speed", "4", "--json", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert summary["success"] is True and summary["criteria_held"] is True
    assert summary["collisions"] == 0 and summary["min_distance_m"] >= 5.0
    assert summary["eta_d"] >= 0.999 and summary["spacing_error_deg"] <= 1.0
    assert Path(summary["log"]) == out and Path(summary["plot"]).stat().st_size > 10_000
    lat = summary["command_latency"]  # the autopilots' reports matched to what was sent
    assert lat["matched"] > 100 and 0.0 <= lat["p50_s"] <= lat["p99_s"] <= lat["max_s"]
    assert summary["kept_up"] == (lat["p99_s"] <= 0.5)
    assert no_process_mentions(str(tmp_path))

    log = read_log(out)
    topics = {m.topic for m in log.messages}
    assert {"/vehicle/1/state", "/vehicle/2/state", "/vehicle/3/state", "/target/state"} <= topics
    analyzed = nf_log_analyze(out)
    for key in ("eta_d", "radial_error", "spacing_error_deg", "min_distance_m", "t_conv_s"):
        assert analyzed[key] == pytest.approx(summary[key], rel=1e-9, abs=1e-12), key


def test_fly_gives_up_at_the_duration_and_stops_everything(tmp_path: Path) -> None:
    out = tmp_path / "short.mcap"
    p = nf_sitl(
        "fly", "--vehicles", "2", "--speed", "10", "--duration", "8", "--json", "--out", str(out)
    )
    assert p.returncode == 1, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert summary["success"] is False and summary["reason"] == "duration reached"
    assert out.exists()
    assert no_process_mentions(str(tmp_path))


def test_dry_run_prints_one_command_per_process(tmp_path: Path) -> None:
    p = nf_sitl("fly", "--vehicles", "4", "--dry-run", "--out", str(tmp_path / "x.mcap"))
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stdout.splitlines() if not ln.startswith("#")]
    assert len(lines) == 5
    assert "mock-autopilot" in lines[0] and all("nf-bridge" in ln for ln in lines[1:])
    assert (tmp_path / "x.d" / "scenario.toml").exists()


def test_bad_scenario_key_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission]\nradius = 50\n")
    p = nf_sitl("fly", "--scenario", str(bad))
    assert p.returncode == 2
    assert "mission.radius" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_drift_compensation_brings_the_team_onto_its_goal_in_wind(tmp_path: Path) -> None:
    """Wind the mock's autopilot does not reject: with compensation the bridges learn it,
    send u_nf - w, and the law's own goal distance L goes to ~0. (Without, measured: the
    team never converges; after 600 s L is 0.6 to 1.1 m and the spacing error 5 deg.)"""
    scenario = tmp_path / "wind.toml"
    scenario.write_text(
        'name = "wind"\n'
        "[mission]\ntarget = [47.398642, 8.545861]\n"
        '[sim]\nvehicles = 3\npersonality = "px4"\nspeed = 10.0\n'
        'extra_args = ["--wind", "0.3,-0.2"]\n'
        "[bridge]\ndrift_compensation = true\n"
        "[harness]\nsettle_s = 10.0\n"
    )
    out = tmp_path / "flight.mcap"
    p = nf_sitl("fly", "--scenario", str(scenario), "--json", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(p.stdout)["success"] is True
    log = read_log(out)
    for sysid in (1, 2, 3):
        guidance = [m.data for m in log.messages if m.topic == f"/vehicle/{sysid}/guidance"]
        setpoints = [m.data for m in log.messages if m.topic == f"/vehicle/{sysid}/setpoint"]
        assert guidance[-1]["goal_distance_m"] < 0.15, guidance[-1]  # 0.6-1.1 m without
        # At the goal the law asks for ~0 and the bridge sends what cancels the wind.
        last = setpoints[-20]  # before the end action
        assert (last["vn_m_s"], last["ve_m_s"]) == pytest.approx((-0.3, 0.2), abs=0.1)


def test_a_process_that_dies_ends_the_flight_and_nothing_is_lost(tmp_path: Path) -> None:
    """The mock is SIGKILLed once the bridges fly: the harness says which process died and
    how, stops the rest, still merges the logs and prints the summary, and exits 1."""
    out = tmp_path / "flight.mcap"
    p = fly_and_kill("mock-autopilot", "fly", "--vehicles", "2", "--speed", "4", "--json",
                     "--out", str(out))  # fmt: skip
    assert p.returncode == 1, p.stderr[-3000:]
    assert "mock exited early with status -9 (SIGKILL)" in p.stderr
    summary = json.loads(p.stdout)
    assert summary["success"] is False
    assert summary["reason"] == "mock exited early with status -9 (SIGKILL)"
    log = read_log(out)  # merged from what the bridges wrote up to then
    assert {"/vehicle/1/state", "/vehicle/2/state"} <= {m.topic for m in log.messages}
    events = [m.data["message"] for m in log.messages if m.topic == "/events"]
    assert any("mock exited early" in e for e in events), events[-5:]
    assert no_process_mentions(str(tmp_path))
