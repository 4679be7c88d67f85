"""Process faults in flight, on the mock: a bridge killed and restarted, a bridge frozen.

Whole processes over real UDP at ``--speed 10`` (see ``bridge_fleet.Fleet`` for the
stretched watchdogs). The vehicle whose bridge fails is sysid 1 (bridge 0).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from bridge_fleet import BIN, Fleet, free_udp_port, wait_for
from pymavlink.dialects.v20 import common as mavlink

pytestmark = pytest.mark.slow

OURS = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}


@pytest.fixture
def fleets() -> Iterator[list[Fleet]]:
    made: list[Fleet] = []
    yield made
    for f in made:
        f.close()


def team_of_three(
    made: list[Fleet], tmp: Path, personality: str, bridge0_args: tuple[str, ...] = ()
) -> Fleet:
    # PX4 with COM_OBL_RC_ACT = 5: the offboard-loss failsafe holds the vehicle where it is
    # (the default, 0, descends it to a landing without RC: nothing airborne to take over).
    extra = ["--failsafe", "hold"] if personality == "px4" else []
    f = Fleet(3, personality, speed=10.0, tmp=tmp, mock_args=["--telemetry-hz", "5", *extra])
    made.append(f)
    f.start_mock()
    for i in range(3):
        f.start_bridge(i, *(bridge0_args if i == 0 else ()))
    wait_for(lambda: f.converged([1, 2, 3]), 60, "team of 3", poll_s=0.2)
    return f


def lowest_altitude_m(f: Fleet, sysid: int, after_t_s: float) -> float:
    assert f.gcs is not None
    with f.gcs.lock:
        return min(s.rel_alt_m for s in f.gcs.samples[sysid] if s.t_s >= after_t_s)


def now_s(f: Fleet, sysid: int) -> float:
    """The vehicle's latest boot time (simulated s) as the GCS heard it."""
    assert f.gcs is not None
    latest = f.gcs.latest([sysid])
    assert latest is not None
    return latest[sysid].t_s


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_killed_bridge_restarted_takes_its_airborne_vehicle_back(
    fleets: list[Fleet], tmp_path: Path, personality: str
) -> None:
    f = team_of_three(fleets, tmp_path, personality)
    assert f.gcs is not None and f.mission is not None
    killed_at = now_s(f, 1)
    assert f.stop("bridge0", signal.SIGKILL) == -signal.SIGKILL

    # The firmware's own failsafe: PX4 leaves OFFBOARD for its hold; ArduPilot stays in
    # GUIDED and stops once GUID_TIMEOUT passes without a setpoint.
    if personality == "px4":
        wait_for(lambda: f.gcs.mode(1, "px4") == "AUTO.LOITER", 10, "PX4 failsafe hold")
    else:
        wait_for(lambda: f.gcs.latest([1])[1].speed_m_s < 0.05, 10, "ArduPilot stopped")  # type: ignore[index]
        assert f.gcs.mode(1, "ardupilot") == "GUIDED"
    # The others drop it from the team, keep avoiding it, and re-space for two.
    wait_for(lambda: "peer 1 left: team of 2" in f.log("bridge1"), 10, "peer timeout")
    assert "still avoided along the path it may have flown" in f.log("bridge1")
    wait_for(lambda: f.converged([2, 3]), 60, "team of 2", poll_s=0.2)

    # The same bridge, the same flags: it takes the vehicle back in the air.
    restarted_at = now_s(f, 1)
    f.procs["bridge0-again"] = subprocess.Popen(
        f.bridge_argv(0),
        stdout=open(tmp_path / "bridge0-again.log", "wb"),  # noqa: SIM115 (closed with the process)
        stderr=subprocess.STDOUT,
    )
    wait_for(lambda: f.gcs.mode(1, personality) == OURS[personality], 20, "our mode again")
    wait_for(lambda: f.converged([1, 2, 3]), 60, "team of 3 again", poll_s=0.2)
    again = f.log("bridge0-again")
    assert "arm -> climb: HEARTBEAT shows armed" in again, again[-2000:]
    assert "command arm" not in again and "command takeoff" not in again
    assert "peer 1 joined: team of 3" in f.log("bridge1").split("peer 1 left", 1)[1]
    # Never near the ground in between (no landing, no second take-off), never too close.
    assert lowest_altitude_m(f, 1, killed_at) > 0.8 * f.mission.altitude_m
    assert f.min_distance_over_run_m([1, 2, 3], after_t_s=killed_at) > f.mission.collision_radius_m
    assert restarted_at > killed_at


@pytest.mark.parametrize(
    ("personality", "resume"), [("px4", True), ("px4", False), ("ardupilot", False)]
)
def test_frozen_bridge_recovers_and_nothing_unsafe_happens(
    fleets: list[Fleet], tmp_path: Path, personality: str, resume: bool
) -> None:
    """SIGSTOP for 1.5 s wall (15 s simulated at 10x), then SIGCONT. PX4's offboard-loss
    failsafe (10 s here) holds the vehicle meanwhile; the thawed bridge knows its own stall
    caused it: with ``--resume`` it takes the vehicle back, without it stays idle (a
    link loss of ours, not a pilot's takeover) and sends nothing (the link timeout, 20 s,
    has not passed: a bridge that acted on its pre-stall state would command at once).
    ArduPilot stops after GUID_TIMEOUT and stays in GUIDED, so the bridge simply carries
    on."""
    f = team_of_three(fleets, tmp_path, personality, ("--resume",) if resume else ())
    assert f.gcs is not None and f.mission is not None
    frozen_at = now_s(f, 1)
    f.procs["bridge0"].send_signal(signal.SIGSTOP)
    try:
        wait_for(lambda: now_s(f, 1) > frozen_at + 15.0, 10, "15 s simulated")
        if personality == "px4":
            assert f.gcs.mode(1, "px4") == "AUTO.LOITER"  # the firmware's failsafe acted
    finally:
        f.procs["bridge0"].send_signal(signal.SIGCONT)

    def log() -> str:
        return f.log("bridge0")

    wait_for(lambda: "event loop stalled" in log(), 5, "the stall reported")
    if personality == "px4":
        wait_for(lambda: "our link loss, not a pilot's" in log(), 5, "own outage seen")
        assert "someone else has the vehicle" not in log()
    if resume or personality == "ardupilot":
        wait_for(lambda: f.gcs.mode(1, personality) == OURS[personality], 10, "control again")
        wait_for(lambda: f.converged([1, 2, 3]), 30, "team of 3 again", poll_s=0.2)
        if resume:
            assert "resuming: restarting the start-up sequence" in log()
    else:
        wait_for(lambda: "not resuming" in log(), 5, "idle")
        time_idle = now_s(f, 1)
        wait_for(lambda: now_s(f, 1) > time_idle + 10.0, 5, "10 s simulated")
        assert f.gcs.mode(1, "px4") == "AUTO.LOITER"  # left to the firmware, as documented
        # Not one setpoint after the thaw: PX4's fallback would have cleared at the first
        # (its user's mode is still OFFBOARD). The daemon reads its whole backlog, and
        # sees the hold, before it commands anything.
        assert "vehicle 1: offboard signal back" not in f.log("mock")
        assert f.alive("bridge0")
    assert lowest_altitude_m(f, 1, frozen_at) > 0.8 * f.mission.altitude_m
    assert f.min_distance_over_run_m([1, 2, 3], after_t_s=frozen_at) > f.mission.collision_radius_m


@pytest.mark.parametrize("flood", [3000, 30000])
def test_frozen_bridge_behind_a_flood_reads_it_all_or_waits_for_a_fresh_heartbeat(
    fleets: list[Fleet], tmp_path: Path, flood: int
) -> None:
    """The same 15 s stall on PX4, with a flood from another local socket queued first.
    3000 datagrams: the backlog takes three reads of 1024, the vehicle's failsafe HEARTBEAT
    in the last; the bridge must read them all before it acts. 30 000: more than the
    receive buffer holds, so the kernel drops what the vehicle sent next, that HEARTBEAT
    among it; what the bridge reads is all from before the failsafe, and it must wait for
    a HEARTBEAT sent after the stall. Either way: not one setpoint after the thaw."""
    f = team_of_three(fleets, tmp_path, "px4")
    assert f.gcs is not None and f.mission is not None
    frozen_at = now_s(f, 1)
    f.procs["bridge0"].send_signal(signal.SIGSTOP)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(flood):  # 30 000: 25 MB of kernel memory, more than the buffer
            sock.sendto(bytes(60), ("127.0.0.1", f.base_port))
        wait_for(lambda: now_s(f, 1) > frozen_at + 15.0, 10, "15 s simulated")
        assert f.gcs.mode(1, "px4") == "AUTO.LOITER"
    finally:
        sock.close()
        f.procs["bridge0"].send_signal(signal.SIGCONT)

    def log() -> str:
        return f.log("bridge0")

    wait_for(lambda: "event loop stalled" in log(), 5, "the stall reported")
    if flood > 10000:
        wait_for(lambda: "no setpoints until a fresh HEARTBEAT" in log(), 5, "the overflow")
    else:
        assert "dropped by the kernel" not in log()
    wait_for(lambda: "our link loss, not a pilot's" in log(), 5, "own outage seen")
    wait_for(lambda: "not resuming" in log(), 5, "idle")
    time_idle = now_s(f, 1)
    wait_for(lambda: now_s(f, 1) > time_idle + 5.0, 5, "5 s simulated")
    # Not one setpoint after the thaw (vehicle 1 is bridge 0's).
    assert "vehicle 1: offboard signal back" not in f.log("mock")
    assert f.gcs.mode(1, "px4") == "AUTO.LOITER"
    assert f.min_distance_over_run_m([1, 2, 3], after_t_s=frozen_at) > f.mission.collision_radius_m


def test_killed_autopilot_is_reported_and_the_bridges_end_cleanly(
    fleets: list[Fleet], tmp_path: Path
) -> None:
    """The mock dies (SIGKILL) under a flying team: every bridge reports the link loss
    after --link-timeout (20 s simulated here), keeps running for the autopilot to come
    back, and on SIGTERM skips its end action (nothing to fly it on) and exits 0."""
    f = team_of_three(fleets, tmp_path, "px4")
    assert f.stop("mock", signal.SIGKILL) == -signal.SIGKILL
    for i in range(3):
        wait_for(
            lambda i=i: "link_lost: nothing from the autopilot" in f.log(f"bridge{i}"),  # type: ignore[misc]
            10,
            f"bridge{i} link loss",
        )
    for i in range(3):
        assert f.alive(f"bridge{i}")
        assert f.stop(f"bridge{i}", signal.SIGTERM) == 0
        assert "end action skipped: not commanding" in f.log(f"bridge{i}")


def heartbeats_to(port: int, stop: threading.Event) -> None:
    """A PX4 autopilot that says nothing but HEARTBEAT (disarmed), about 1 kHz."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while not stop.is_set():
            hb = mavlink.MAVLink_heartbeat_message(2, 12, 81, 0x30000, 3, 3)
            sock.sendto(hb.pack(mav), ("127.0.0.1", port))
            time.sleep(0.001)


def test_sigint_to_a_delayed_bridge_that_is_not_flying_exits(tmp_path: Path) -> None:
    """SIGINT reaching a bridge that the CPU ran late, with a backlog of HEARTBEATs queued.

    A bridge that is not flying skips its end action without awaiting anything, so its
    tick task is cancelled once. On Python 3.11, ``asyncio.wait_for`` drops that cancel
    when the awaited wake-up fires in the same loop pass, and a backlog of datagrams, read
    one per pass and each waking the loop, makes that all but certain: with it the bridge
    hung here 20 times in 20 (the cause of a flaky ``test_link_loss_and_return[False]``
    under ``-n 2``). SIGSTOP, SIGINT, SIGCONT stands in for the busy CPU."""
    port = free_udp_port()
    stop = threading.Event()
    sender = threading.Thread(target=heartbeats_to, args=(port, stop), daemon=True)
    sender.start()
    try:
        for attempt in range(3):
            out = tmp_path / f"bridge{attempt}.log"
            with open(out, "wb") as log:
                p = subprocess.Popen(
                    [str(BIN / "nf-bridge"), "--connect", f"udpin:127.0.0.1:{port}",
                     "--target", "47.0,8.0", "--time-scale", "10", "-v"],
                    stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip
            try:
                wait_for(lambda o=out: "HEARTBEAT" in o.read_text(), 20, "the bridge hears it")  # type: ignore[misc]
                p.send_signal(signal.SIGSTOP)
                time.sleep(0.3)  # HEARTBEATs queue in the socket meanwhile
                p.send_signal(signal.SIGINT)
                p.send_signal(signal.SIGCONT)
                assert p.wait(5.0) == 0, out.read_text()[-1500:]
                assert "end action skipped" in out.read_text()
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait(5)
    finally:
        stop.set()
        sender.join(2)
