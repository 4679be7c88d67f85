"""Batch simulator and the `nf-sitl sweep` command (contract fields)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from bridge.errors import ConfigError
from bridge.guidance import MissionConfig, nf_step
from bridge.guidance.metrics import trajectory_metrics
from bridge.guidance.shaping import CommandShaper
from mock_autopilot.dynamics import PRESETS, Wander, XYState, advance_xy
from sitl.batch import BatchResult, Drift, seeded_start, simulate

CFG = MissionConfig()
FIELDS = {
    "method",
    "dynamics",
    "judged_on",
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


def _per_vehicle(q: np.ndarray, shapers: list[CommandShaper], dt: float) -> np.ndarray:
    """Each vehicle's own law and own command shaper, as each bridge flies it."""
    out = []
    for i, shaper in enumerate(shapers):
        others = np.delete(q, i, 0)
        want = nf_step(q[i], others, np.zeros(2), CFG).vel_ne_m_s
        out.append(shaper.step(want, q[i], others, np.ones(len(others), dtype=bool), dt))
    return np.stack(out)


def test_batch_equals_per_vehicle_law_and_trajectory_metrics() -> None:
    # The vectorised batch must be the decentralized law, vehicle by vehicle.
    res = simulate("nf", 4, [3], CFG, duration_s=20.0, dt_s=0.05, record_every=1)
    q = seeded_start(3, 4, CFG)
    shapers = [CommandShaper(CFG) for _ in range(4)]
    for _ in range(400):
        q = q + 0.05 * _per_vehicle(q, shapers, 0.05)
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
        # Smoothness (contract): a converged run flew at least its optimal matching's
        # distance, and once held an integrator team is nearly still.
        assert isinstance(r["reversals"], int) and r["reversals"] >= 0
        assert r["path_ratio"] >= 1.0 - 1e-9
        assert r["held_speed_m_s"] is not None and 0.0 <= r["held_speed_m_s"] < 0.5
        assert isinstance(r["settled"], bool)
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


def test_batch_flies_the_mock_models_and_judges_reported_or_true_positions() -> None:
    seeds = [0, 1]
    ideal = simulate("nf", 3, seeds, CFG, duration_s=40.0, record_every=1)
    ardu = simulate("nf", 3, seeds, CFG, duration_s=40.0, record_every=1,
                    dynamics="arducopter-sitl")  # fmt: skip
    assert ideal.records()[0]["dynamics"] == "integrator"
    assert ardu.records()[0]["dynamics"] == "arducopter-sitl"
    assert ideal.trajectories is not None and ardu.trajectories is not None
    # The first step: the command starts at rest and grows by accel_m_s2 dt a step; the
    # integrator flies it at once, ArduCopter's model lags it.
    step_ideal = np.linalg.norm(ideal.trajectories[:, 1] - ideal.trajectories[:, 0], axis=-1)
    step_ardu = np.linalg.norm(ardu.trajectories[:, 1] - ardu.trajectories[:, 0], axis=-1)
    assert step_ideal.max() == pytest.approx(CFG.accel_m_s2 * 0.05 * 0.05)
    assert 0.0 < step_ardu.max() < step_ideal.max()
    # Exactly the model's closed form, step by step, under the same law.
    q = seeded_start(0, 3, CFG)
    xy = XYState.at_rest((3,))
    shapers = [CommandShaper(CFG) for _ in range(3)]
    for _ in range(20):
        u = _per_vehicle(q, shapers, 0.05)
        xy, disp = advance_xy(PRESETS["arducopter-sitl"], xy, u, 0.05)
        q = q + disp
    np.testing.assert_allclose(ardu.trajectories[0, 20], q, atol=1e-9)
    # Without position noise what is reported is the truth; with PX4's wander it is not.
    truth = simulate("nf", 3, seeds, CFG, duration_s=40.0, dynamics="arducopter-sitl",
                     judge="truth")  # fmt: skip
    assert truth.metrics == ardu.metrics
    px4 = simulate("nf", 3, seeds, CFG, duration_s=40.0, dynamics="px4-sih")
    px4_true = simulate("nf", 3, seeds, CFG, duration_s=40.0, dynamics="px4-sih", judge="truth")
    np.testing.assert_array_equal(px4.final_ne_m, px4_true.final_ne_m)
    assert px4.metrics[0].radial_error != px4_true.metrics[0].radial_error
    assert px4.records()[0]["judged_on"] == "reported"


def test_batch_wander_is_the_mock_instance_wander() -> None:
    w = Wander(PRESETS["px4-sih"], [7], 2)
    from mock_autopilot.dynamics import wander_ne

    np.testing.assert_allclose(w.at(3.0)[0, 1], wander_ne(PRESETS["px4-sih"], 7, 1, 3.0))


def test_sweep_dynamics_flag() -> None:
    p = run_cli("sweep", "--vehicles", "2", "--seeds", "0:2", "--duration", "30",
                "--dynamics", "px4-sih", "--json")  # fmt: skip
    assert p.returncode == 0, p.stderr
    recs = [json.loads(line) for line in p.stdout.splitlines()]
    assert [r["dynamics"] for r in recs] == ["px4-sih", "px4-sih"]
    bad = run_cli("sweep", "--duration", "1", "--dynamics", "px5")
    assert bad.returncode == 2 and "--dynamics" in bad.stderr


def test_drift_from_the_reported_position_holds_a_px4_team_on_its_slots() -> None:
    """PX4's model wanders where its reported velocity does not show it (the firmware's
    does the same): the drift measured from positions cancels it, the one measured from
    the velocity flown only cancels the model's slow velocity convergence. (Uncompensated,
    a team may still meet the criteria now and then, by chance: both of these did within
    41 s once the spacing push went along the circle; what it cannot do is hold the
    radius.)"""
    seeds = [0, 1]
    plain = simulate("nf", 3, seeds, CFG, 100.0, dynamics="px4-sih", drift=None)
    by_pos = simulate("nf", 3, seeds, CFG, 100.0, dynamics="px4-sih", drift=Drift("position"))
    by_vel = simulate("nf", 3, seeds, CFG, 100.0, dynamics="px4-sih",
                      drift=Drift("velocity", tau_s=1.0))  # fmt: skip
    assert all(m.success and m.collisions == 0 for m in by_pos.metrics)
    assert all(m.t_conv_s is not None and m.t_conv_s < 60.0 for m in by_pos.metrics)
    radial = [sum(m.radial_error for m in res.metrics) for res in (by_pos, by_vel, plain)]
    assert radial[0] < 0.5 * radial[1] < 0.5 * radial[2], radial


def test_each_model_flies_its_own_drift_compensation_unless_told_off() -> None:
    """PX4 SIH's model flies with the drift measured from positions, as nf-sitl fly gives
    PX4 SIH's bridges; the others, and --drift-compensation off, fly none."""
    seeds = [0, 1]

    def t_conv(res: BatchResult) -> list[float | None]:
        return [m.t_conv_s for m in res.metrics]

    default = simulate("nf", 3, seeds, CFG, 100.0, dynamics="px4-sih")
    by_pos = simulate("nf", 3, seeds, CFG, 100.0, dynamics="px4-sih", drift=Drift("position"))
    off = simulate("nf", 3, seeds, CFG, 100.0, dynamics="px4-sih", drift=None)
    assert t_conv(default) == t_conv(by_pos) != t_conv(off)
    ardu = simulate("nf", 3, seeds, CFG, 60.0, dynamics="arducopter-sitl")
    ardu_off = simulate("nf", 3, seeds, CFG, 60.0, dynamics="arducopter-sitl", drift=None)
    assert np.array_equal(ardu.final_ne_m, ardu_off.final_ne_m)

    def cli(*extra: str) -> list[float | None]:
        p = run_cli("sweep", "--vehicles", "3", "--seeds", "0:2", "--duration", "100",
                    "--dynamics", "px4-sih", "--json", *extra)  # fmt: skip
        assert p.returncode == 0, p.stderr
        return [json.loads(line)["t_conv_s"] for line in p.stdout.splitlines()]

    assert cli() == t_conv(default)
    assert cli("--drift-compensation", "off") == t_conv(off)
    with pytest.raises(ConfigError, match="drift"):
        simulate("nf", 2, [0], CFG, 1.0, drift="models")


def test_drift_compensation_is_held_to_the_speed_limit_and_checked() -> None:
    cfg = MissionConfig(max_speed_m_s=2.0)
    res = simulate("nf", 2, [0], cfg, 30.0, record_every=1, dynamics="px4-sih",
                   drift=Drift("position"))  # fmt: skip
    assert res.trajectories is not None
    speed = np.linalg.norm(np.diff(res.trajectories, axis=1), axis=-1) / 0.05
    assert 1.9 < speed.max() <= 2.0 + 1e-9  # the compensation never adds to the limit
    with pytest.raises(ConfigError, match="drift"):
        Drift("gps")
    with pytest.raises(ConfigError, match="tau_s"):
        Drift("position", tau_s=0.0)
    bad = run_cli("sweep", "--duration", "1", "--drift-compensation", "gps")
    assert bad.returncode == 2 and "--drift-compensation" in bad.stderr
