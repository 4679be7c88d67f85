"""Whole-process tests of ``mock-autopilot`` with pymavlink clients on real UDP sockets."""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import time
from typing import Any

import numpy as np
import pymap3d
import pytest
from mock_helpers import MOCK, Client, free_base_port

from bridge.mavlink.autopilots import AUTOPILOTS
from bridge.mavlink.signing import LinkSigning, signing_timestamp_10us

PX4 = AUTOPILOTS["px4"]
APM = AUTOPILOTS["ardupilot"]
ACCEPTED, FAILED = 0, 4


def hb_mode(msg: Any, ap: Any = PX4) -> str | None:
    return ap.heartbeat_mode(msg)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_within_one_second_and_releases_ports(
    mock_process: Any, client_factory: Any, sig: int
) -> None:
    base = free_base_port(2)
    mock = mock_process("--vehicles", "2", "--base-port", str(base), "--gcs-port", "0")
    for i in range(2):
        client_factory(base + i).wait_for("HEARTBEAT", timeout_s=10)
    t0 = time.monotonic()
    mock.proc.send_signal(sig)
    rc = mock.proc.wait(timeout=5)
    elapsed = time.monotonic() - t0
    assert rc == 0 and elapsed < 1.0, (rc, elapsed)
    for port in (base + 40, base + 41):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("0.0.0.0", port))  # released
        s.close()


def test_port_in_use_gives_one_line_error(mock_process: Any) -> None:
    base = free_base_port(1)
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("0.0.0.0", base + 40))
    try:
        mock = mock_process("--base-port", str(base), "--gcs-port", "0")
        rc = mock.proc.wait(timeout=20)
        err = mock.proc.stderr.read().decode().strip()
    finally:
        blocker.close()
    assert rc != 0
    assert len(err.splitlines()) == 1 and str(base + 40) in err and "in use" in err


def test_help_explains_every_flag() -> None:
    out = subprocess.run([*MOCK, "--help"], capture_output=True, text=True, timeout=30).stdout
    for flag in [
        "--vehicles", "--personality", "--base-port", "--gcs-port", "--speed", "--home",
        "--spacing-m", "--layout", "--seed", "--sysid-base", "--tau-s", "--wind",
        "--pos-noise-m", "--ekf-init-s", "--failsafe", "--telemetry-hz", "--param",
        "--target", "--target-velocity", "--target-turn-rate", "--range-rate",
        "--range-model", "--range-seed", "DISTANCE_SENSOR",
    ]:  # fmt: skip
        assert flag in out
    bad = subprocess.run([*MOCK, "--speed", "0"], capture_output=True, text=True, timeout=30)
    assert bad.returncode != 0 and "speed" in bad.stderr and len(bad.stderr.splitlines()) == 1


def test_acks_are_fast_and_garbage_does_not_disturb(mock_process: Any, client_factory: Any) -> None:
    base = free_base_port(1)
    mock_process("--base-port", str(base), "--gcs-port", "0", "--ekf-init-s", "0")
    c = client_factory(base)
    hb = c.wait_for("HEARTBEAT", timeout_s=10)
    mode0 = hb_mode(hb)
    # Garbage, bad CRC, MAVLink 1, other system, from the client and from a stranger.
    arm = c.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    good = c.codec.encode(arm)
    junk = [
        b"\x00" * 100,
        b"\xfd" * 280,
        good[:-1] + bytes([good[-1] ^ 0x55]),
        arm.pack(c.mav, force_mavlink1=True),
        c.codec.encode(c.mav.command_long_encode(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
        bytes(range(256)) * 5,
    ]
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(50):  # a small flood
            for data in junk:
                c.send_raw(data)
                stranger.sendto(data, c.peer)
    finally:
        stranger.close()
    acks = [m for m in c.poll(0.5) if m.get_type() == "COMMAND_ACK"]
    assert acks == []
    hb = c.wait_for("HEARTBEAT", timeout_s=3)
    assert hb_mode(hb) == mode0 and not hb.base_mode & 128
    # Every command is answered within 0.5 s.
    for command, params in [(512, (148,)), (511, (32, 20000)), (520, (1,)), (12345, ())]:
        t0 = time.monotonic()
        ack = c.command(command, *params, timeout_s=0.5)
        assert time.monotonic() - t0 < 0.5
        assert ack.target_system == 255
    c.send(c.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert c.wait_for("PARAM_VALUE", timeout_s=0.5).param_value == pytest.approx(2.5)
    c.send(c.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 7.5, 9))
    echo = c.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", timeout_s=0.5)
    assert echo.param_value == pytest.approx(7.5)
    # SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED at 10 Hz of simulated time.
    assert c.command(511, 32, 100_000).result == ACCEPTED
    c.poll(0.2)
    stamps = [m.time_boot_ms for m in c.poll(2.0) if m.get_type() == "LOCAL_POSITION_NED"]
    # The schedule runs on simulated time, so the typical gap between stamps is the
    # interval asked for. A late wall-clock tick (a loaded machine) re-phases the stream
    # and drops a message rather than bursting, so judge by the median gap, not the count.
    gaps_ms = np.diff(stamps)
    assert len(gaps_ms) >= 10
    assert float(np.median(gaps_ms)) == pytest.approx(100.0, abs=5.0)
    assert len(stamps) <= 22  # 2 s at 10 Hz: no burst of catch-up messages


def _stretches_at(local: list[Any], vx_m_s: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(time s, north m) of each run of consecutive LOCAL_POSITION_NED samples flown at
    ``vx_m_s``, in order. The client streams setpoints at 100 Hz of wall time at 10x:
    starved for 0.1 s of it (a whole-suite run did once), it lets PX4's offboard-loss
    failsafe hold the vehicle until the stream is back, as the firmware does. A line
    through samples on both sides of such a hold is not the cruise: through both ends of
    the cruise it read 1.67 m/s instead of 2."""
    runs: list[list[tuple[float, float]]] = [[]]
    for m in local:
        if abs(m.vx - vx_m_s) < 1e-6:
            runs[-1].append((m.time_boot_ms * 1e-3, m.x))
        elif runs[-1]:
            runs.append([])
    return [(a[:, 0], a[:, 1]) for a in (np.array(r) for r in runs if len(r) >= 2)]


def _clock_lag_growth_s(received: list[tuple[float, float]], speed: float) -> float:
    """How much later, against ``speed`` x wall time, the mock's clock ran at the end of
    a flight than at its start: the least lag (wall time received - boot time / speed)
    of the samples in the last wall second minus that in the first. A client starved
    for a while delays some samples only, and the least lag of a second ignores them
    (an upper bound on the failsafe's wall time did not: it failed when the client was
    starved for 0.4 s); a mock slower than asked delays them all, by seconds here."""
    w = np.array([r[0] for r in received])
    lag = w - np.array([r[1] for r in received]) / speed
    first, last = w <= w[0] + 1.0, w >= w[-1] - 1.0
    return float(lag[last].min() - lag[first].min())


def _fly_px4(base: int, speed: float, client: Client) -> dict[str, Any]:
    """Arm, take off, OFFBOARD at 2 m/s north, stop setpoints; return what was seen."""
    c = client
    c.wait_for("HEARTBEAT", timeout_s=10)

    def sim_now() -> float:
        stamps = [m.time_boot_ms for _, m in c.log if m.get_type() == "LOCAL_POSITION_NED"]
        return stamps[-1] * 1e-3

    def setpoint(vn: float) -> None:
        c.send(c.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, 3527, 0, 0, 0, vn, 0, 0, 0, 0, 0, 0, 0))  # fmt: skip

    def stream(vn: float, sim_s: float) -> None:
        end = sim_now() + sim_s
        nxt = 0.0
        while sim_now() < end:
            if sim_now() >= nxt:
                setpoint(vn)
                nxt = sim_now() + 0.1  # 10 Hz in simulated time
            c.poll(0.0)

    c.wait_for("SYS_STATUS", lambda m: m.onboard_control_sensors_health & 1 << 28, timeout_s=5)
    assert c.command(400, 1).result == ACCEPTED
    assert c.command(22, *([math.nan] * 7)).result == ACCEPTED
    c.wait_for("HEARTBEAT", lambda m: hb_mode(m) == "AUTO.LOITER", timeout_s=30 / speed + 5)
    stream(0.0, 0.5)
    assert c.command(176, *PX4.set_mode_params("OFFBOARD")).result == ACCEPTED
    stream(2.0, 3.0)
    # The last setpoint travels with a TIMESYNC request in one datagram: the reply carries
    # the mock's simulated time when it got that setpoint, whatever the client's lag.
    last = c.mav.set_position_target_local_ned_encode(
        0, 1, 1, 1, 3527, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0)  # fmt: skip
    c.send_raw(c.codec.encode(last) + c.codec.encode(c.mav.timesync_encode(0, 4242)))
    t_last_wall = time.monotonic()
    t_last_sim = c.wait_for("TIMESYNC", lambda m: m.ts1 == 4242, timeout_s=5).tc1 * 1e-9
    fs = c.wait_for("STATUSTEXT", lambda m: "Failsafe" in m.text, timeout_s=5)
    t_fail_wall = time.monotonic()
    c.wait_for("HEARTBEAT", lambda m: hb_mode(m) == "AUTO.LOITER", timeout_s=5)
    # Hold keeps the position where the failsafe struck: with the cruise line x(t) known
    # exactly from the samples, the stopping point gives the switch time independently
    # of when (wall clock) the mock got to send its next sample.
    t, x = _stretches_at([m for _, m in c.log if m.get_type() == "LOCAL_POSITION_NED"], 2.0)[-1]
    (ta, xa), (tb, xb) = (t[len(t) // 2], x[len(t) // 2]), (t[-1], x[-1])
    slope = (xb - xa) / (tb - ta)
    x_at_last = xb + slope * (t_last_sim - tb)
    c.poll(0.3)
    x_stop = [m.x for _, m in c.log if m.get_type() == "LOCAL_POSITION_NED"][-1]
    t_fail_sim = t_last_sim + (x_stop - x_at_last) / slope
    return {
        "loss_sim_s": t_fail_sim - t_last_sim,
        "loss_wall_s": t_fail_wall - t_last_wall,
        "failsafe": fs.text,
        "local": [m for _, m in c.log if m.get_type() == "LOCAL_POSITION_NED"],
        "received": [
            (w, m.time_boot_ms * 1e-3) for w, m in c.log if m.get_type() == "LOCAL_POSITION_NED"
        ],
        "modes": [hb_mode(m) for _, m in c.log if m.get_type() == "HEARTBEAT"],
    }


def test_offboard_loss_and_trajectory_in_sim_time_at_speed_1_and_10(
    mock_process: Any, client_factory: Any
) -> None:
    runs = {}
    for speed in (1.0, 10.0):
        base = free_base_port(1)
        mock = mock_process(
            "--base-port", str(base), "--gcs-port", "0", "--speed", str(speed),
            "--ekf-init-s", "0.5", "--failsafe", "hold",  # the stop point times the switch
        )  # fmt: skip
        runs[speed] = _fly_px4(base, speed, client_factory(base))
        mock.stop()
    for speed, run in runs.items():
        # COM_OF_LOSS_T = 1 s of simulated time, whatever the speed.
        # Switch on the first 0.01 s integration step after COM_OF_LOSS_T.
        assert 0.995 <= run["loss_sim_s"] <= 1.015, (speed, run["loss_sim_s"])
        # Never early in wall time either; how late the client saw it is its own lag.
        assert run["loss_wall_s"] >= 0.8 / speed, (speed, run)
        # The simulated clock runs at the speed asked for, over the whole flight.
        assert abs(_clock_lag_growth_s(run["received"], speed)) < 0.25, speed
        assert "OFFBOARD" in run["modes"]

    def climb(run: dict[str, Any]) -> list[tuple[float, float]]:
        pts = [(m.time_boot_ms * 1e-3, -m.z) for m in run["local"] if 0.05 < -m.z < 2.45]
        t0 = pts[0][0] - pts[0][1] / 1.5  # lift-off time from the first airborne sample
        return [(t - t0, alt) for t, alt in pts]

    for speed, run in runs.items():
        for t, alt in climb(run):
            assert alt == pytest.approx(1.5 * t, abs=0.02), speed  # MPC_TKO_SPEED 1.5 m/s
        top = max(-m.z for m in run["local"])
        assert top == pytest.approx(2.5, abs=1e-3)

    def cruise_speed(run: dict[str, Any]) -> float:
        """The least-squares speed in simulated time over the stretches at 2 m/s."""
        num = den = flown_s = 0.0
        for t, x in _stretches_at(run["local"], 2.0):
            num += float((t - t.mean()) @ (x - x.mean()))
            den += float((t - t.mean()) @ (t - t.mean()))
            flown_s += t[-1] - t[0]
        assert flown_s >= 2.5, run["modes"]  # 3 s of stream and 1 s to the failsafe
        return num / den

    assert cruise_speed(runs[1.0]) == pytest.approx(2.0, rel=1e-3)
    assert cruise_speed(runs[10.0]) == pytest.approx(cruise_speed(runs[1.0]), rel=1e-3)


def test_ardupilot_ekf_wait_guided_takeoff_and_guid_timeout(
    mock_process: Any, client_factory: Any
) -> None:
    base = free_base_port(1)
    mock_process(
        "--personality", "ardupilot", "--base-port", str(base), "--gcs-port", "0",
        "--speed", "4", "--ekf-init-s", "6",
    )  # fmt: skip
    c = client_factory(base)
    hb = c.wait_for("HEARTBEAT", timeout_s=10)
    assert hb.autopilot == 3 and hb_mode(hb, APM) == "STABILIZE"
    early = c.wait_for("EKF_STATUS_REPORT", timeout_s=5)
    assert not early.flags & 16 and early.flags & 128
    assert c.command(176, *APM.set_mode_params("GUIDED")).result == FAILED
    assert c.command(511, 32, 20_000).result == ACCEPTED  # LOCAL_POSITION_NED at 50 Hz
    c.wait_for("EKF_STATUS_REPORT", lambda m: m.flags & 16 and not m.flags & 128, timeout_s=5)
    assert c.command(176, *APM.set_mode_params("GUIDED")).result == ACCEPTED
    assert c.command(400, 1).result == ACCEPTED
    assert c.command(22, 0, 0, 0, 0, 0, 0, 5.0).result == ACCEPTED
    c.wait_for("LOCAL_POSITION_NED", lambda m: -m.z > 4.999, timeout_s=10)
    # Stream 1 m/s north for ~1 s of simulated time; the last setpoint goes with a
    # TIMESYNC request, whose reply stamps it in simulated time.
    sp = c.mav.set_position_target_local_ned_encode(
        0, 1, 1, 1, 3527, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)  # fmt: skip
    first = None
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        c.send(sp)
        pos = c.wait_for("LOCAL_POSITION_NED", timeout_s=1)
        first = pos.time_boot_ms if first is None else first
        if pos.time_boot_ms - first > 1000:
            break
        c.poll(0.02)
    c.send_raw(c.codec.encode(sp) + c.codec.encode(c.mav.timesync_encode(0, 77)))
    t_last = c.wait_for("TIMESYNC", lambda m: m.ts1 == 77, timeout_s=2).tc1 * 1e-9
    stopped = c.wait_for("LOCAL_POSITION_NED", lambda m: m.vx == 0.0, timeout_s=5)
    cruise = [
        (m.time_boot_ms * 1e-3, m.x)
        for _, m in c.log
        if m.get_type() == "LOCAL_POSITION_NED" and m.vx == pytest.approx(1.0)
    ]
    tb, xb = cruise[-1]
    # At 1 m/s the distance flown after the last setpoint is the time it kept flying.
    kept_flying_s = stopped.x - (xb + (t_last - tb))
    assert 2.995 <= kept_flying_s <= 3.015  # GUID_TIMEOUT = 3 s simulated
    assert stopped.time_boot_ms * 1e-3 >= t_last + 3.0
    hb = c.wait_for("HEARTBEAT", timeout_s=3)
    assert hb_mode(hb, APM) == "GUIDED"


def test_64_vehicles_answer_from_the_ports_above_the_px4_range(
    mock_process: Any, client_factory: Any
) -> None:
    """Above 40 vehicles the local ports move to base+250+i (mock_autopilot/config.py):
    the first, a middle and the last vehicle each stream from there under their own id."""
    n = 64
    base = free_base_port(n)
    mp = mock_process("--vehicles", str(n), "--base-port", str(base), "--gcs-port", "0")
    for i in (0, 40, 63):
        c = client_factory(base + i)
        pos = c.wait_for("GLOBAL_POSITION_INT", timeout_s=15)
        assert pos.get_srcSystem() == i + 1 and c.peer == ("127.0.0.1", base + 250 + i)
    assert mp.proc.poll() is None


def test_many_vehicles_ports_ids_homes_and_gcs_stream(
    mock_process: Any, client_factory: Any
) -> None:
    n = 3
    base = free_base_port(n, extra=1)
    gcs = base + 80
    mock_process(
        "--vehicles", str(n), "--base-port", str(base), "--gcs-port", str(gcs),
        "--spacing-m", "10", "--home", "47.0,8.0,500",
    )  # fmt: skip
    homes = []
    clients = []
    for i in range(n):
        c = client_factory(base + i)
        clients.append(c)
        pos = c.wait_for("GLOBAL_POSITION_INT", timeout_s=10)
        assert pos.get_srcSystem() == i + 1 and c.peer == ("127.0.0.1", base + 40 + i)
        homes.append(pymap3d.geodetic2ned(pos.lat * 1e-7, pos.lon * 1e-7, 500, 47.0, 8.0, 500))
    for i, (north, east, _) in enumerate(homes):
        assert (north, east) == pytest.approx((0.0, 10.0 * i), abs=0.02)
    g = client_factory(gcs)
    seen: set[int] = set()
    end = time.monotonic() + 5
    while len(seen) < n and time.monotonic() < end:
        seen |= {m.get_srcSystem() for m in g.poll(0.1) if m.get_type() == "HEARTBEAT"}
    assert seen == {1, 2, 3}
    # Whoever talks to a vehicle becomes a peer (here a client on a random port), and
    # the listener on the contract port keeps its stream.
    other = Client(0)
    try:
        other.send(other.mav.heartbeat_encode(6, 8, 0, 0, 4, 3), ("127.0.0.1", base + 41))
        hb = other.wait_for("HEARTBEAT", timeout_s=5)
        assert hb.get_srcSystem() == 2
        assert other.command(512, 148, target=2).result == ACCEPTED  # answered to it
        t_peer = other.wait_for("GLOBAL_POSITION_INT", timeout_s=5).time_boot_ms
        fresh = clients[1].wait_for(
            "GLOBAL_POSITION_INT", lambda m: m.time_boot_ms > t_peer, timeout_s=10
        )
        assert fresh.get_srcSystem() == 2
    finally:
        other.close()


def test_duration_ends_the_run(mock_process: Any, client_factory: Any) -> None:
    base = free_base_port(1)
    mock = mock_process("--base-port", str(base), "--gcs-port", "0", "--duration", "5",
                        "--speed", "10")  # fmt: skip
    client_factory(base).wait_for("HEARTBEAT", timeout_s=10)
    assert mock.proc.wait(timeout=10) == 0


def test_signing_signs_output_and_drops_unsigned_input(
    mock_process: Any, client_factory: Any
) -> None:
    import hashlib

    base = free_base_port(1)
    mock_process("--base-port", str(base), "--gcs-port", "0", "--signing-key", "swordfish")
    key = hashlib.sha256(b"swordfish").digest()
    unsigned = client_factory(base)
    hb = unsigned.wait_for("HEARTBEAT", timeout_s=10)  # output is signed; decodes unverified
    assert hb._msgbuf[2] & 1  # MAVLINK_IFLAG_SIGNED
    unsigned.send(unsigned.mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
    assert [m for m in unsigned.poll(0.5) if m.get_type() == "COMMAND_ACK"] == []
    peer = unsigned.peer
    unsigned.close()
    signed = client_factory(base)
    signed.codec.use_signing(LinkSigning(key, 1, time.time))
    signed.send(signed.mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0), peer)
    ack = signed.wait_for("COMMAND_ACK", timeout_s=2)
    assert ack.command == 512 and ack._signed


def test_ardupilot_setup_signing_then_only_signed_input(
    mock_process: Any, client_factory: Any
) -> None:
    base = free_base_port(1)
    mock_process("--base-port", str(base), "--gcs-port", "0", "--personality", "ardupilot")
    key = bytes(range(32))
    client = client_factory(base)
    assert not client.wait_for("HEARTBEAT", timeout_s=10)._msgbuf[2] & 1
    ts = signing_timestamp_10us(time.time())
    client.send(client.mav.setup_signing_encode(1, 1, list(key), ts))
    client.wait_for("HEARTBEAT", lambda m: m._msgbuf[2] & 1, timeout_s=2)  # now signed
    client.send(client.mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
    assert [m for m in client.poll(0.5) if m.get_type() == "COMMAND_ACK"] == []
    peer = client.peer
    client.close()
    signed = client_factory(base)
    link = LinkSigning(key, 1, time.time)
    signed.codec.use_signing(link)
    signed.send(signed.mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0), peer)
    ack = signed.wait_for("COMMAND_ACK", timeout_s=2)  # decoded only if signed with the key
    assert ack.command == 512 and ack._signed and link.rejected == dict.fromkeys(link.rejected, 0)
