"""rerun: a log built by really calling nf_step reproduces exactly with the same build."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from flightlog_helpers import MISSION, START_NS, TARGET_NE

from bridge.flightlog import FlightLogWriter
from bridge.flightlog.analysis import mission_config
from bridge.flightlog.cli import main
from bridge.flightlog.reader import read_log
from bridge.flightlog.rerun import rerun
from bridge.guidance import NFStep, nf_step


def _fly(path: Path, *, corrupt_at: int | None = None, steps: int = 60) -> None:
    """Three vehicles, Euler dt 0.1 s, each hearing the others; one vehicle loses its
    neighbours for a while (M varies). ``corrupt_at``: log a wrong command at that step."""
    mission = dict(MISSION, n=3, kappa=1.0, sensing_radius_m=15.0)
    cfg = mission_config(mission)
    q = np.array([[-40.0, 10.0], [-35.0, -30.0], [80.0, 60.0]])
    target = np.asarray(TARGET_NE)
    with FlightLogWriter(path, mission, START_NS) as log:
        for k in range(steps):
            t = 0.1 * k
            vel = np.zeros_like(q)
            for i in range(3):
                others = [j for j in range(3) if j != i and not (i == 2 and 20 <= k < 30)]
                nbrs = q[others]
                step = nf_step(q[i], nbrs, target, cfg)
                vel[i] = step.vel_ne_m_s
                logged: NFStep = step
                if corrupt_at == k and i == 1:
                    logged = replace(step, vel_ne_m_s=step.vel_ne_m_s + np.array([0.0, 0.25]))
                log.guidance(
                    i + 1,
                    t,
                    own_ne_m=q[i],
                    neighbours_ne_m=nbrs,
                    target_ne_m=target,
                    step=logged,
                    neighbour_ids=[j + 1 for j in others],
                )
                log.vehicle_state(i + 1, t, north_m=q[i, 0], east_m=q[i, 1], down_m=-20.0)
            q = q + 0.1 * vel


def test_rerun_of_unchanged_build_is_exact(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    _fly(path)
    report = rerun(read_log(path))
    assert report.steps == 180
    assert report.vehicles == [1, 2, 3]
    assert report.max_vel_diff_m_s == 0.0
    assert report.mean_vel_diff_m_s == 0.0
    assert report.max_phi_diff == 0.0
    teams = {m.data["n_team"] for m in read_log(path).messages if m.topic == "/vehicle/3/guidance"}
    assert teams == {1, 3}  # the lone phase was recorded (d_N infinite -> null)


def test_rerun_finds_a_changed_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "flight.mcap"
    _fly(path, corrupt_at=33)
    report = rerun(read_log(path))
    assert report.max_vel_diff_m_s == pytest.approx(0.25, rel=1e-9)
    assert report.worst_sysid == 2
    assert report.worst_t_s == pytest.approx(3.3)
    assert main(["rerun", str(path), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and out["steps"] == 180
    assert main(["rerun", str(path), "--tol", "0.3"]) == 0


def test_rerun_feeds_the_recorded_obstacles_back(tmp_path: Path) -> None:
    """A silent peer kept as an obstacle is an input of the step; rerun must use it."""
    mission = dict(MISSION, n=2, kappa=1.0, sensing_radius_m=15.0)
    cfg = mission_config(mission)
    target = np.asarray(TARGET_NE)
    own = target + np.array([60.0, 0.0])
    ghost = target + np.array([[52.0, 0.5]])  # 8 m ahead on its way in
    step = nf_step(own, np.zeros((0, 2)), target, cfg, ghost)
    blind = nf_step(own, np.zeros((0, 2)), target, cfg)
    assert np.linalg.norm(step.vel_ne_m_s - blind.vel_ne_m_s) > 0.1  # the obstacle matters
    path = tmp_path / "flight.mcap"
    with FlightLogWriter(path, mission, START_NS) as log:
        log.guidance(1, 0.0, own_ne_m=own, neighbours_ne_m=[], target_ne_m=target, step=step,
                     obstacles_ne_m=ghost, obstacle_ids=[2])  # fmt: skip
    flight = read_log(path)
    (rec,) = [m.data for m in flight.messages if m.topic == "/vehicle/1/guidance"]
    assert rec["obstacle_ids"] == [2] and rec["obstacles_ne_m"] == ghost.tolist()
    assert rerun(flight).max_vel_diff_m_s == 0.0
