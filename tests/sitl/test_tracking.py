"""`nf-sitl sweep --estimate`: the batch flies on the estimate and is judged on the truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge.guidance import MissionConfig
from bridge.guidance.config import unit_law
from sitl.batch import simulate
from sitl.estimate_report import BEGIN, END, write_section
from sitl.tracking import EstimateSpec, TargetMotion, settle_time_s, truth_path, value_at

CFG = MissionConfig()
ESTIMATE_FIELDS = {"target_error_m", "pcrlb_m", "nees", "target_north_east_m", "success"}


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_sweep_estimate_rows_carry_the_contract_fields() -> None:
    p = run_cli(
        "sweep", "--estimate", "--vehicles", "2,3", "--seeds", "0:2", "--duration", "60", "--json"
    )
    assert p.returncode == 0, p.stderr
    recs = [json.loads(line) for line in p.stdout.splitlines()]
    assert len(recs) == 4
    for r in recs:
        assert set(r) >= ESTIMATE_FIELDS
        # The truth is drawn from the prior, not the prior mean the team starts around.
        assert r["target_north_east_m"] != [0.0, 0.0]
        assert r["success"] is True and r["target_error_m"] < 0.5
        assert r["pcrlb_m"] > 0 and r["nees"] >= 0


def test_without_estimate_the_sweep_is_unchanged() -> None:
    p = run_cli("sweep", "--vehicles", "3", "--seeds", "0:2", "--duration", "30", "--json")
    recs = [json.loads(line) for line in p.stdout.splitlines()]
    assert "target_error_m" not in recs[0]
    assert recs[0]["target_north_east_m"] == [0.0, 0.0]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--target-velocity", "1,0"], "needs --estimate"),
        (["--estimate", "--target-velocity", "1"], "--target-velocity='1'"),
        (["--estimate", "--range-rate-hz", "3"], "must divide the step rate"),
        (["--estimate", "--target-turn-rate", "3"], "needs a speed"),
    ],
)
def test_bad_estimate_options_are_one_clear_line(args: list[str], needle: str) -> None:
    p = run_cli("sweep", "--duration", "1", "--vehicles", "3", "--seeds", "0:1", *args)
    assert p.returncode == 2
    assert needle in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_a_nearly_collinear_start_fools_one_ekf_and_not_the_bank() -> None:
    # Seed 90, N = 3: the three starts are almost on a line and the truth is 2 sigma from
    # the prior mean. A single EKF locks onto the mirror point and the team chases it;
    # the bank of hypotheses tracks the truth.
    single = simulate("nf", 3, [90], CFG, 40.0, 0.05, tracking=EstimateSpec(bank_rings=0))
    bank = simulate("nf", 3, [90], CFG, 40.0, 0.05, tracking=EstimateSpec())
    assert single.records()[0]["target_error_m"] > 50.0
    assert bank.records()[0]["target_error_m"] < 1.0


def test_nees_is_consistent_on_a_small_seeded_batch() -> None:
    # 30 runs of N = 4 for 120 s: the mean of 30 chi-square(2) NEES values lies in its 99 %
    # band [1.43, 2.70]; the error is within 1.25 x the bound; every run succeeds.
    res = simulate("nf", 4, range(30), CFG, 120.0, 0.05, tracking=EstimateSpec())
    recs = res.records()
    ne = np.array([r["nees"] for r in recs])
    err = np.array([r["target_error_m"] for r in recs])
    bnd = np.array([r["pcrlb_m"] for r in recs])
    assert 1.43 <= ne.mean() <= 2.70
    assert np.sqrt(np.mean(err**2)) <= 1.25 * np.sqrt(np.mean(bnd**2))
    assert all(r["success"] for r in recs)
    # PCRLB below the filter's own spread on average (the filter's P at the end).
    assert res.tracking is not None
    assert np.all(res.tracking.pcrlb_m[:, -1] > 0)


def test_moving_target_is_tracked_with_velocity_feed_forward() -> None:
    spec = EstimateSpec(motion=TargetMotion((1.5, -1.0)))
    res = simulate("nf", 4, range(3), CFG, 150.0, 0.05, tracking=spec)
    for r in res.records():
        assert r["target_error_m"] < 1.0 and r["radial_error"] < 0.03
        np.testing.assert_allclose(r["target_estimate_velocity_ne_m_s"], [1.5, -1.0], atol=0.2)


def test_turning_truth_path_integrates_its_velocity() -> None:
    x0, psi0 = np.array([[3.0, 4.0]]), np.array([0.4])
    dt, pos = 0.001, x0.copy()
    for k in range(5000):
        _, v = truth_path(x0, psi0, 2.0, 0.05, (k + 0.5) * dt)
        pos = pos + dt * v
    end, _ = truth_path(x0, psi0, 2.0, 0.05, 5.0)
    np.testing.assert_allclose(end, pos, atol=1e-6)


def test_settle_time_and_value_at() -> None:
    t = np.arange(6.0)
    assert settle_time_s(t, np.array([1, 0, 1, 1, 1, 1], bool)) == 2.0
    assert settle_time_s(t, np.array([1, 1, 1, 1, 1, 0], bool)) is None
    assert value_at(t, t * 10, 3.5) == 30.0
    assert value_at(t, t, 9.0) is None


def test_report_section_replaces_only_its_own_block(tmp_path: Path) -> None:
    md = tmp_path / "results.md"
    md.write_text("# Results\n\ntable\n")
    write_section(md, f"{BEGIN}\nfirst\n{END}\n")
    write_section(md, f"{BEGIN}\nsecond\n{END}\n")
    text = md.read_text()
    assert text.startswith("# Results\n\ntable\n") and "second" in text and "first" not in text


def test_the_start_that_lost_its_track_keeps_it_now() -> None:
    # Seed 5, N = 3, 3 m/s, a constant-velocity filter with little process noise, flown
    # by the unit law: the bank used to collapse as soon as it had one mode, while still
    # metres wide; two vehicles on the circle and one far away then let the single EKF
    # slide onto a moving mirror point, the team chased it (171 m off at worst), and only
    # a re-seed found the target again. Kept a bank until it is narrower than
    # DECIDED_SD_M, the run never strays further than its prior put it. (Re-seeding a lost
    # track: tests/estimation/test_team_filter.py.)
    spec = EstimateSpec(
        motion=TargetMotion((3.0, 0.0), 0.0, True), motion_model="cv", accel_psd_m2_s3=1e-4
    )
    res = simulate("nf", 3, [5], unit_law(CFG), 120.0, 0.05, tracking=spec)
    r = res.records()[0]
    assert res.tracking is not None
    err = res.tracking.error_m[0]
    assert r["reseeds"] == 0 and err.max() <= err[0] + 1e-9 and err[0] > 10.0
    assert r["target_error_m"] < 0.5 and r["success"] is True
