"""Helpers of the mock-autopilot tests: free ports, a mock process, a pymavlink client."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge.mavlink.codec import MavlinkCodec
from mock_autopilot.config import local_port_offset
from sitl.ports import free_block, mock_ports

MOCK = [sys.executable, "-m", "mock_autopilot.cli"]


def free_base_port(vehicles: int = 1, extra: int = 0) -> int:
    """A base port P with the mock's ports for ``vehicles`` (P+i and its local ports) and
    ``extra`` more above them, from P+80 (P+500 above 40 vehicles), free and leased
    (``sitl.ports``: chosen below the kernel's ephemeral range)."""
    offset = local_port_offset(vehicles)
    above = 80 if offset == 40 else 2 * offset

    def ports(base: int) -> list[int]:
        return [*mock_ports(base, vehicles), *range(base + above, base + above + extra)]

    return free_block(ports, above + extra + vehicles)


class MockProcess:
    """A running ``mock-autopilot``; stopped by the fixture (terminate, wait, kill)."""

    def __init__(self, args: list[str]) -> None:
        self.args = args
        self.proc = subprocess.Popen(
            [*MOCK, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=Path(__file__).resolve().parents[2],
        )

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        return self.proc.returncode


class Client:
    """A pymavlink-codec client on a real UDP socket (the role of a GCS or the bridge)."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.codec = MavlinkCodec(sysid, compid)
        self.mav = self.codec.mav
        self.peer: tuple[str, int] | None = None
        self.log: list[tuple[float, Any]] = []

    def close(self) -> None:
        self.sock.close()

    def poll(self, duration_s: float = 0.0) -> list[Any]:
        """Receive for up to ``duration_s`` (at least one read attempt); return messages."""
        out = []
        end = time.monotonic() + duration_s
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                data = b""
            if data:
                self.peer = (addr[0], addr[1])
                now = time.monotonic()
                for m in self.codec.parse_buffer(data):
                    self.log.append((now, m))
                    out.append(m)
            if time.monotonic() >= end:
                return out

    def wait_for(
        self, kind: str, cond: Callable[[Any], bool] = lambda m: True, timeout_s: float = 5.0
    ) -> Any:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for m in self.poll(0.0):
                if m.get_type() == kind and cond(m):
                    return m
        raise AssertionError(f"no {kind} matching condition within {timeout_s} s")

    def send(self, msg: Any, addr: tuple[str, int] | None = None) -> None:
        dest = addr or self.peer
        assert dest is not None, "peer unknown: receive something first"
        self.sock.sendto(self.codec.encode(msg), dest)

    def send_raw(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        dest = addr or self.peer
        assert dest is not None
        self.sock.sendto(data, dest)

    def command(self, command: int, *params: float, target: int = 1, timeout_s: float = 2.0) -> Any:
        p = [*params] + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(target, 1, command, 0, *p))
        return self.wait_for("COMMAND_ACK", lambda m: m.command == command, timeout_s)


class CoreSim:
    """A pure :class:`Vehicle` driven by a hand-advanced clock, with a client codec.

    Inbound messages go through real MAVLink 2 encoding and decoding, as on the wire.
    """

    def __init__(self, personality: str = "px4", **cfg: Any) -> None:
        from mock_autopilot.personality import PERSONALITIES
        from mock_autopilot.vehicle import Vehicle, VehicleConfig

        self.vehicle = Vehicle(VehicleConfig(personality=PERSONALITIES[personality], **cfg))
        self.t = 0.0
        self.client = MavlinkCodec(255, 190)
        self.mav = self.client.mav
        self.rx = MavlinkCodec(self.vehicle.cfg.sysid, 1, accept_mavlink1=False)
        self.tx = MavlinkCodec(self.vehicle.cfg.sysid, 1)
        self.out: list[tuple[float, Any]] = []

    def wire(self, msgs: list[Any]) -> list[Any]:
        """Round-trip the vehicle's replies through MAVLink 2 encode/decode."""
        out = []
        for m in msgs:
            decoded = self.client.parse_buffer(self.tx.encode(m))
            assert len(decoded) == 1, f"{m} did not survive encoding"
            out += decoded
        return out

    def feed_bytes(self, data: bytes) -> list[Any]:
        replies = []
        for m in self.rx.parse_buffer(data):
            replies += self.wire(self.vehicle.handle(m, self.t))
        self.out += [(self.t, r) for r in replies]
        return replies

    def send(self, msg: Any) -> list[Any]:
        return self.feed_bytes(self.client.encode(msg))

    def command(self, command: int, *params: float, target: int = 1) -> Any:
        p = [*params] + [0.0] * (7 - len(params))
        replies = self.send(self.mav.command_long_encode(target, 1, command, 0, *p))
        acks = [r for r in replies if r.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1, f"expected exactly one ACK, got {replies}"
        return acks[0]

    def set_mode(self, mode: str) -> int:
        ap = self.vehicle.ap
        return int(self.command(176, *ap.set_mode_params(mode)).result)

    def velocity(self, vn: float, ve: float, vd: float = 0.0, mask: int = 3527) -> list[Any]:
        return self.send(
            self.mav.set_position_target_local_ned_encode(
                0, self.vehicle.cfg.sysid, 1, 1, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
            )
        )

    def run(
        self,
        until_s: float,
        dt_s: float = 0.02,
        stream: tuple[float, float, float] | None = None,
        stream_hz: float = 10.0,
    ) -> list[Any]:
        """Step to ``until_s`` every ``dt_s``; optionally stream a velocity setpoint."""
        msgs = []
        next_sp = self.t
        while self.t < until_s - 1e-9:
            self.t = min(self.t + dt_s, until_s)
            if stream is not None and self.t >= next_sp - 1e-9:
                self.velocity(*stream)
                next_sp += 1.0 / stream_hz
            got = self.wire(self.vehicle.step(self.t))
            self.out += [(self.t, m) for m in got]
            msgs += got
        return msgs

    def heartbeat_mode(self) -> str | None:
        hb = self.vehicle.telemetry.build("HEARTBEAT", self.t, None)
        return self.vehicle.ap.heartbeat_mode(hb)

    def texts(self) -> list[str]:
        return [m.text for _, m in self.out if m.get_type() == "STATUSTEXT"]
