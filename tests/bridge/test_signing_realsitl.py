"""Signing against the real ArduCopter 4.7 SITL: the bridge installs its key with
SETUP_SIGNING, then flies on signed commands; an unsigned command from another client
is ignored, the same command signed with the key is obeyed.

Links: ArduPilot accepts unsigned input on SERIAL0 even with a key (GCS_Signing.cpp: the
channel-0 link is trusted), so here the bridge is on SERIAL1, where only signed
commands count; a reader sits on SERIAL0 (the firmware waits for a client there) and the
other client on SERIAL2 (TCP 5763 + 10 I). Skipped, with the reason, when
NF_ARDUPILOT_SITL is not set.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from bridge_fleet import wait_for
from sitl_team import SitlTeam, TcpWatcher

from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.link import parse_url
from bridge.mavlink.signing import LinkSigning, read_signing_key_file

pytestmark = [
    pytest.mark.realsitl,
    pytest.mark.slow,
    pytest.mark.xdist_group("realsitl"),
    pytest.mark.timeout(300),
]

MAV_CMD_DO_SET_MODE = 176
LOITER = 5
SPEED = 8.0


class Client:
    """A TCP MAVLink client on one serial port; keeps the COMMAND_ACKs it is sent."""

    def __init__(self, port: int, codec: MavlinkCodec) -> None:
        self.codec = codec
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.settimeout(0.2)
        self.acks: list[Any] = []
        self.frames = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            for msg in self.codec.parse_buffer(data):
                self.frames += 1
                if msg.get_type() == "COMMAND_ACK":
                    self.acks.append(msg)

    def set_mode(self, sysid: int, custom_mode: int) -> None:
        msg = self.codec.mav.command_long_encode(
            sysid, 1, MAV_CMD_DO_SET_MODE, 0, 1, custom_mode, 0, 0, 0, 0, 0
        )
        self.sock.sendall(self.codec.encode(msg))

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2)
        self.sock.close()


def test_ardupilot_takes_the_key_and_ignores_unsigned_commands(tmp_path: Path) -> None:
    team = SitlTeam("ardupilot", 1, tmp_path, speed=SPEED)
    clients: list[Client] = []
    try:
        key_file = tmp_path / "team.key"
        key_file.write_text("ardupilot signing test\n")
        key_file.chmod(0o600)
        v = team.vehicles[0]
        assert v.judge is not None
        serial0, serial1 = parse_url(v.connect).port, parse_url(v.judge).port
        team.start_firmware()
        team.watcher = TcpWatcher({v.sysid: serial0})
        # SERIAL1: there ArduPilot enforces the signatures.
        team.start_bridge(0, "--signing-key", str(key_file), connect=v.judge)

        def flying() -> bool:
            s = team.latest(0)
            return (
                s is not None
                and s.rel_alt_m > 0.8 * team.mission.altitude_m
                and (team.mode(0) == "GUIDED")
            )

        wait_for(flying, 150, "the signed bridge flying", detail=team.describe)
        log = team.log("bridge0")
        assert "sending SETUP_SIGNING" in log and "the autopilot signs with our key" in log

        plain = Client(serial1 + 1, MavlinkCodec(200, 190, datagram=False))
        clients.append(plain)
        wait_for(lambda: plain.frames > 5, 10, "SERIAL2 traffic")
        for _ in range(3):
            plain.set_mode(v.sysid, LOITER)
        # ArduPilot answers a command within milliseconds: 2 s wall (16 s simulated)
        # without an ACK or a mode change means it was dropped.
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            assert team.mode(0) == "GUIDED" and not plain.acks, team.describe()
            time.sleep(0.1)

        plain.close()  # one client per SITL serial port
        keyed_codec = MavlinkCodec(201, 190, datagram=False)
        signing = LinkSigning(read_signing_key_file(key_file), 7, time.time)
        keyed_codec.use_signing(signing)
        keyed = Client(serial1 + 1, keyed_codec)
        clients.append(keyed)
        wait_for(
            lambda: keyed.frames > 5, 10, "verified SERIAL2 traffic",
            detail=lambda: f"rejected {signing.rejected}",
        )  # fmt: skip
        keyed.set_mode(v.sysid, LOITER)
        ack = wait_for(lambda: keyed.acks, 5, "an ACK to the signed command")[0]
        assert ack.command == MAV_CMD_DO_SET_MODE and ack.result == 0
        wait_for(lambda: team.mode(0) == "LOITER", 5, "LOITER", detail=team.describe)
        wait_for(lambda: "someone else has the vehicle" in team.log("bridge0"), 10, "takeover")
    finally:
        for c in clients:
            c.close()
        team.close()
