"""Range and target-estimate topics: written by the real writer into a file, read back with
our reader and with mcap's own, and the estimation metrics of ``nf-log analyze`` checked
against values computed here by hand (2x2 information sums, the NEES quadratic form, a
closed-form constant-velocity bound)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from mcap.reader import make_reader

from bridge.flightlog import FlightLogError, FlightLogWriter
from bridge.flightlog.analysis import analyze_log
from bridge.flightlog.cli import main
from bridge.flightlog.plot import plot_analysis
from bridge.flightlog.reader import read_log

START_NS = 1_765_000_000_000_000_000
X0 = np.array([30.0, -20.0])  # the true target at t = 0
B1, SIGMA0, B2, ALT = 0.05, 0.5, 50.0, 20.0
ORIGIN = (47.397742, 8.545594, 488.0)
MISSION = {
    "n": 3,
    "radius_m": B2,
    "collision_radius_m": 5.0,
    "max_speed_m_s": 5.0,
    "b1": B1,
    "sigma0_m2": SIGMA0,
    "origin_lat_deg": ORIGIN[0],
    "origin_lon_deg": ORIGIN[1],
    "origin_alt_m": ORIGIN[2],
    "target_prior_sigma_m": 30.0,
}
SYSIDS = (1, 2, 3)
# each bridge's final estimate error (north, east) and final covariance [nn, ne, en, ee]
FINAL_OFFSET = {1: (0.6, -0.8), 2: (-0.3, 0.1), 3: (2.0, 1.5)}
FINAL_COV = {
    1: [[0.5, 0.1], [0.1, 0.3]],
    2: [[0.2, -0.05], [-0.05, 0.4]],
    3: [[1.0, 0.0], [0.0, 1.0]],
}


def _truth(t: float, vel: tuple[float, float]) -> np.ndarray:
    return X0 + np.asarray(vel) * t


def _vehicle(j: int, t: float, centre: np.ndarray) -> np.ndarray:
    """Vehicle j on the sweet spot about ``centre``, evenly spaced, orbiting 3 deg/s."""
    b = math.radians(120.0 * j + 3.0 * t)
    return centre + B2 * np.array([math.cos(b), math.sin(b)])


def _flight(
    path: Path,
    *,
    vel: tuple[float, float] = (0.0, 0.0),
    turn_rad_s: float = 0.0,
    mission: dict | None = None,
    duration_s: float = 10.0,
    about_estimate: bool = False,
    duplicate_ranges: bool = False,
) -> list[tuple[float, np.ndarray]]:
    """A 3-vehicle flight: truth at 10 Hz, states at 10 Hz, ranges at 2 Hz per vehicle
    (staggered), estimates at 1 Hz ending at FINAL_OFFSET/FINAL_COV. The vehicles orbit
    the truth, or the final estimate of vehicle 1 with ``about_estimate``. Returns the
    (t, vehicle NED) of every range written, for the hand computations."""
    rng = np.random.default_rng(7)
    ranges: list[tuple[float, np.ndarray]] = []
    offset1 = np.asarray(FINAL_OFFSET[1])
    with FlightLogWriter(path, MISSION if mission is None else mission, START_NS) as log:
        steps = round(duration_s * 10) + 1
        for k in range(steps):
            t = k / 10
            if turn_rad_s:
                heading = turn_rad_s * t
                speed = math.hypot(*vel)
                v = (speed * math.cos(heading), speed * math.sin(heading))
                x = X0 + np.asarray(v) * t  # not a true turn path; only the velocity matters
            else:
                v, x = vel, _truth(t, vel)
            log.target(t, x[0], x[1], B2, vn_m_s=v[0], ve_m_s=v[1])
            centre = x + offset1 if about_estimate else x
            for j, sysid in enumerate(SYSIDS):
                q = _vehicle(j, t, centre)
                log.vehicle_state(sysid, t, north_m=q[0], east_m=q[1], down_m=-ALT)
                if k % 5 == j:  # 2 Hz, staggered so epochs differ between vehicles
                    ned = np.array([q[0], q[1], -ALT])
                    s = math.sqrt(float(np.sum((q - x) ** 2)) + ALT**2)
                    var = B1 * (B2 - s) ** 2 + SIGMA0
                    z = s + math.sqrt(var) * float(rng.standard_normal())
                    fields = dict(range_m=z, variance_m2=var, north_m=q[0], east_m=q[1])
                    log.range(t, sysid, down_m=-ALT, **fields)
                    if duplicate_ranges:  # e.g. logged again by a peer that received it
                        log.range(t, sysid, down_m=-ALT, **fields)
                    ranges.append((t, ned))
                if k % 10 == 0:
                    shrink = 1.0 + (steps - 1 - k) / 10  # the estimates converge
                    est = x + shrink * np.asarray(FINAL_OFFSET[sysid])
                    cov = shrink * np.asarray(FINAL_COV[sysid])
                    log.target_estimate(
                        t, sysid, north_m=est[0], east_m=est[1], vn_m_s=v[0], ve_m_s=v[1],
                        cov_ne_m2=cov,
                    )  # fmt: skip
    return ranges


def _slant_fim(ned: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Eq. 7 written out: F = g g^T / sigma + gs gs^T / (2 sigma^2), g = grad_x s,
    gs = grad_x sigma(s) = 2 b1 (s - b2) g."""
    d = ned[:2] - x
    s = math.sqrt(float(d @ d) + ned[2] ** 2)
    g = -d / s
    sigma = B1 * (B2 - s) ** 2 + SIGMA0
    gs = 2.0 * B1 * (s - B2) * g
    return np.outer(g, g) / sigma + np.outer(gs, gs) / (2.0 * sigma**2)


def test_topics_and_fields_round_trip_through_both_readers(tmp_path: Path) -> None:
    path = tmp_path / "est.mcap"
    written = _flight(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        lib = [(ch.topic, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    assert types["/vehicle/2/range"] == "nf.Range"
    assert types["/vehicle/2/target_estimate"] == "nf.TargetEstimate"
    assert types["/vehicle/2/target_estimate/fix"] == "foxglove.LocationFix"
    assert types["/target/state"] == "nf.TargetState"

    log = read_log(path)
    ours = [(m.topic, m.data) for m in log.messages]
    assert sorted(lib, key=json.dumps) == sorted(ours, key=json.dumps)

    r = [m.data for m in log.topic("/vehicle/2/range")]
    assert len(r) == 20 == sum(1 for t, _ in written if round(t * 10) % 5 == 1)
    assert set(r[0]) == {"sysid", "t_s", "range_m", "variance_m2", "north_m", "east_m", "down_m"}
    assert r[0]["sysid"] == 2 and r[0]["down_m"] == -ALT
    assert r[0]["variance_m2"] > SIGMA0

    est = [m.data for m in log.topic("/vehicle/3/target_estimate")]
    assert len(est) == 11
    assert set(est[-1]) == {"sysid", "t_s", "north_m", "east_m", "vn_m_s", "ve_m_s", "cov_ne_m2"}
    assert est[-1]["cov_ne_m2"] == [1.0, 0.0, 0.0, 1.0]
    assert est[-1]["north_m"] == pytest.approx(X0[0] + 2.0)
    truth = log.topic("/target/state")[-1].data
    assert truth["vn_m_s"] == 0.0 and truth["ve_m_s"] == 0.0


def test_location_fix_carries_the_covariance_in_enu(tmp_path: Path) -> None:
    path = tmp_path / "est.mcap"
    _flight(path)
    log = read_log(path)
    est = log.topic("/vehicle/1/target_estimate")[-1].data
    fix = log.topic("/vehicle/1/target_estimate/fix")[-1].data
    (nn, ne), (en, ee) = FINAL_COV[1]
    assert est["cov_ne_m2"] == [nn, ne, en, ee]
    c = np.asarray(fix["position_covariance"]).reshape(3, 3)
    np.testing.assert_array_equal(c[:2, :2], [[ee, en], [ne, nn]])  # E first, then N
    np.testing.assert_array_equal(c[2], [0.0, 0.0, 0.0])
    assert fix["position_covariance_type"] == 3  # KNOWN
    assert fix["frame_id"] == "target_estimate_1"
    lat, lon, _ = pymap3d.ned2geodetic(est["north_m"], est["east_m"], 0.0, *ORIGIN)
    assert fix["latitude"] == pytest.approx(lat, abs=1e-9)
    assert fix["longitude"] == pytest.approx(lon, abs=1e-9)
    # the ellipse's long axis: along north for a covariance long in north
    long_axis = np.linalg.eigh(c[:2, :2])[1][:, -1]
    assert abs(long_axis[1]) > abs(long_axis[0])  # ENU: index 1 is north
    # without an origin in the mission (and no lat/lon given) there is no fix
    bare = {k: v for k, v in MISSION.items() if not k.startswith("origin")}
    _flight(tmp_path / "bare.mcap", mission=bare, duration_s=1.0)
    topics = read_log(tmp_path / "bare.mcap").channels
    assert "/vehicle/1/target_estimate" in topics
    assert "/vehicle/1/target_estimate/fix" not in topics


def test_fixed_target_metrics_match_hand_computation(tmp_path: Path) -> None:
    path = tmp_path / "est.mcap"
    ranges = _flight(path)
    a = analyze_log(read_log(path))
    m = a.metrics

    errs = [math.hypot(*FINAL_OFFSET[s]) for s in SYSIDS]
    assert m["target_error_m"] == pytest.approx(np.mean(errs), rel=1e-12)
    assert m["target_error_max_m"] == pytest.approx(max(errs), rel=1e-12)

    def nees(e: tuple[float, float], p: list[list[float]]) -> float:
        (a_, b), (c, d) = p
        det = a_ * d - b * c
        # e^T P^-1 e with P^-1 = [[d, -b], [-c, a]] / det; e = x - x_hat = -offset
        return (d * e[0] ** 2 - (b + c) * e[0] * e[1] + a_ * e[1] ** 2) / det

    assert m["nees"] == pytest.approx(
        np.mean([nees(FINAL_OFFSET[s], FINAL_COV[s]) for s in SYSIDS]), rel=1e-12
    )
    finals = [X0 + np.asarray(FINAL_OFFSET[s]) for s in SYSIDS]
    spread = max(float(np.linalg.norm(p - q)) for p in finals for q in finals)
    assert m["estimate_spread_m"] == pytest.approx(spread, rel=1e-12)

    info = np.eye(2) / MISSION["target_prior_sigma_m"] ** 2
    for _, ned in ranges:
        info += _slant_fim(ned, X0)
    bound = math.sqrt(float(np.trace(np.linalg.inv(info))))
    assert m["pcrlb_m"] == pytest.approx(bound, rel=1e-10)
    # the bound shrinks as ranges come in and ends where the hand sum does
    trk = a.tracking
    assert trk is not None
    assert trk.ranges.t_s.size == trk.pcrlb_m.size == len(ranges) == 61
    assert np.all(np.diff(trk.pcrlb_m) <= 1e-12)
    assert trk.pcrlb_m[-1] == pytest.approx(bound, rel=1e-10)
    # the vehicles orbit the truth: success is about it
    assert m["success"] is True
    assert m["radial_error"] == pytest.approx(0.0, abs=1e-9)


def test_success_is_judged_about_the_true_target(tmp_path: Path) -> None:
    # perfect about vehicle 1's final estimate, 1 m from the truth: up to 2 % radial error
    path = tmp_path / "est.mcap"
    _flight(path, about_estimate=True)
    m = analyze_log(read_log(path)).metrics
    offset = np.asarray(FINAL_OFFSET[1])
    r = [np.linalg.norm(_vehicle(j, 10.0, X0 + offset) - X0) for j in range(3)]
    assert m["radial_error"] == pytest.approx(max(abs(x - B2) for x in r) / B2, rel=1e-9)
    assert m["radial_error"] > 0.01
    assert m["t_conv_s"] is None
    assert m["success"] is False


def test_duplicate_ranges_count_once_and_no_prior_can_leave_no_bound(tmp_path: Path) -> None:
    once, twice = tmp_path / "once.mcap", tmp_path / "twice.mcap"
    _flight(once, duration_s=3.0)
    _flight(twice, duration_s=3.0, duplicate_ranges=True)
    assert len(read_log(twice).topic("/vehicle/1/range")) == 2 * len(
        read_log(once).topic("/vehicle/1/range")
    )
    m1, m2 = analyze_log(read_log(once)).metrics, analyze_log(read_log(twice)).metrics
    assert m2["pcrlb_m"] == m1["pcrlb_m"]

    # no prior: with a single range the information has rank 1, no bound
    bare = {k: v for k, v in MISSION.items() if k != "target_prior_sigma_m"}
    path = tmp_path / "bare.mcap"
    with FlightLogWriter(path, bare, START_NS) as log:
        for t in (0.0, 1.0):
            log.target(t, X0[0], X0[1], B2)
            log.vehicle_state(1, t, north_m=X0[0] + B2, east_m=X0[1], down_m=-ALT)
        log.range(
            0.5, 1, range_m=53.9, variance_m2=1.0, north_m=X0[0] + B2, east_m=X0[1], down_m=-ALT
        )
        log.target_estimate(
            1.0, 1, north_m=X0[0], east_m=X0[1], vn_m_s=0.0, ve_m_s=0.0, cov_ne_m2=np.eye(2)
        )
    m = analyze_log(read_log(path)).metrics
    assert m["pcrlb_m"] is None
    assert m["target_error_m"] == 0.0 and m["estimate_spread_m"] == 0.0


def test_moving_target_bound_matches_closed_form(tmp_path: Path) -> None:
    vel = (0.5, -0.3)
    sigma_v = 2.0
    mission = dict(MISSION, target_velocity_prior_sigma_m_s=sigma_v)
    path = tmp_path / "moving.mcap"
    ranges = _flight(path, vel=vel, mission=mission)
    a = analyze_log(read_log(path))
    m = a.metrics

    # Information about the state (p, v) at t_end: a range at t_i sees p + (t_i - t_end) v;
    # the prior at t = 0 holds p(0) = p + (0 - t_end) v and v.
    t_end = 10.0
    sigma_p = mission["target_prior_sigma_m"]
    phi0 = np.block([[np.eye(2), -t_end * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    info = phi0.T @ np.diag([sigma_p**-2] * 2 + [sigma_v**-2] * 2) @ phi0
    for t, ned in ranges:
        a_i = np.hstack([np.eye(2), (t - t_end) * np.eye(2)])
        info += a_i.T @ _slant_fim(ned, _truth(t, vel)) @ a_i
    cov = np.linalg.inv(info)
    assert m["pcrlb_m"] == pytest.approx(math.sqrt(cov[0, 0] + cov[1, 1]), rel=1e-8)

    # the criteria follow the moving truth: the vehicles orbit it, so at every sample
    assert a.truth_ne_m is not None
    np.testing.assert_allclose(a.truth_ne_m[-1], _truth(t_end, vel))
    assert float(np.max(a.series["radial_error"])) < 1e-9
    assert m["t_conv_s"] == pytest.approx(0.0)
    assert m["success"] is True
    errs = [math.hypot(*FINAL_OFFSET[s]) for s in SYSIDS]
    assert m["target_error_m"] == pytest.approx(np.mean(errs), rel=1e-9)

    # without the velocity prior, or for a turning truth: no bound, the rest still there
    no_v = tmp_path / "no_v.mcap"
    _flight(no_v, vel=vel, duration_s=2.0)
    turn = tmp_path / "turn.mcap"
    _flight(turn, vel=vel, turn_rad_s=0.05, mission=mission, duration_s=2.0)
    for p in (no_v, turn):
        mm = analyze_log(read_log(p)).metrics
        assert mm["pcrlb_m"] is None
        assert mm["target_error_m"] is not None


def test_logs_without_estimates_keep_their_metrics(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    with FlightLogWriter(path, MISSION, START_NS) as log:
        for k in range(11):
            t = k / 10
            log.target(t, X0[0], X0[1], B2)
            for j, sysid in enumerate(SYSIDS):
                q = _vehicle(j, 0.0, X0)
                log.vehicle_state(sysid, t, north_m=q[0], east_m=q[1], down_m=-ALT)
    a = analyze_log(read_log(path))
    assert a.tracking is None and a.truth_ne_m is None
    assert not {"target_error_m", "nees", "pcrlb_m", "estimate_spread_m"} & set(a.metrics)


def test_cli_and_plot_with_estimates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "est.mcap"
    _flight(path, duration_s=4.0)
    png = tmp_path / "fig.png"
    assert main(["analyze", str(path), "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("target_error_m", "target_error_max_m", "nees", "estimate_spread_m", "pcrlb_m"):
        assert isinstance(out[key], float), key
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    a = analyze_log(read_log(path))
    plain = plot_analysis(a, tmp_path / "again.png")
    assert plain.stat().st_size > 20_000


def test_writer_refuses_swapped_time_and_sysid_and_bad_covariance(tmp_path: Path) -> None:
    with FlightLogWriter(tmp_path / "x.mcap", MISSION, START_NS) as log:
        with pytest.raises(FlightLogError, match="sysid"):
            log.range(2, 0.5, range_m=1, variance_m2=1, north_m=0, east_m=0, down_m=0)
        with pytest.raises(FlightLogError, match="cov_ne_m2"):
            log.target_estimate(
                0.5, 2, north_m=0, east_m=0, vn_m_s=0, ve_m_s=0, cov_ne_m2=[1.0, 0.0, 1.0]
            )
        log.target_estimate(
            0.5, 2, north_m=0, east_m=0, vn_m_s=0, ve_m_s=0, cov_ne_m2=[1.0, 0.0, 0.0, 2.0]
        )
    (est,) = read_log(tmp_path / "x.mcap").topic("/vehicle/2/target_estimate")
    assert est.data["cov_ne_m2"] == [1.0, 0.0, 0.0, 2.0]
