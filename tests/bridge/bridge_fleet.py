"""Test helpers: run a mock autopilot and bridges as real processes, listen on the GCS port.

Everything is stopped by :class:`Fleet.close` (terminate, wait, kill). Ports that a process
binds later come from ``sitl.ports`` (below the kernel's ephemeral range, free and leased),
so parallel test runs do not collide.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.frames import MissionFrame
from bridge.guidance import MissionConfig
from bridge.guidance.metrics import metric_series
from bridge.mavlink.autopilots import AUTOPILOTS
from bridge.mavlink.codec import MavlinkCodec, datagram_frames, frame_msgid
from sitl.ports import free_block, free_udp_ports, mock_ports

BIN = Path(sys.executable).parent
HOME = (47.397742, 8.545594, 488.0)


def free_base_port(n: int) -> int:
    """A base port P with P..P+n-1 and P+40..P+40+n-1 free for UDP and leased
    (``sitl.ports``: chosen below the kernel's ephemeral range)."""
    return free_block(lambda b: mock_ports(b, n), 40 + n)


def free_udp_port() -> int:
    """A UDP port for a process to bind later: free, leased and never one that a socket
    bound to port 0 could be given meanwhile (``sitl.ports``)."""
    return free_udp_ports(1)[0]


def wait_for(
    cond: Callable[[], Any],
    timeout_s: float,
    what: str,
    poll_s: float = 0.05,
    detail: Callable[[], str] | None = None,
) -> Any:
    """``cond()``'s first truthy value; on timeout an AssertionError naming ``what`` and,
    if given, ``detail()`` (the state that explains it: a CI log is all one gets)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(poll_s)
    why = f"timed out after {timeout_s:g} s waiting for {what}"
    raise AssertionError(why if detail is None else f"{why}\n{detail()}")


class DatagramRecorder:
    """A UDP socket on an OS-assigned port that keeps every datagram sent to it (a spy
    on a bridge's peer traffic, to count or replay what it sent)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = int(self.sock.getsockname()[1])
        self.datagrams: list[bytes] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data, _ = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            self.datagrams.append(data)

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2)
        self.sock.close()


@dataclass
class Sample:
    t_s: float
    lat_deg: float
    lon_deg: float
    rel_alt_m: float
    speed_m_s: float = 0.0  # horizontal ground speed


class GcsListener:
    """Collects GLOBAL_POSITION_INT and HEARTBEAT per system id from the mock's GCS stream."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = int(self.sock.getsockname()[1])
        self.samples: dict[int, list[Sample]] = {}
        self.modes: dict[int, tuple[int, int]] = {}
        self.lock = threading.Lock()
        self._codecs: dict[Any, MavlinkCodec] = {}
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        self.last_addr: tuple[str, int] | None = None

    def _run(self) -> None:
        while not self._stop:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            self.last_addr = addr
            codec = self._codecs.setdefault(addr, MavlinkCodec(250, 190))
            for msg in codec.parse_buffer(data):
                kind = msg.get_type()
                sysid = msg.get_srcSystem()
                with self.lock:
                    if kind == "GLOBAL_POSITION_INT" and msg.lat != 0:
                        self.samples.setdefault(sysid, []).append(
                            Sample(msg.time_boot_ms / 1000.0, msg.lat * 1e-7, msg.lon * 1e-7,
                                   msg.relative_alt / 1000.0, math.hypot(msg.vx, msg.vy) / 100)
                        )  # fmt: skip
                    elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                        self.modes[sysid] = (int(msg.base_mode), int(msg.custom_mode))

    def send_command(self, vehicle_port: int, sysid: int, command: int, *params: float) -> None:
        """COMMAND_LONG from the GCS address (a pilot's ground station)."""
        codec = self._codecs.setdefault("tx", MavlinkCodec(250, 190))
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        msg = codec.mav.command_long_encode(sysid, 1, command, 0, *p)
        self.sock.sendto(codec.encode(msg), ("127.0.0.1", vehicle_port))

    def mode(self, sysid: int, personality: str) -> str | None:
        with self.lock:
            bm_cm = self.modes.get(sysid)
        if bm_cm is None:
            return None
        return AUTOPILOTS[personality].mode_name(bm_cm[1], bm_cm[0])

    def latest(self, sysids: list[int]) -> dict[int, Sample] | None:
        with self.lock:
            if not all(self.samples.get(s) for s in sysids):
                return None
            return {s: self.samples[s][-1] for s in sysids}

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2)
        self.sock.close()


@dataclass
class Mission:
    target_lat_deg: float
    target_lon_deg: float
    radius_m: float = 30.0
    collision_radius_m: float = 5.0
    max_speed_m_s: float = 5.0
    altitude_m: float = 10.0

    @property
    def cfg(self) -> MissionConfig:
        return MissionConfig(
            radius_m=self.radius_m,
            collision_radius_m=self.collision_radius_m,
            max_speed_m_s=self.max_speed_m_s,
        )

    @property
    def frame(self) -> MissionFrame:
        return MissionFrame(self.target_lat_deg, self.target_lon_deg, HOME[2])


def default_mission(n: int, north_m: float = 40.0) -> Mission:
    """Target ``north_m`` north of the middle of the mock's line of homes (10 m apart)."""
    home = MissionFrame(*HOME)
    lat, lon, _ = home.to_geodetic(north_m, 10.0 * (n - 1) / 2.0)
    return Mission(lat, lon)


@dataclass
class Fleet:
    n: int
    personality: str = "px4"
    speed: float = 10.0
    mission: Mission | None = None
    tmp: Path | None = None
    # At --speed 10 a 100 ms scheduling stall of any process on a loaded 2-core machine is
    # 1 s of simulated time; stalls of 0.5 s wall were seen with the load average at 7.
    # PX4's 1 s offboard-loss timeout, our 3 s link timeout and 2 s peer timeout would trip
    # on CPU contention, not on a bug. The tests give each 1-2 s of wall time (10, 20 and
    # 10 s simulated); test_link_loss_and_return still sees the failsafe act. Real-time
    # behaviour with the defaults is what benchmarks/bench_offboard_rate.py measures.
    mock_args: list[str] = field(default_factory=lambda: ["--telemetry-hz", "5"])
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    base_port: int = 0
    peer_ports: list[int] = field(default_factory=list)
    gcs: GcsListener | None = None

    def __post_init__(self) -> None:
        if self.mission is None:
            self.mission = default_mission(self.n)
        self.base_port = free_base_port(self.n)
        self.peer_ports = [free_udp_port() for _ in range(self.n + 2)]

    def _out(self, name: str) -> Any:
        if self.tmp is None:
            return subprocess.DEVNULL
        return open(self.tmp / f"{name}.log", "wb")

    def start_mock(self, vehicles: int | None = None) -> None:
        self.gcs = GcsListener()
        argv = [
            str(BIN / "mock-autopilot"), "--vehicles", str(vehicles or self.n),
            "--personality", self.personality, "--base-port", str(self.base_port),
            "--gcs-port", str(self.gcs.port), "--speed", str(self.speed), *self.mock_args,
        ]  # fmt: skip
        if self.personality == "px4":
            argv += ["--param", "COM_OF_LOSS_T=10"]
        self.procs["mock"] = subprocess.Popen(
            argv, stdout=self._out("mock"), stderr=subprocess.STDOUT
        )

    #: None: unicast to every bridge's --peer-listen; else this loopback broadcast port
    broadcast_port: int | None = None

    def bridge_argv(self, i: int, *extra: str, connect_port: int | None = None) -> list[str]:
        m = self.mission
        assert m is not None
        peers: list[str] = []
        if self.broadcast_port is None:
            for p in self.peer_ports[: self.n]:
                peers += ["--peer", f"127.0.0.1:{p}"]
            peers += ["--peer-listen", f"127.0.0.1:{self.peer_ports[i]}"]
        else:
            peers += ["--peer-broadcast", str(self.broadcast_port),
                      "--peer-broadcast-addr", "127.255.255.255"]  # fmt: skip
        return [
            str(BIN / "nf-bridge"),
            "--connect", f"udpin:127.0.0.1:{connect_port or self.base_port + i}",
            "--target", f"{m.target_lat_deg},{m.target_lon_deg}",
            "--radius", str(m.radius_m), "--altitude", str(m.altitude_m),
            "--collision-radius", str(m.collision_radius_m), "--max-speed", str(m.max_speed_m_s),
            *peers,
            "--time-scale", str(self.speed), "--position-rate", "5",
            "--position-timeout", "3", "--link-timeout", "20", "--peer-timeout", "10",
            "--vehicle", str(i), "-v",
            *extra,
        ]  # fmt: skip

    def start_bridge(self, i: int, *extra: str, connect_port: int | None = None) -> None:
        self.procs[f"bridge{i}"] = subprocess.Popen(
            self.bridge_argv(i, *extra, connect_port=connect_port),
            stdout=self._out(f"bridge{i}"),
            stderr=subprocess.STDOUT,
        )

    def start(self, *extra: str) -> None:
        self.start_mock()
        for i in range(self.n):
            self.start_bridge(i, *extra)

    # -- judging -----------------------------------------------------------------------------
    def positions_ne_m(self, sysids: list[int]) -> np.ndarray | None:
        assert self.gcs is not None and self.mission is not None
        latest = self.gcs.latest(sysids)
        if latest is None:
            return None
        f = self.mission.frame
        return np.array([f.to_ne_m(latest[s].lat_deg, latest[s].lon_deg) for s in sysids])

    def judge(self, sysids: list[int]) -> dict[str, float] | None:
        """Final-state metrics of the vehicles ``sysids`` (None before all were heard)."""
        q = self.positions_ne_m(sysids)
        if q is None:
            return None
        assert self.mission is not None
        cfg = self.mission.cfg
        series = metric_series(q[None, :, :], np.zeros(2), cfg)
        keys = ("eta_d", "radial_error", "spacing_error_deg", "min_distance_m")
        return {k: float(series[k][-1]) for k in keys}

    def converged(self, sysids: list[int]) -> dict[str, float] | None:
        m = self.judge(sysids)
        if m is None:
            return None
        ok = m["eta_d"] >= 0.999 and m["radial_error"] <= 0.01 and m["spacing_error_deg"] <= 1.0
        return m if ok else None

    def min_distance_over_run_m(self, sysids: list[int], after_t_s: float = 0.0) -> float:
        """Smallest horizontal pair distance over the run among the vehicles in the air
        (above 1 m), each vehicle's latest sample at every time: one still on the ground
        before its bridge starts is no collision partner for one flying 10 m over it."""
        assert self.gcs is not None and self.mission is not None
        f = self.mission.frame
        with self.gcs.lock:
            tracks = {s: list(self.gcs.samples.get(s, [])) for s in sysids}
        events = sorted((smp.t_s, s, smp) for s, tr in tracks.items() for smp in tr)
        cur: dict[int, np.ndarray] = {}
        best = float("inf")
        for t, s, smp in events:
            cur[s] = f.to_ne_m(smp.lat_deg, smp.lon_deg)
            if smp.rel_alt_m < 1.0:
                del cur[s]
                continue
            if t < after_t_s or len(cur) < 2:
                continue
            others = [p for k, p in cur.items() if k != s]
            best = min(best, float(min(np.hypot(*(cur[s] - p)) for p in others)))
        return best

    def max_speed_over_run_m_s(self, sysids: list[int]) -> float:
        assert self.gcs is not None
        with self.gcs.lock:
            return max(smp.speed_m_s for s in sysids for smp in self.gcs.samples.get(s, []))

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def stop(self, name: str, sig: int | None = None, timeout_s: float = 5.0) -> int:
        p = self.procs[name]
        if p.poll() is None:
            if sig is None:
                p.terminate()
            else:
                p.send_signal(sig)
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait(30)  # SIGKILL always ends it; a starved machine may take a while

    def close(self) -> None:
        """Stop every process, each even if stopping another failed (then raise that)."""
        failed: list[BaseException] = []
        for name in [k for k in self.procs if k != "mock"] + ["mock"]:
            if name in self.procs:
                try:
                    self.stop(name, timeout_s=3.0)
                except Exception as exc:
                    failed.append(exc)
        if self.gcs is not None:
            self.gcs.close()
        if failed:
            raise failed[0]

    def log(self, name: str) -> str:
        if self.tmp is None:
            return ""
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""


class LinkProxy:
    """UDP man in the middle between one mock vehicle and its bridge, misbehaving on demand.

    The mock streams to ``mock_side_port`` (the vehicle's usual offboard port); the proxy
    forwards to the bridge at ``bridge_port`` and the bridge's replies back to the mock from
    ``mock_side_port``, so the mock sees its usual peer. ``drop_all`` cuts the link both
    ways; ``drop_to_bridge`` holds message ids back from the bridge. Every
    SET_POSITION_TARGET_LOCAL_NED of the bridge is recorded with the wall time, and so is
    every GLOBAL_POSITION_INT passed on to it.
    """

    def __init__(self, mock_side_port: int, bridge_port: int, vehicle_port: int) -> None:
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.a.bind(("127.0.0.1", mock_side_port))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.b.bind(("127.0.0.1", 0))
        self.bridge_addr = ("127.0.0.1", bridge_port)
        self.vehicle_addr = ("127.0.0.1", vehicle_port)
        self.drop_all = False
        self.drop_to_bridge: set[int] = set()
        self.setpoints: list[tuple[float, float, float]] = []  # (wall s, vn, ve)
        self.positions: list[float] = []  # wall s of each GLOBAL_POSITION_INT forwarded
        self.lock = threading.Lock()
        self._codec = MavlinkCodec(250, 191)
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        while not self._stop:
            ready, _, _ = select.select([self.a, self.b], [], [], 0.1)
            for s in ready:
                try:
                    data, _addr = s.recvfrom(65536)
                except OSError:
                    continue
                if self.drop_all:
                    continue
                if s is self.a:
                    frames = [f for f in datagram_frames(data) or ()
                              if frame_msgid(f) not in self.drop_to_bridge]  # fmt: skip
                    if frames:
                        self.b.sendto(b"".join(frames), self.bridge_addr)
                        if any(frame_msgid(f) == 33 for f in frames):
                            with self.lock:
                                self.positions.append(time.monotonic())
                else:
                    for msg in self._codec.parse_buffer(data):
                        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                            with self.lock:
                                self.setpoints.append((time.monotonic(), msg.vx, msg.vy))
                    self.a.sendto(data, self.vehicle_addr)

    def setpoints_between(self, t0: float, t1: float) -> list[tuple[float, float, float]]:
        with self.lock:
            return [s for s in self.setpoints if t0 <= s[0] <= t1]

    def positions_between(self, t0: float, t1: float) -> list[float]:
        with self.lock:
            return [t for t in self.positions if t0 <= t <= t1]

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2)
        self.a.close()
        self.b.close()


class PtyBridge:
    """The mock's UDP stream carried over a pseudo-terminal, as a serial radio would."""

    def __init__(self, mock_side_port: int, vehicle_port: int) -> None:
        import os

        self.master, self.slave = os.openpty()
        self.device = os.ttyname(self.slave)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", mock_side_port))
        self.vehicle_addr = ("127.0.0.1", vehicle_port)
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import os
        import select

        while not self._stop:
            ready, _, _ = select.select([self.sock, self.master], [], [], 0.1)
            for r in ready:
                try:
                    if r is self.sock:
                        os.write(self.master, self.sock.recv(65536))
                    else:
                        data = os.read(self.master, 65536)
                        for frame in split_stream(data, self):
                            self.sock.sendto(frame, self.vehicle_addr)
                except OSError:
                    continue

    _pending = b""

    def close(self) -> None:
        import os

        self._stop = True
        self._thread.join(timeout=2)
        self.sock.close()
        os.close(self.master)
        os.close(self.slave)


def split_stream(data: bytes, holder: PtyBridge) -> list[bytes]:
    """Whole MAVLink 2 frames from a byte stream (the mock wants one frame set per datagram)."""
    buf = holder._pending + data
    out = []
    while len(buf) >= 12:
        start = buf.find(b"\xfd")
        if start < 0:
            buf = b""
            break
        buf = buf[start:]
        if len(buf) < 12:
            break  # a header cut by the read: the rest comes with the next one
        size = 12 + buf[1] + (13 if buf[2] & 1 else 0)
        if len(buf) < size:
            break
        out.append(buf[:size])
        buf = buf[size:]
    holder._pending = buf
    return out
