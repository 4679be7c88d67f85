"""nf-sitl vanish: a silent vehicle that is forgotten gets hit; one that is avoided does not."""

from __future__ import annotations

import io
import json
import math

import pytest

from bridge.errors import ConfigError
from bridge.guidance import MissionConfig
from sitl import cli
from sitl.vanish import VanishRun, simulate_vanish

CFG = MissionConfig()
SEEDS = [17, 29, 33, 59]  # N = 8 starts where a peer falling silent at 20 s is flown into


def test_forgetting_a_silent_vehicle_collides_and_avoiding_it_does_not() -> None:
    forget = simulate_vanish(8, SEEDS, CFG, 20.0, "forget", duration_s=30.0)
    avoid = simulate_vanish(8, SEEDS, CFG, 20.0, "avoid", duration_s=30.0)
    assert all(r.collided and r.min_distance_to_silent_m < CFG.collision_radius_m for r in forget)
    for r in avoid:
        assert not r.collided
        assert r.min_distance_to_silent_m >= CFG.collision_radius_m
        assert r.min_distance_m >= CFG.collision_radius_m


def test_the_rest_converge_as_a_team_of_n_minus_1_around_the_obstacle() -> None:
    runs = simulate_vanish(5, [0, 1, 2], CFG, 0.0, "avoid", duration_s=150.0)
    for r in runs:
        assert r.success, r
        assert r.rest_spacing_error_deg <= 1.0 and r.rest_t_conv_s is not None
        assert r.min_distance_to_silent_m >= CFG.collision_radius_m


def test_bad_input_names_the_field() -> None:
    with pytest.raises(ConfigError, match="policy"):
        simulate_vanish(3, [0], CFG, 0.0, "ignore")
    with pytest.raises(ConfigError, match="at"):
        simulate_vanish(3, [0], CFG, 500.0, "avoid", duration_s=100.0)
    with pytest.raises(ConfigError, match="vehicles"):
        simulate_vanish(1, [0], CFG, 0.0, "avoid")


def test_cli_json_has_one_record_per_run(capsys: pytest.CaptureFixture[str]) -> None:
    args = cli.build_parser().parse_args(
        ["vanish", "--vehicles", "3", "--seeds", "0:2", "--at", "5", "--duration", "20",
         "--json"]
    )  # fmt: skip
    out = io.StringIO()
    assert args.func(args, out) == 0
    recs = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [(r["policy"], r["seed"]) for r in recs] == [
        ("forget", 0), ("forget", 1), ("avoid", 0), ("avoid", 1)
    ]  # fmt: skip
    assert all(math.isfinite(r["min_distance_to_silent_m"]) for r in recs)
    assert cli.main(["vanish", "--at", "x"]) == 2
    assert "at" in capsys.readouterr().err


COASTING = [12, 55, 70]  # N = 8 starts where a vehicle that flies on is flown into


def test_a_vehicle_that_flies_on_is_avoided_along_its_path_not_at_its_last_report() -> None:
    """Its bridge died: it flies its last setpoint for ArduPilot's GUID_TIMEOUT (3 s),
    then stops. Avoided at its last report (the bridge's first design) it is flown into;
    avoided along the path its last velocity gives, as the bridge does now, it is not,
    and that path costs nothing when it stopped at once instead."""

    def fly(coast_s: float, carry_s: float) -> list[VanishRun]:
        return simulate_vanish(
            8, COASTING, CFG, 20.0, "avoid", duration_s=40.0, member_s=2.0,
            coast_s=coast_s, carry_s=carry_s,
        )  # fmt: skip

    assert all(r.collided for r in fly(3.0, 0.0))
    for coast_s in (0.0, 1.0, 3.0):
        for r in fly(coast_s, 3.0):
            assert not r.collided and r.min_distance_to_silent_m >= CFG.collision_radius_m, r


def test_carrying_it_to_one_point_fails_when_it_stopped_at_once() -> None:
    """The other single-point model: its report carried forward as a member's is. A
    vehicle that lost its link and stopped where it reported is then not avoided."""
    runs = simulate_vanish(
        8, list(range(100)), CFG, 20.0, "avoid", duration_s=40.0, member_s=2.0,
        coast_s=0.0, carry_s=1.0, carry_point=True,
    )  # fmt: skip
    assert sum(r.collided for r in runs) >= 1
