"""Vehicles on clocks of their own (bridge/flightlog/clocks.py): the shift between two
clocks found from what one bridge saw of the other, and a merged log analysed on one
time line, where comparing the raw stamps showed a collision that never happened."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from flightlog_helpers import MISSION, START_NS

from bridge.flightlog import FlightLogWriter
from bridge.flightlog.analysis import analyze_log
from bridge.flightlog.clocks import APPLY_MIN_S, clock_shift_s, clock_shifts_s
from bridge.flightlog.reader import read_log
from bridge.guidance import NFStep


def _track(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A vehicle on a 40 m circle at 3 m/s: positions and velocities at t."""
    w = 3.0 / 40.0
    ne = 40.0 * np.stack([np.cos(w * t), np.sin(w * t)], axis=-1)
    vel = 3.0 * np.stack([-np.sin(w * t), np.cos(w * t)], axis=-1)
    return ne, vel


@pytest.mark.parametrize("shift_s", [-4.7, 0.3, 2.0, 37.5])
def test_the_shift_between_two_clocks_is_found_from_the_view(shift_s: float) -> None:
    rng = np.random.default_rng(7)
    own_t = np.arange(0.0, 120.0, 0.1)  # the peer's states, on its clock
    ne, vel = _track(own_t)
    view_t = np.arange(10.0, 110.0, 0.5)  # the viewer's clock: the peer's time + shift
    view = _track(view_t - shift_s)[0] + rng.normal(0.0, 0.05, (view_t.size, 2))
    d = clock_shift_s(view_t, view, own_t, ne, vel)
    assert d == pytest.approx(shift_s, abs=0.01)


def test_a_peer_at_rest_or_out_of_reach_decides_nothing() -> None:
    own_t = np.arange(0.0, 60.0, 0.1)
    still = np.zeros((own_t.size, 2))
    view_t = np.arange(5.0, 55.0, 0.5)
    assert clock_shift_s(view_t, np.zeros((view_t.size, 2)), own_t, still, still) is None
    ne, vel = _track(own_t)
    # a view of some other path: no shift brings the track onto it
    far = ne[::5][: view_t.size] + 30.0
    assert clock_shift_s(view_t, far, own_t, ne, vel) is None
    # shared clocks: found, but below what is applied
    view = _track(view_t)[0]
    assert clock_shift_s(view_t, view, own_t, ne, vel) == pytest.approx(0.0, abs=0.005)
    assert clock_shifts_s({2: (view_t, view)}, {}, 1, {2: (own_t, ne, vel)}) == {}
    assert APPLY_MIN_S > 0.005


def _two_vehicle_flight(path: Path, views: str, lag_s: float = 3.0, delay_s: float = 0.2) -> Path:
    """Vehicle 2 flies 12 m behind vehicle 1, both east at 3 m/s; vehicle 2's clock runs
    ``lag_s`` behind. ``views``: "none", "one" (vehicle 1 logs where it saw vehicle 2) or
    "both" (vehicle 2 too); a report takes ``delay_s`` to arrive."""
    step = NFStep(np.zeros(2), 0.5, np.zeros(2), 2, 30.0, 1.0)
    target = (30.0, -20.0)

    def east(sysid: int, t: float) -> float:
        return (-60.0 if sysid == 1 else -72.0) + 3.0 * t

    with FlightLogWriter(path, dict(MISSION, n=2), START_NS) as log:
        for k in range(401):
            t = k / 10.0  # the true time, vehicle 1's clock
            log.target(t, *target, 50.0)
            log.vehicle_state(1, t, north_m=0.0, east_m=east(1, t), down_m=-20.0, ve_m_s=3.0)
            if t >= lag_s:
                log.vehicle_state(2, t - lag_s, north_m=0.0, east_m=east(2, t), down_m=-20.0,
                                  ve_m_s=3.0)  # fmt: skip
            if views != "none":
                log.guidance(1, t, own_ne_m=(0.0, east(1, t)), step=step,
                             neighbours_ne_m=[(0.0, east(2, t - delay_s))], neighbour_ids=[2],
                             target_ne_m=target)  # fmt: skip
            if views == "both" and t >= lag_s:
                log.guidance(2, t - lag_s, own_ne_m=(0.0, east(2, t)), step=step,
                             neighbours_ne_m=[(0.0, east(1, t - delay_s))], neighbour_ids=[1],
                             target_ne_m=target)  # fmt: skip
    return path


def test_a_merged_log_is_analysed_on_one_time_line(tmp_path: Path) -> None:
    both = analyze_log(read_log(_two_vehicle_flight(tmp_path / "a.mcap", "both")))
    # Both ways, the delay cancels: the offset itself.
    assert both.metrics["clock_shift_max_s"] == pytest.approx(3.0, abs=0.01)
    assert both.metrics["min_distance_m"] == pytest.approx(12.0, abs=0.1)
    assert both.metrics["collisions"] == 0
    # One way, the delay is counted in: 0.2 s at 3 m/s, 0.6 m.
    one = analyze_log(read_log(_two_vehicle_flight(tmp_path / "b.mcap", "one")))
    assert one.metrics["clock_shift_max_s"] == pytest.approx(3.2, abs=0.01)
    assert one.metrics["min_distance_m"] == pytest.approx(12.6, abs=0.1)
    # Without the views there is nothing to align by: the raw stamps put them 3 m apart.
    raw = analyze_log(read_log(_two_vehicle_flight(tmp_path / "c.mcap", "none")))
    assert raw.metrics["clock_shift_max_s"] == 0.0
    assert raw.metrics["min_distance_m"] == pytest.approx(3.0, abs=0.1)
    assert raw.metrics["collisions"] > 0
