"""`nf-sitl fly --estimate`: the team finds the target from simulated ranges and flies on
the estimate; judged about the truth, which only the harness and the mock know."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from fly_helpers import nf_log_analyze, nf_sitl, no_process_mentions

from bridge.flightlog.reader import read_log
from bridge.frames import MissionFrame
from sitl.fly_estimate import FlyEstimate, prior_mean
from sitl.scenario import DEFAULT_HOME, DEFAULT_TARGET

pytestmark = pytest.mark.slow

# Chi-square with 2 degrees of freedom: P(NEES > 13.8) = 0.1 %.
NEES_999 = 13.8


# 4x, not 10x: four vehicles at 10x ask for about 2.5 cores (docs/sitl.md, "Keeping up").
# With the other test worker busy, a CI run's commands reached the autopilots 2 to 9 s
# (simulated) late, and the team took 216 s to converge: past what the test allows.
SPEED = 4.0


def _fly(tmp_path: Path, *extra: str) -> dict:  # type: ignore[type-arg]
    out = tmp_path / "flight.mcap"
    p = nf_sitl(
        "fly", "--vehicles", "4", "--speed", f"{SPEED:g}", "--estimate", "--duration", "300",
        "--json", "--out", str(out), *extra, timeout=200,
    )  # fmt: skip
    assert p.returncode in (0, 1), p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert no_process_mentions(str(tmp_path))
    return summary


def test_a_fixed_target_is_found_from_ranges_and_surrounded(tmp_path: Path) -> None:
    summary = _fly(tmp_path)
    keys = ("reason", "kept_up", "command_latency", "target_error_m", "nees", "pcrlb_m")
    why = {k: summary.get(k) for k in keys}
    # The mission about the truth; the bridges were given only a prior 30 m wide.
    assert summary["success"] is True, why
    assert summary["collisions"] == 0 and summary["min_distance_m"] >= 5.0
    assert summary["target_error_m"] < 1.0 and summary["nees"] < NEES_999, why
    assert summary["estimate_spread_m"] < 0.5, summary["estimate_spread_m"]
    assert 0.0 < summary["pcrlb_m"] < 1.0, why

    out = Path(summary["log"])
    log = read_log(out)
    ranges = [m for m in log.messages if m.topic.endswith("/range")]
    estimates = [m for m in log.messages if m.topic.endswith("/target_estimate")]
    assert {m.topic for m in estimates} == {f"/vehicle/{i}/target_estimate" for i in range(1, 5)}
    assert len(ranges) > 4 * 100  # 10 Hz per vehicle
    # The truth on /target/state is the scenario's target, which no bridge was given:
    # they flew on a prior drawn about it (sitl.fly_estimate.prior_mean, seed 0).
    truth = [m.data for m in log.messages if m.topic == "/target/state"]
    assert truth and all(d["lat_deg"] == pytest.approx(DEFAULT_TARGET[0]) for d in truth)
    frame = MissionFrame(*DEFAULT_TARGET, DEFAULT_HOME[2])
    offset = prior_mean(frame, np.zeros(2), FlyEstimate().prior_sigma_m, 0)
    assert float(np.hypot(*offset)) > 5.0  # the prior is not the truth
    first = estimates[0].data
    last = estimates[-1].data
    err = [math.hypot(d["north_m"] - truth[-1]["north_m"], d["east_m"] - truth[-1]["east_m"])
           for d in (first, last)]  # fmt: skip
    assert err[1] < err[0]
    analyzed = nf_log_analyze(out)
    for key in ("target_error_m", "nees", "pcrlb_m", "estimate_spread_m"):
        assert analyzed[key] == pytest.approx(summary[key], rel=1e-9), key


def test_a_moving_target_is_followed(tmp_path: Path) -> None:
    # At 4x: at 10x the commands' latency, tens of ms of wall time, is several tenths of
    # a second simulated, and a team chasing a target at 1.1 m/s lags it by the criteria's
    # margin (docs/sitl.md, "Flying on the estimate"); one loaded CI run missed there.
    summary = _fly(tmp_path, "--target-velocity", "1,0.5")
    why = {k: summary.get(k) for k in ("reason", "target_error_m", "nees", "radial_error")}
    assert summary["success"] is True, why
    assert summary["target_error_m"] < 1.0 and summary["nees"] < NEES_999, why
    log = read_log(Path(summary["log"]))
    truth = [m.data for m in log.messages if m.topic == "/target/state"]
    moved = math.hypot(truth[-1]["north_m"] - truth[0]["north_m"],
                       truth[-1]["east_m"] - truth[0]["east_m"])  # fmt: skip
    assert moved > 30.0 and truth[-1]["vn_m_s"] == pytest.approx(1.0)


def test_moving_target_flags_need_estimate() -> None:
    p = nf_sitl("fly", "--target-velocity", "1,0", "--dry-run")
    assert p.returncode == 2 and "needs --estimate" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
