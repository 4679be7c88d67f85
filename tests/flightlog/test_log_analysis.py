"""Analysis on synthetic logs with known geometry (in-memory files)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from flightlog_helpers import (
    MISSION,
    START_NS,
    TARGET_NE,
    circle_positions,
    eta_d_equal_alpha,
    static_flight_bytes,
)

from bridge.flightlog.analysis import analyze_log, common_time_base, vehicle_tracks
from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.plot import plot_analysis
from bridge.flightlog.reader import read_log


def test_evenly_spaced_on_circle_is_optimal() -> None:
    q = circle_positions([0, 72, 144, 216, 288], [50.0] * 5)
    a = analyze_log(read_log(static_flight_bytes(q)))
    m = a.metrics
    assert a.sysids == [1, 2, 3, 4, 5]
    assert a.q_ne_m.shape == (101, 5, 2)
    np.testing.assert_allclose(a.target_ne_m, TARGET_NE)
    assert m["eta_d"] == pytest.approx(1.0, abs=1e-12)
    assert m["spacing_error_deg"] == pytest.approx(0.0, abs=1e-9)
    assert m["radial_error"] == pytest.approx(0.0, abs=1e-12)
    assert m["min_distance_m"] == pytest.approx(2 * 50 * math.sin(math.radians(36)), rel=1e-9)
    assert m["collisions"] == 0
    assert m["t_conv_s"] == pytest.approx(0.0)
    assert m["success"] is True


def test_bad_geometry_gives_expected_values() -> None:
    bearings = [0.0, 10.0, 20.0]
    q = circle_positions(bearings, [50.0, 50.0, 60.0])
    a = analyze_log(read_log(static_flight_bytes(q)))
    m = a.metrics
    # radial error: max |r - b2| / b2 = 10 / 50
    assert m["radial_error"] == pytest.approx(0.2, rel=1e-9)
    # gaps 10, 10, 340 deg against 120 deg
    assert m["spacing_error_deg"] == pytest.approx(220.0, abs=1e-6)
    # the closest pair: the two on the circle 10 deg apart
    assert m["min_distance_m"] == pytest.approx(2 * 50 * math.sin(math.radians(5)), rel=1e-9)
    assert m["eta_d"] < 0.2
    assert m["success"] is False
    assert m["t_conv_s"] is None
    # all on the circle: eta_D has the closed form of equal alphas
    q_on = circle_positions(bearings, [50.0] * 3)
    m_on = analyze_log(read_log(static_flight_bytes(q_on))).metrics
    assert m_on["eta_d"] == pytest.approx(eta_d_equal_alpha(bearings), rel=1e-9)


def test_collision_is_counted() -> None:
    q = circle_positions([0.0, 3.0, 180.0], [50.0] * 3)  # 2.6 m apart < 5 m
    m = analyze_log(read_log(static_flight_bytes(q, duration_s=2.0))).metrics
    assert m["collisions"] == 21
    assert m["min_distance_m"] < 5.0


def test_resampling_onto_common_base_without_extrapolation() -> None:
    q = circle_positions([0, 120, 240], [50.0] * 3)
    data = static_flight_bytes(q, duration_s=4.0, time_offset_s=[0.0, 0.05, 0.5])
    log = read_log(data)
    tracks = vehicle_tracks(log.messages, log.start_unix_ns)
    t = common_time_base(tracks, dt_s=0.1)
    assert t[0] == pytest.approx(0.5)  # latest first sample
    assert t[-1] == pytest.approx(4.0)  # earliest last sample
    a = analyze_log(log, dt_s=0.1)
    assert a.t_s.size == 36
    np.testing.assert_allclose(a.q_ne_m[-1], q, atol=1e-9)


def test_missing_mission_keys_are_named() -> None:
    mission = {k: v for k, v in MISSION.items() if k != "collision_radius_m"}
    data = static_flight_bytes(circle_positions([0, 180], [50.0, 50.0]), mission=mission)
    log = read_log(data)
    with pytest.raises(LogFormatError, match="collision_radius_m"):
        analyze_log(log)
    m = analyze_log(log, overrides={"collision_radius_m": 5.0}).metrics
    assert m["spacing_error_deg"] == pytest.approx(90.0, abs=1e-6)  # N = 2 wants 90 deg


def test_plot_writes_png(tmp_path) -> None:
    q = circle_positions([0, 90, 180, 270], [50.0] * 4)
    a = analyze_log(read_log(static_flight_bytes(q, duration_s=3.0)))
    out = plot_analysis(a, tmp_path / "fig.png", title="test")
    head = out.read_bytes()[:8]
    assert head == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 20_000


def test_start_time_from_metadata() -> None:
    log = read_log(static_flight_bytes(circle_positions([0], [50.0]), duration_s=1.0))
    assert log.start_unix_ns == START_NS
    assert not log.truncated
