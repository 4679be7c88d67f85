"""`nf-sitl fly --sim px4|ardupilot`: the whole pipeline on real firmware, as a user runs it.

Skipped, with the reason, when NF_PX4_SITL / NF_ARDUPILOT_SITL is not set (the tests
that need no firmware, the missing-build message, always run).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from fly_helpers import fly_and_kill, nf_log_analyze, nf_sitl, no_process_mentions

from bridge.flightlog.reader import read_log
from bridge.mavlink.autopilots import AUTOPILOTS
from sitl.firmware import ENV_VARS, PX4_FAULT

# Three vehicles, homes 10 m apart eastwards from the default home; the target 40 m
# north of the middle one, found from ranges (--estimate). Small, so that a flight is
# over in about a minute.
SCENARIO = """\
name = "realsitl"
[mission]
target = [47.3981018, 8.5457265]
radius_m = 30.0
altitude_m = 10.0
end_action = "{end_action}"
[sim]
vehicles = 3
[harness]
settle_s = 10.0
"""
# PX4 at 2x: see test_bridge_realsitl.py. ArduPilot at 4x: at 8x, beside another flight
# of the suite on the other core, its 3 SITL instances fell to 2.5x, the harness lagged,
# and each bridge dropped most of its ranges (twice in 5 whole-suite runs).
SPEED = {"px4": 2.0, "ardupilot": 4.0}
# The end action the bridges fly when the harness stops them: one per firmware, so that
# between this file and test_bridge_realsitl.py (land) every end action is confirmed.
END_ACTION = {"px4": "rtl", "ardupilot": "hold"}


@pytest.mark.realsitl
@pytest.mark.slow
@pytest.mark.xdist_group("realsitl")  # one real flight at a time (test_bridge_realsitl.py)
@pytest.mark.timeout(300)  # above nf_sitl's own 240 s, so that its failure is what reports
# Up to twice more if, and only if, the failure shows PX4's own fault (sitl.firmware.px4_fault).
@pytest.mark.flaky(reruns=2, only_rerun=[PX4_FAULT])
@pytest.mark.parametrize("sim", ["px4", "ardupilot"])
def test_fly_on_real_firmware_end_to_end(sim: str, tmp_path: Path) -> None:
    if not os.environ.get(ENV_VARS[sim]):
        pytest.skip(f"{ENV_VARS[sim]} is not set: no {sim} SITL build to fly (docs/sitl.md)")
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO.format(end_action=END_ACTION[sim]))
    out = tmp_path / "flight.mcap"
    p = nf_sitl(
        "fly", "--scenario", str(scenario), "--sim", sim, "--speed", f"{SPEED[sim]:g}",
        "--estimate", "--duration", "150", "--json", "--out", str(out), timeout=240,
    )  # fmt: skip
    assert p.returncode in (0, 1), p.stderr[-3000:]
    summary = json.loads(p.stdout)
    # What a failure must show, since a CI log is all one gets: the outcome's fields and
    # the harness's status lines (the flight's progress every 5 s of wall time).
    keys = ("reason", "achieved_speed", "kept_up", "guidance_start_s", "sim_time_s",
            "wall_time_s", "eta_d", "radial_error", "spacing_error_deg", "t_conv_s",
            "target_error_m", "nees", "pcrlb_m", "estimate_spread_m",
            "range_simulator", "firmware_faults")  # fmt: skip
    log = read_log(out)
    events = [m.data["message"] for m in log.messages if m.topic == "/events"]
    # ... and what each bridge's tracking took in and dropped.
    tracking = [e for e in events if e.startswith("tracking:")]
    why = f"{ {k: summary.get(k) for k in keys} }\n" + "\n".join(
        [*tracking, *p.stderr.splitlines()[-30:]]
    )
    assert summary["sim"] == sim and summary["n"] == 3
    # The team flew the mission on the firmware: airborne, spread on the circle, no
    # collision. (Whether it also settles to the criteria is the guidance's business and
    # is measured in docs/sitl.md; PX4's teams hunt, which the smoothness issue tackles.)
    assert summary["collisions"] == 0 and summary["min_distance_m"] >= 5.0, why
    assert summary["eta_d"] >= 0.99 and summary["radial_error"] <= 0.03, why
    # About the truth: the bridges flew on their estimate from the harness's simulated
    # ranges (sitl.fly_estimate.RangeSimulator, fed the firmware's positions), given a
    # prior 30 m wide. NEES < 13.8: chi-square(2) at 99.9 %. The noise is the seed's
    # (each vehicle's slot has its own draw), so this flight repeats: NEES 0.16 to 4.3
    # in 22 flights (docs/sitl.md, "Estimate flights on real firmware, repeated").
    assert summary["target_error_m"] < 1.0 and summary["nees"] < 13.8, why
    assert 0.3 * SPEED[sim] < summary["achieved_speed"] <= 1.05 * SPEED[sim], why
    # Every process was stopped: nothing mentions the run's folder any more.
    assert no_process_mentions(str(tmp_path))

    states = {m.topic for m in log.messages if m.topic.endswith("/state")}
    assert len(states - {"/target/state"}) == 3, states
    # Each bridge flew its end action and saw it in the firmware's HEARTBEAT.
    ap = AUTOPILOTS[sim]
    mode = {"hold": ap.hold_mode, "land": ap.land_mode, "rtl": ap.rtl_mode}[END_ACTION[sim]]
    confirmed = [e for e in events if e == f"end action: HEARTBEAT shows {mode}"]
    assert len(confirmed) == 3, [e for e in events if "end action" in e]
    analyzed = nf_log_analyze(out)
    for key in ("eta_d", "radial_error", "spacing_error_deg", "min_distance_m"):
        assert analyzed[key] == pytest.approx(summary[key], rel=1e-9, abs=1e-12), key


@pytest.mark.parametrize("sim", ["px4", "ardupilot"])
def test_a_missing_build_is_one_line_naming_the_flag_and_the_variable(
    sim: str, tmp_path: Path
) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ENV_VARS.values()}
    p = nf_sitl("fly", "--sim", sim, "--out", str(tmp_path / "x.mcap"), env=env, timeout=30)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert f"--{sim}-sitl" in lines[0] and ENV_VARS[sim] in lines[0] and "docs/sitl.md" in lines[0]


def test_a_folder_that_is_no_build_is_named(tmp_path: Path) -> None:
    p = nf_sitl("fly", "--sim", "px4", "--px4-sitl", str(tmp_path), timeout=30)
    assert p.returncode == 2
    assert str(tmp_path) in p.stderr and "bin/px4" in p.stderr


@pytest.mark.realsitl
@pytest.mark.slow
@pytest.mark.xdist_group("realsitl")
@pytest.mark.timeout(240)
@pytest.mark.parametrize(
    ("sim", "victim"), [("px4", "px4-bin/px4"), ("ardupilot", "arducopter -S")]
)
def test_a_killed_sitl_instance_ends_the_flight_and_nothing_is_left(
    sim: str, victim: str, tmp_path: Path
) -> None:
    """A real SITL process SIGKILLed mid-flight: the harness names it and its signal,
    stops the bridges and the other instance, merges the logs and exits 1."""
    if not os.environ.get(ENV_VARS[sim]):
        pytest.skip(f"{ENV_VARS[sim]} is not set: no {sim} SITL build to fly (docs/sitl.md)")
    out = tmp_path / "flight.mcap"
    p = fly_and_kill(victim, "fly", "--sim", sim, "--vehicles", "2", "--speed",
                     f"{SPEED[sim]:g}", "--json", "--out", str(out), timeout=150)  # fmt: skip
    assert p.returncode == 1, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert summary["success"] is False
    assert summary["reason"].startswith(f"{sim}-"), summary["reason"]
    assert summary["reason"].endswith("exited early with status -9 (SIGKILL)")
    # Merged from what both bridges wrote (sysids follow the free SITL instances).
    states = {m.topic for m in read_log(out).messages if m.topic.endswith("/state")}
    assert len(states - {"/target/state"}) == 2, states
    assert no_process_mentions(str(tmp_path))
