"""nf-sitl vanish: a silent vehicle that is forgotten gets hit; one that is avoided does not."""

from __future__ import annotations

import io
import json
import math

import pytest

from bridge.errors import ConfigError
from bridge.guidance import MissionConfig
from sitl import cli
from sitl.vanish import simulate_vanish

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
