"""Whole processes: mock autopilots and nf-bridge daemons over real UDP, judged from the
GLOBAL_POSITION_INT the mock streams to its GCS port. Simulation at --speed 10 (the team of
five at 4)."""

from __future__ import annotations

import contextlib
import itertools
import re
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from bridge_fleet import BIN, Fleet, LinkProxy, PtyBridge, free_udp_port, wait_for

from bridge.flightlog.reader import read_log
from bridge.mavlink.codec import MavlinkCodec

pytestmark = pytest.mark.slow

MAV_CMD_DO_SET_MODE = 176


@pytest.fixture
def fleet_factory(tmp_path: Path) -> Iterator[list[Fleet]]:
    fleets: list[Fleet] = []
    yield fleets
    for f in fleets:
        f.close()


def make(
    fleets: list[Fleet], tmp: Path, n: int, personality: str = "px4", speed: float = 10.0
) -> Fleet:
    f = Fleet(n, personality, speed=speed, tmp=tmp)
    fleets.append(f)
    return f


def in_control(f: Fleet, sysid: int, personality: str) -> bool:
    mode = f.gcs.mode(sysid, personality) if f.gcs else None
    latest = f.gcs.latest([sysid]) if f.gcs else None
    ours = "OFFBOARD" if personality == "px4" else "GUIDED"
    return mode == ours and latest is not None and latest[sysid].rel_alt_m > 8.0


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_team_of_five_converges(
    fleet_factory: list[Fleet], tmp_path: Path, personality: str
) -> None:
    # At 4x, not 10x: one mock for five vehicles at 10x, five bridges and a real-firmware
    # flight on the other xdist worker starved the mock of its 0.1 s of wall time per
    # simulated second often enough (2 whole-suite runs of 4, with a batch sweep at
    # nice 19 beside them) that every own position went stale and no team converged.
    f = make(fleet_factory, tmp_path, 5, personality, speed=4.0)
    f.start()
    ids = [1, 2, 3, 4, 5]
    m = wait_for(lambda: f.converged(ids), 90, "convergence", poll_s=0.2)
    assert m["eta_d"] >= 0.999 and m["radial_error"] <= 0.01 and m["spacing_error_deg"] <= 1.0
    closest = f.min_distance_over_run_m(ids)
    assert closest > f.mission.collision_radius_m, (closest, f.tmp)  # type: ignore[union-attr]
    # The speed limit holds on the vehicles (cm/s rounding of GLOBAL_POSITION_INT).
    assert f.max_speed_over_run_m_s(ids) <= f.mission.max_speed_m_s + 0.05  # type: ignore[union-attr]
    # Each bridge flies its end action and exits 0 (how soon is a stopwatch matter for
    # test_signal_runs_end_action_and_exits_0_within_2_s: here, at 4x, confirming the hold
    # waits for a HEARTBEAT every 0.25 s of wall time, and a loaded run took 2.5 s).
    for i in range(5):
        assert f.stop(f"bridge{i}", signal.SIGINT) == 0, f.log(f"bridge{i}")[-2000:]
    hold = "AUTO.LOITER" if personality == "px4" else "LOITER"
    wait_for(lambda: all(f.gcs.mode(s, personality) == hold for s in ids), 5, "hold mode")  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("personality", "sig", "action", "mode"),
    [("px4", signal.SIGINT, "hold", "AUTO.LOITER"), ("ardupilot", signal.SIGTERM, "land", "LAND")],
)
def test_signal_runs_end_action_and_exits_0_within_2_s(
    fleet_factory: list[Fleet], tmp_path: Path, personality: str, sig: int, action: str, mode: str
) -> None:
    f = make(fleet_factory, tmp_path, 1, personality)
    f.start_mock()
    mcap = tmp_path / "v0.mcap"
    f.start_bridge(0, "--end-action", action, "--log", str(mcap))
    wait_for(lambda: in_control(f, 1, personality), 40, "control")
    time.sleep(0.3)  # a few guidance steps into the log
    t0 = time.monotonic()
    code = f.stop("bridge0", sig)
    elapsed = time.monotonic() - t0
    assert code == 0 and elapsed < 2.0, (code, elapsed)
    wait_for(lambda: f.gcs.mode(1, personality) == mode, 3, f"mode {mode}")  # type: ignore[union-attr]
    assert f"end action {action}" in f.log("bridge0")
    # What did not go as sent, counted in one line (a stall of a loaded machine may add
    # to the stalls; loopback refuses no datagram, and the buffer holds a second of them).
    end = re.search(r"end: (\d+) setpoints sent, (\d+) not sent .*; (\d+) stalls; "
                    r"autopilot link: (\d+) writes refused .*, (\d+) datagrams dropped .*; "
                    r"peer link: (\d+) reports not sent",
                    f.log("bridge0"))  # fmt: skip
    assert end is not None, f.log("bridge0")[-2000:]
    assert int(end[1]) > 10 and int(end[4]) == 0 and int(end[5]) == 0 and int(end[6]) == 0
    # The flight log was finalized on the signal and holds what a rerun needs.
    flog = read_log(mcap)
    assert not flog.truncated
    counts = flog.counts()
    for topic in ("/vehicle/1/state", "/vehicle/1/setpoint", "/vehicle/1/guidance",
                  "/vehicle/1/mavlink", "/target/state", "/events"):  # fmt: skip
        assert counts.get(topic, 0) > 0, (topic, counts)
    step = flog.topic("/vehicle/1/guidance")[-1].data
    assert len(step["own_ne_m"]) == 2 and step["neighbours_ne_m"] == [] and step["n_team"] == 1
    texts = [m.data["message"] for m in flog.topic("/events")]
    assert any("end action" in t for t in texts) and flog.mission["radius_m"] == 30.0


def test_guidance_setpoints_change_no_faster_than_the_acceleration_limit(
    fleet_factory: list[Fleet], tmp_path: Path
) -> None:
    # The shaped law's acceleration limit, seen in what the daemon really sent: the
    # logged setpoints carry the simulated time they were sent at. One vehicle, so no
    # closing-speed limit cuts in; it flies from its home towards the circle.
    f = make(fleet_factory, tmp_path, 1, "px4")
    f.start_mock()
    mcap = tmp_path / "v0.mcap"
    f.start_bridge(0, "--log", str(mcap))
    wait_for(lambda: in_control(f, 1, "px4"), 40, "control")
    time.sleep(1.0)  # 10 s simulated of guidance
    assert f.stop("bridge0", signal.SIGINT) == 0
    sent = [m.data for m in read_log(mcap).topic("/vehicle/1/setpoint")]
    flown = [(d["t_s"], d["vn_m_s"], d["ve_m_s"]) for d in sent]
    # From the first horizontal command on (before it: take-off, vertical only).
    first = next(i for i, (_, vn, ve) in enumerate(flown) if vn != 0.0 or ve != 0.0)
    # Between guidance steps the last command is re-sent unchanged; each new value is a
    # guidance step, stamped with the daemon's own clock, as its dt was.
    steps = [flown[first]]
    for row in flown[first + 1 :]:
        if row[1:] != steps[-1][1:]:
            steps.append(row)
    guided = np.array(steps)
    assert guided.shape[0] > 20
    # Over every second or so of flight the command changed by at most 1.5 m/s per
    # second. A guidance setpoint is stamped with the instant it was shaped at, the one
    # the shaper's dt counts from (stamped when sent, the clock estimate read ms later ran
    # up to 0.08 m/s of slew past a 0.05 allowance in one loaded CI run); the allowance
    # is for the log's rounding only.
    t = guided[:, 0]
    later = np.searchsorted(t, t + 1.0)
    has = later < t.size
    span = t[later[has]] - t[has]
    dv = np.linalg.norm(guided[later[has], 1:] - guided[has, 1:], axis=1)
    assert np.all(dv <= 1.5 * span + 1e-3), float(np.max(dv - 1.5 * span))
    assert float(np.max(np.linalg.norm(guided[:, 1:], axis=1))) > 3.0  # it did speed up


def test_no_autopilot_fails_with_clear_message(tmp_path: Path) -> None:
    port = free_udp_port()
    argv = [str(BIN / "nf-bridge"), "--connect", f"udpin:127.0.0.1:{port}",
            "--target", "47.39,8.54", "--heartbeat-wait", "1"]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1
    assert "no autopilot HEARTBEAT within 1 s" in proc.stderr
    assert time.monotonic() - t0 < 10


def test_outside_geofence_does_not_take_off(fleet_factory: list[Fleet], tmp_path: Path) -> None:
    f = make(fleet_factory, tmp_path, 1, "px4")
    f.start_mock()
    f.start_bridge(0, "--geofence", "35")  # home is 45 m from the target
    assert f.procs["bridge0"].wait(20) == 1
    assert "outside the 35 m geofence" in f.log("bridge0")
    assert f.gcs is not None and f.gcs.mode(1, "px4") != "OFFBOARD"


def test_geofence_breach_in_flight_runs_end_action_and_exits_3(
    fleet_factory: list[Fleet], tmp_path: Path
) -> None:
    f = make(fleet_factory, tmp_path, 1, "px4")
    f.mock_args += ["--wind", "0,9"]  # 9 m/s eastwards: more than the 5 m/s speed limit
    f.start_mock()
    f.start_bridge(0, "--geofence", "60")  # home is 45 m from the target
    assert f.procs["bridge0"].wait(30) == 3, f.log("bridge0")[-2000:]
    log = f.log("bridge0")
    assert "geofence" in log and "end action hold" in log
    assert f.gcs is not None
    wait_for(lambda: f.gcs.mode(1, "px4") == "AUTO.LOITER", 5, "hold after the breach")


def test_broadcast_peers_team_of_three(fleet_factory: list[Fleet], tmp_path: Path) -> None:
    f = make(fleet_factory, tmp_path, 3, "px4")
    f.broadcast_port = free_udp_port()
    f.start()
    wait_for(lambda: f.converged([1, 2, 3]), 60, "team of 3 over broadcast", poll_s=0.2)
    assert "team of 3" in f.log("bridge0")


def proxied(
    fleets: list[Fleet], tmp: Path, personality: str, *extra: str, mock_args: tuple[str, ...] = ()
) -> tuple[Fleet, LinkProxy]:
    f = make(fleets, tmp, 1, personality)
    f.mock_args += list(mock_args)
    bridge_port = free_udp_port()
    proxy = LinkProxy(f.base_port, bridge_port, f.base_port + 40)
    f.start_mock()
    f.start_bridge(0, *extra, connect_port=bridge_port)
    return f, proxy


def test_pilot_takeover_stops_commanding_and_never_switches_back(
    fleet_factory: list[Fleet], tmp_path: Path
) -> None:
    f, proxy = proxied(fleet_factory, tmp_path, "px4")
    try:
        wait_for(lambda: in_control(f, 1, "px4"), 40, "control")
        assert f.gcs is not None
        f.gcs.send_command(f.base_port + 40, 1, MAV_CMD_DO_SET_MODE, 1, 3, 0)  # POSCTL
        wait_for(lambda: f.gcs.mode(1, "px4") == "POSCTL", 5, "POSCTL")
        wait_for(lambda: "taken_over" in f.log("bridge0"), 5, "takeover event")
        t_after = time.monotonic() + 0.3
        time.sleep(1.5)  # 15 s simulated: long enough to see a switch back if there were one
        assert proxy.setpoints_between(t_after, time.monotonic()) == []
        assert f.gcs.mode(1, "px4") == "POSCTL"
        assert f.alive("bridge0")
        assert f.stop("bridge0", signal.SIGINT) == 0
        assert f.gcs.mode(1, "px4") == "POSCTL"  # the end action does not override the pilot
    finally:
        proxy.close()


@pytest.mark.parametrize("resume", [True, False])
def test_link_loss_and_return(fleet_factory: list[Fleet], tmp_path: Path, resume: bool) -> None:
    extra = ("--resume",) if resume else ()
    # COM_OBL_RC_ACT 5 (hold): the failsafe the bridge may resume from. (PX4's default, 0,
    # descends to a landing without RC: resuming over POSCTL would override a pilot.)
    f, proxy = proxied(fleet_factory, tmp_path, "px4", *extra, mock_args=("--failsafe", "hold"))
    try:
        assert f.gcs is not None
        wait_for(lambda: in_control(f, 1, "px4"), 40, "control")
        proxy.drop_all = True
        # The autopilot's own failsafe acts: offboard lost -> hold.
        wait_for(lambda: f.gcs.mode(1, "px4") == "AUTO.LOITER", 5, "PX4 offboard-loss failsafe")
        wait_for(lambda: "link_lost" in f.log("bridge0"), 5, "link-loss event")
        proxy.drop_all = False
        if resume:
            wait_for(lambda: f.gcs.mode(1, "px4") == "OFFBOARD", 10, "resumed OFFBOARD")
        else:
            wait_for(lambda: "not resuming" in f.log("bridge0"), 5, "idle event")
            time.sleep(1.0)
            assert f.gcs.mode(1, "px4") == "AUTO.LOITER"
        assert f.stop("bridge0", signal.SIGINT) == 0
    finally:
        proxy.close()


def moving(setpoints: list[tuple[float, float, float]]) -> bool:
    return any(abs(s[1]) + abs(s[2]) > 0.1 for s in setpoints)


def test_stale_own_position_commands_zero_velocity(
    fleet_factory: list[Fleet], tmp_path: Path
) -> None:
    f, proxy = proxied(fleet_factory, tmp_path, "px4")
    try:
        assert f.gcs is not None
        wait_for(lambda: in_control(f, 1, "px4"), 40, "control")
        wait_for(lambda: moving(proxy.setpoints[-3:]), 5, "moving")
        proxy.drop_to_bridge = {33}  # GLOBAL_POSITION_INT
        wait_for(lambda: "stale_position" in f.log("bridge0"), 5, "stale event")
        t0 = time.monotonic()
        time.sleep(0.8)
        t1 = time.monotonic()
        proxy.drop_to_bridge = set()
        t0 += 0.05  # a non-zero setpoint sent before the event may be read just after it
        window = proxy.setpoints_between(t0, t1)
        # Setpoints keep flowing for the offboard watchdog, all through the stale spell:
        # some in every quarter of it. Their rate is benchmarks/bench_offboard_rate.py's
        # business. Here the bridge re-sends at 4 Hz simulated (its default beside 5 Hz
        # positions), 40 Hz of wall time, and on a loaded host its wake-ups run late, each
        # re-send counted from the last one; a rate asserted here once failed at 5.6 Hz
        # simulated (of 12 asked), which is no stop.
        quarter = (t1 - t0) / 4
        per_quarter = [
            sum(1 for s in window if t0 + k * quarter <= s[0] < t0 + (k + 1) * quarter)
            for k in range(4)
        ]
        assert min(per_quarter) >= 1, per_quarter
        assert all(s[1] == 0 and s[2] == 0 for s in window), window[:5]
        assert f.gcs.mode(1, "px4") == "OFFBOARD"
        wait_for(
            lambda: moving(proxy.setpoints_between(t1 + 0.2, time.monotonic())),
            5,
            "guidance resumes",
        )
    finally:
        proxy.close()


def test_one_setpoint_per_position_while_positions_flow(
    fleet_factory: list[Fleet], tmp_path: Path
) -> None:
    """Each position sends one setpoint; the tick rides on it and re-sends nothing in
    between (a re-send only fills a gap of 1/resend_hz, here 0.25 s simulated against
    positions every 0.2 s). The old tick re-sent at 12 Hz: 2.4 setpoints a position."""
    f, proxy = proxied(fleet_factory, tmp_path, "px4")
    try:
        wait_for(lambda: in_control(f, 1, "px4"), 40, "control")
        wait_for(lambda: moving(proxy.setpoints[-3:]), 5, "moving")
        t0 = time.monotonic()
        time.sleep(1.5)  # 15 s simulated, 75 positions
        t1 = time.monotonic()
        positions = proxy.positions_between(t0, t1)
        sent = [s[0] for s in proxy.setpoints_between(t0, t1)]
        assert len(positions) >= 30, len(positions)
        # A position the host delays past the gap gets one re-send: a few, not one a period.
        assert len(sent) <= 1.3 * len(positions) + 2, (len(sent), len(positions))
        assert len(sent) >= 0.8 * len(positions) - 2, (len(sent), len(positions))
        period_wall_s = (positions[-1] - positions[0]) / (len(positions) - 1)
        gaps = sorted(b - a for a, b in itertools.pairwise(sent))
        assert gaps[len(gaps) // 2] >= 0.7 * period_wall_s, (gaps[len(gaps) // 2], period_wall_s)
    finally:
        proxy.close()


def test_peers_appear_and_vanish_team_respaces(fleet_factory: list[Fleet], tmp_path: Path) -> None:
    f = make(fleet_factory, tmp_path, 4, "px4")
    f.start_mock()
    for i in range(3):
        f.start_bridge(i)
    three = [1, 2, 3]
    wait_for(lambda: f.converged(three), 60, "team of 3", poll_s=0.2)
    f.start_bridge(3)  # a peer appears
    four = [1, 2, 3, 4]
    wait_for(lambda: f.converged(four), 60, "team of 4", poll_s=0.2)
    assert "team of 4" in f.log("bridge0")
    assert f.stop("bridge3", signal.SIGTERM) == 0  # a peer vanishes (its vehicle holds)
    # The remaining three notice after the peer timeout and re-space to N - 1.
    wait_for(lambda: "peer 4 left: team of 3" in f.log("bridge0"), 10, "peer timeout")
    assert "still avoided along the path it may have flown" in f.log("bridge0")
    wait_for(lambda: f.converged(three), 60, "team of 3 again", poll_s=0.2)
    # Vehicle 4 still holds where it was; nobody came near it (or anyone else).
    assert f.min_distance_over_run_m(four) > f.mission.collision_radius_m  # type: ignore[union-attr]


def test_serial_link_flies(fleet_factory: list[Fleet], tmp_path: Path) -> None:
    """--connect /dev/pts/N: the same start-up and control over a byte stream."""
    f = make(fleet_factory, tmp_path, 1, "px4")
    pty = PtyBridge(f.base_port, f.base_port + 40)
    try:
        f.start_mock()
        argv = f.bridge_argv(0)
        argv[argv.index("--connect") + 1] = f"{pty.device},115200"
        f.procs["bridge0"] = subprocess.Popen(
            argv, stdout=f._out("bridge0"), stderr=subprocess.STDOUT
        )
        wait_for(lambda: in_control(f, 1, "px4"), 40, "control over serial")
        assert f.stop("bridge0", signal.SIGINT) == 0
        wait_for(lambda: f.gcs.mode(1, "px4") == "AUTO.LOITER", 5, "hold")  # type: ignore[union-attr]
    finally:
        f.close()
        pty.close()


class PeerReports:
    """The own-position reports a bridge sends to one extra ``--peer``: a socket of the
    test's own, read for ``seconds`` of wall time; their fixes' time_boot_ms."""

    def __init__(self) -> None:
        self.port = free_udp_port()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.port))
        self.sock.settimeout(0.2)
        self.codec = MavlinkCodec(255, 0)
        self.stamps: list[int] = []

    def read_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                data = self.sock.recv(2048)
                self.stamps += [
                    int(m.time_boot_ms)
                    for m in self.codec.parse_buffer(data)
                    if m.get_type() == "GLOBAL_POSITION_INT"
                ]


@pytest.mark.parametrize(("peer_rate", "gap_ms"), [(None, 200), ("2.5", 400)])
def test_peer_reports_carry_each_fix_once_at_most_the_peer_rate(
    fleet_factory: list[Fleet], tmp_path: Path, peer_rate: str | None, gap_ms: int
) -> None:
    """A report goes out with the fix it carries: never the same fix twice (the peer rate,
    10 by default, is above the fleet's 5 Hz of fixes), and at --peer-rate 2.5 every
    other fix. Read from the reports' time_boot_ms on a socket of the test's own."""
    f = make(fleet_factory, tmp_path, 1, "px4", speed=2.0)
    reports = PeerReports()
    extra = ["--peer", f"127.0.0.1:{reports.port}"]
    try:
        f.start_mock()
        f.start_bridge(0, *extra, *(["--peer-rate", peer_rate] if peer_rate else []))
        wait_for(lambda: in_control(f, 1, "px4"), 60, "control")
        reports.read_for(6.0)  # 12 s simulated
    finally:
        reports.sock.close()
    stamps = reports.stamps
    gaps = np.diff(stamps)
    assert len(stamps) >= 20, (stamps, f.log("bridge0")[-1500:])
    # A fix twice would be a gap of 0; faster than the rate, a gap below the period.
    assert gaps.min() >= gap_ms - 110, gaps
    assert np.median(gaps) == pytest.approx(gap_ms, abs=5), gaps


def test_after_a_stall_only_the_newest_fix_goes_to_the_peers(
    fleet_factory: list[Fleet], tmp_path: Path
) -> None:
    """SIGSTOP for 1 s wall (2 s simulated, 10 fixes queue up), then SIGCONT: the backlog
    is read at once and the peers get its newest fix, not each old one in turn."""
    f = make(fleet_factory, tmp_path, 1, "px4", speed=2.0)
    reports = PeerReports()
    try:
        f.start_mock()
        f.start_bridge(0, "--peer", f"127.0.0.1:{reports.port}")
        wait_for(lambda: in_control(f, 1, "px4"), 60, "control")
        reports.read_for(1.0)
        f.procs["bridge0"].send_signal(signal.SIGSTOP)
        try:
            reports.read_for(1.0)
        finally:
            f.procs["bridge0"].send_signal(signal.SIGCONT)
        reports.read_for(2.0)
    finally:
        reports.sock.close()
    gaps = np.diff(reports.stamps)
    across = int(np.argmax(gaps))  # the last report before the stop to the first after
    assert gaps[across] >= 1600, gaps  # each queued fix in turn: gaps of 200
    assert np.median(gaps[across + 1 :]) == pytest.approx(200, abs=5), gaps
