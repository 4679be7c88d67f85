"""Batch simulator and the `nf-sitl sweep` command (contract fields)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from bridge.guidance import MissionConfig, nf_step
from bridge.guidance.metrics import trajectory_metrics
from sitl.batch import seeded_start, simulate

CFG = MissionConfig()
FIELDS = {
    "method",
    "n",
    "seed",
    "eta_d",
    "info_ratio",
    "radial_error",
    "spacing_error_deg",
    "min_distance_m",
    "collisions",
    "t_conv_s",
    "t_lb_s",
    "success",
    "target_north_east_m",
    "final_north_east_m",
}


def test_seeded_starts_are_deterministic_in_the_box_and_separated() -> None:
    a, b = seeded_start(7, 12, CFG), seeded_start(7, 12, CFG)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, seeded_start(8, 12, CFG))
    assert np.all(np.abs(a) <= 150.0)
    d = np.linalg.norm(a[:, None] - a[None], axis=-1) + np.eye(12) * 1e9
    assert d.min() >= 10.0


def test_batch_equals_per_vehicle_law_and_trajectory_metrics() -> None:
    # The vectorised batch must be the decentralized law, vehicle by vehicle.
    res = simulate("nf", 4, [3], CFG, duration_s=20.0, dt_s=0.05, record_every=1)
    q = seeded_start(3, 4, CFG)
    for _ in range(400):
        v = np.stack(
            [nf_step(q[i], np.delete(q, i, 0), np.zeros(2), CFG).vel_ne_m_s for i in range(4)]
        )
        q = q + 0.05 * v
    np.testing.assert_allclose(res.final_ne_m[0], q, atol=1e-9)
    assert res.trajectories is not None
    m = trajectory_metrics(res.t_s, res.trajectories[0], np.zeros(2), CFG)
    assert m == res.metrics[0]


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_sweep_json_has_the_contract_fields_per_run() -> None:
    p = run_cli("sweep", "--vehicles", "2,3", "--seeds", "0:3", "--duration", "150", "--json")
    assert p.returncode == 0, p.stderr
    recs = [json.loads(line) for line in p.stdout.splitlines()]
    assert len(recs) == 6
    for r in recs:
        assert set(r) >= FIELDS
        assert len(r["final_north_east_m"]) == r["n"]
        assert r["method"] == "nf" and r["success"] is True and r["collisions"] == 0
    assert [r["seed"] for r in recs] == [0, 1, 2, 0, 1, 2]


def test_sweep_table_and_baselines() -> None:
    p = run_cli(
        "sweep", "--vehicles", "5", "--seeds", "0:2", "--duration", "100", "--method", "nf,dnf"
    )
    assert p.returncode == 0, p.stderr
    assert "nf-sitl sweep" in p.stdout and "dnf" in p.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--vehicles", "40"], "largest team that fits this radius is 31"),
        (["--seeds", "a:b"], "--seeds"),
        (["--method", "bogus"], "method='bogus'"),
        (["--dt", "0"], "dt=0.0"),
    ],
)
def test_sweep_bad_input_is_one_clear_line(args: list[str], needle: str) -> None:
    p = run_cli("sweep", "--duration", "1", *args)
    assert p.returncode == 2
    assert needle in p.stderr and len(p.stderr.strip().splitlines()) == 1
