"""Signing in whole processes: a mock team whose bridges sign, and input they must refuse.

The mock (ArduPilot personality) is started without a key: each bridge installs it with
SETUP_SIGNING, as on the real firmware, before it changes the mode or arms.
"""

from __future__ import annotations

import signal
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from bridge_fleet import DatagramRecorder, Fleet, wait_for

from bridge.mavlink.codec import MavlinkCodec, datagram_frames

pytestmark = pytest.mark.slow


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[Fleet]:
    f = Fleet(3, "ardupilot", speed=10.0, tmp=tmp_path)
    try:
        yield f
    finally:
        f.close()


def test_signed_team_converges_and_refuses_unsigned_and_replayed_peer_reports(
    fleet: Fleet, tmp_path: Path
) -> None:
    key = tmp_path / "team.key"
    key.write_text("correct horse battery staple\n")
    key.chmod(0o600)
    spy = DatagramRecorder()
    try:
        fleet.start_mock()
        for i in range(3):
            extra = ["--signing-key", str(key)]
            if i == 0:
                extra += ["--peer", f"127.0.0.1:{spy.port}"]  # record vehicle 1's reports
            fleet.start_bridge(i, *extra)
        ids = [1, 2, 3]
        m = wait_for(lambda: fleet.converged(ids), 90, "convergence", poll_s=0.2)
        assert m["spacing_error_deg"] <= 1.0
        recorded = list(spy.datagrams)
    finally:
        spy.close()
    assert len(recorded) > 20
    assert all(frame[2] & 0x01 for d in recorded for frame in datagram_frames(d) or [b""])
    target = ("127.0.0.1", fleet.peer_ports[1])  # bridge 1's peer port
    forger = MavlinkCodec(99, 191)  # a phantom vehicle, unsigned, next to vehicle 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for k in range(25):
            gpi = forger.mav.global_position_int_encode(k, 473978000, 85460000, 498000, 10000,
                                                        0, 0, 0, 0)  # fmt: skip
            s.sendto(forger.encode(gpi), target)
        for d in recorded[:30]:
            s.sendto(d, target)  # replayed from another address: same replay table
    wait_for(
        lambda: "peer network rejected input" in fleet.log("bridge1"), 10, "the rejection event"
    )
    for i in range(3):
        assert fleet.stop(f"bridge{i}", signal.SIGINT) == 0
    log = fleet.log("bridge1")
    assert "sending SETUP_SIGNING" in log and "the autopilot signs with our key" in log
    assert "peer 99 joined" not in log
    summary = next(line for line in log.splitlines() if "peer network rejected 25 unsigned" in line)
    replayed = int(summary.split("bad signature, ")[-1].split(" replayed")[0])
    assert replayed == 30, summary
    assert "autopilot link (signed) rejected 0 unsigned" in summary


def test_forged_heartbeats_from_another_socket_are_ignored(fleet: Fleet) -> None:
    """Without signing: a udpin link locks to the autopilot's address, so HEARTBEATs
    showing a pilot's mode change sent from another local socket are dropped and counted,
    and the bridge keeps commanding (before, every datagram also redirected its replies)."""
    fleet.start_mock(vehicles=1)
    fleet.start_bridge(0)
    wait_for(lambda: "start-up: climb -> control" in fleet.log("bridge0"), 40, "control")
    forger = MavlinkCodec(1, 1)  # the autopilot's own ids
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(10):  # ArduCopter LOITER (5), armed: a takeover if believed
            hb = forger.mav.heartbeat_encode(2, 3, 0x81 | 0x40 | 0x10, 5, 4)
            s.sendto(forger.encode(hb), ("127.0.0.1", fleet.base_port))
    wait_for(
        lambda: "datagrams from other addresses ignored" in fleet.log("bridge0"), 10, "the event"
    )
    assert fleet.stop("bridge0", signal.SIGINT) == 0
    log = fleet.log("bridge0")
    assert "locked to 127.0.0.1:" in log
    assert "taken_over" not in log and "someone else has the vehicle" not in log
    assert "ignored 10 datagrams from addresses other than the autopilot" in log
