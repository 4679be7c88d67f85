"""Test helpers: real PX4 / ArduCopter SITL instances and nf-bridge daemons as processes.

The firmware is planned with the harness's own code (``sitl.firmware``, ``sitl.ports``:
free instance numbers and ports, so two test runs never collide) and watched from its
GCS side: PX4's GCS link (UDP, to a port of ours) or ArduPilot's SERIAL1 (TCP). Every
process is stopped by :meth:`SitlTeam.close` (terminate, wait, kill).

A PX4 instance that lost its simulated sensors after arming (``sitl.firmware``: a fault
of PX4 v1.16 SIH when its threads run without real-time priority) is named first in
:meth:`SitlTeam.describe`, under ``PX4_FAULT``: the words by which the tests that
fly PX4 are run again, up to twice (``RERUN_ON_FIRMWARE_FAULT``), and only then.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from bridge_fleet import BIN, HOME, GcsListener, Mission, Sample, default_mission, wait_for

from bridge.mavlink.autopilots import AUTOPILOTS
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.link import parse_url
from sitl.firmware import (
    ENV_VARS,
    PX4_FAULT,
    FirmwareVehicle,
    locate,
    plan_ardupilot,
    plan_px4,
    prepare_px4,
    px4_fault,
    realtime_threads,
)
from sitl.plan import watchdog_args
from sitl.ports import find_instances, find_ports, px4_offboard_ports, px4_ports

MAV_CMD_REQUEST_MESSAGE = 512
MAVLINK_MSG_ID_SYSTEM_TIME = 2
# For a test that flies PX4: up to two more runs if, and only if, its failure names that
# fault (docs/sitl.md, "PX4 SIH without real-time priority": how often it comes).
RERUN_ON_FIRMWARE_FAULT = pytest.mark.flaky(reruns=2, only_rerun=[PX4_FAULT])


def build_or_skip(sim: str) -> Path:
    """The build named by NF_PX4_SITL / NF_ARDUPILOT_SITL, or skip with the reason."""
    if not os.environ.get(ENV_VARS[sim]):
        pytest.skip(f"{ENV_VARS[sim]} is not set: no {sim} SITL build to fly (docs/sitl.md)")
    return locate(sim, None)


class TcpWatcher:
    """GcsListener's twin for ArduPilot: one TCP client per vehicle (SERIAL1)."""

    def __init__(self, ports: dict[int, int]) -> None:
        self.samples: dict[int, list[Sample]] = {}
        self.modes: dict[int, tuple[int, int]] = {}
        #: sysid -> (command, how many of its samples had arrived before the COMMAND_ACK)
        self.acks: dict[int, list[tuple[int, int]]] = {}
        self.lock = threading.Lock()
        self._socks: dict[int, socket.socket] = {}
        self._stop = False
        self._threads = [
            threading.Thread(target=self._run, args=(sysid, port), daemon=True)
            for sysid, port in ports.items()
        ]
        for t in self._threads:
            t.start()

    def _run(self, sysid: int, port: int) -> None:
        codec = MavlinkCodec(250, 190, datagram=False)
        while not self._stop:
            try:
                sock = socket.create_connection(("127.0.0.1", port), timeout=0.5)
            except OSError:
                time.sleep(0.2)
                continue
            sock.settimeout(0.2)
            self._socks[sysid] = sock
            while not self._stop:
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                for msg in codec.parse_buffer(data):
                    self._take(msg)
            sock.close()

    def _take(self, msg: Any) -> None:
        kind, sysid = msg.get_type(), msg.get_srcSystem()
        with self.lock:
            if kind == "GLOBAL_POSITION_INT" and msg.lat != 0:
                self.samples.setdefault(sysid, []).append(
                    Sample(msg.time_boot_ms / 1000.0, msg.lat * 1e-7, msg.lon * 1e-7,
                           msg.relative_alt / 1000.0, (msg.vx**2 + msg.vy**2) ** 0.5 / 100)
                )  # fmt: skip
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.modes[sysid] = (int(msg.base_mode), int(msg.custom_mode))
            elif kind == "COMMAND_ACK":
                count = len(self.samples.get(sysid, []))
                self.acks.setdefault(sysid, []).append((int(msg.command), count))

    def send_command(self, sysid: int, command: int, *params: float) -> None:
        codec = MavlinkCodec(250, 190, datagram=False)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        msg = codec.mav.command_long_encode(sysid, 1, command, 0, *p)
        self._socks[sysid].sendall(codec.encode(msg))

    def close(self) -> None:
        self._stop = True
        for t in self._threads:
            t.join(timeout=2)


@dataclass
class SitlTeam:
    """``n`` real firmware instances at ``speed``, one nf-bridge each (peers of one another)."""

    sim: str  # "px4" | "ardupilot"
    n: int
    tmp: Path
    speed: float = 1.0
    mission: Mission = field(default_factory=lambda: default_mission(3))
    vehicles: tuple[FirmwareVehicle, ...] = ()
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    watcher: Any = None
    peer_base: int = 0

    def __post_init__(self) -> None:
        build = build_or_skip(self.sim)
        instances = find_instances(self.sim, self.n)
        if self.sim == "px4":
            self.watcher = GcsListener()
            ports = find_ports(self.n, self.watcher.port, autopilot_ports=px4_ports)
            rc = prepare_px4(build, self.tmp)
            offboard = px4_offboard_ports(ports.base, self.n)
            self.vehicles = plan_px4(
                build, self.tmp, rc, instances, offboard, self.watcher.port, HOME, 10.0, self.speed
            )
        else:
            ports = find_ports(self.n, 0, autopilot_ports=lambda base, n: [])
            self.vehicles = plan_ardupilot(build, self.tmp, instances, HOME, 10.0, self.speed)
        self.peer_base = ports.peer_base

    @property
    def personality(self) -> str:
        return self.sim

    def sysid(self, i: int) -> int:
        return self.vehicles[i].sysid

    def _out(self, name: str) -> Any:
        return open(self.tmp / f"{name}.log", "wb")

    def start_firmware(self) -> None:
        for v in self.vehicles:
            if v.spec.cwd is not None:
                v.spec.cwd.mkdir(parents=True, exist_ok=True)
            self.procs[v.spec.name] = subprocess.Popen(
                v.spec.argv,
                env={**os.environ, **v.spec.env},
                cwd=v.spec.cwd,
                stdout=self._out(v.spec.name),
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def start_watcher(self) -> None:
        if self.sim == "ardupilot":
            ports = {v.sysid: parse_url(v.judge).port for v in self.vehicles if v.judge}
            self.watcher = TcpWatcher(ports)

    def bridge_argv(self, i: int, *extra: str, connect: str | None = None) -> list[str]:
        m = self.mission
        peers: list[str] = []
        for k in range(self.n):
            peers += ["--peer", f"127.0.0.1:{self.peer_base + k}"]
        _, wd = watchdog_args(self.sim, self.speed)
        return [
            str(BIN / "nf-bridge"),
            "--connect", connect or self.vehicles[i].connect,
            "--target", f"{m.target_lat_deg},{m.target_lon_deg}",
            "--radius", str(m.radius_m), "--altitude", str(m.altitude_m),
            "--collision-radius", str(m.collision_radius_m), "--max-speed", str(m.max_speed_m_s),
            "--peer-listen", f"127.0.0.1:{self.peer_base + i}", *peers,
            "--time-scale", f"{self.speed:g}", *wd, "--vehicle", str(i), "-v", *extra,
        ]  # fmt: skip

    def start_bridge(self, i: int, *extra: str, connect: str | None = None) -> None:
        """nf-bridge for vehicle ``i``, on ``connect`` (default: the vehicle's SERIAL0 or
        PX4 onboard link)."""
        self.procs[f"bridge{i}"] = subprocess.Popen(
            self.bridge_argv(i, *extra, connect=connect),
            stdout=self._out(f"bridge{i}"),
            stderr=subprocess.STDOUT,
        )

    def mode(self, i: int) -> str | None:
        with self.watcher.lock:
            bm_cm = self.watcher.modes.get(self.sysid(i))
        if bm_cm is None:
            return None
        return AUTOPILOTS[self.sim].mode_name(bm_cm[1], bm_cm[0])

    def latest(self, i: int) -> Sample | None:
        with self.watcher.lock:
            s = self.watcher.samples.get(self.sysid(i))
            return s[-1] if s else None

    def clock_after_now(self, i: int, timeout_s: float = 20.0) -> float:
        """A reading of vehicle ``i``'s own clock (s) that is later than this call, however
        late this test reads: the first position the vehicle sent after it answered a
        request sent now (one TCP stream keeps the vehicle's order). On a loaded machine
        the newest sample read can be a second of wall time old, 8 s of ArduPilot's at 8x,
        so only this bounds the vehicle's clock from above. ArduPilot's SERIAL1 only."""
        assert self.sim == "ardupilot", "needs the TCP watcher's ordered stream"
        sysid = self.sysid(i)
        with self.watcher.lock:
            seen = len(self.watcher.acks.get(sysid, []))
        self.watcher.send_command(sysid, MAV_CMD_REQUEST_MESSAGE, MAVLINK_MSG_ID_SYSTEM_TIME)

        def first_after_ack() -> float | None:
            with self.watcher.lock:
                acks = self.watcher.acks.get(sysid, [])[seen:]
                counts = [k for cmd, k in acks if cmd == MAV_CMD_REQUEST_MESSAGE]
                later = self.watcher.samples.get(sysid, [])[counts[0] :] if counts else []
            return later[0].t_s if later else None

        return float(wait_for(first_after_ack, timeout_s, f"vehicle {i}'s clock after now"))

    def samples_after(self, i: int, t_s: float) -> list[Sample]:
        with self.watcher.lock:
            return [s for s in self.watcher.samples.get(self.sysid(i), []) if s.t_s >= t_s]

    def send_command(self, i: int, command: int, *params: float) -> None:
        """COMMAND_LONG from a second link (a pilot's ground station)."""
        v = self.vehicles[i]
        if self.sim == "px4":
            gcs_local = int(v.spec.env["NF_GCS_LOCAL_PORT"])
            self.watcher.send_command(gcs_local, v.sysid, command, *params)
        else:
            self.watcher.send_command(v.sysid, command, *params)

    def signal(self, name: str, sig: int) -> None:
        self.procs[name].send_signal(sig)

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def firmware_faults(self) -> list[str]:
        """One line per PX4 instance whose simulated sensors went silent after arming (a
        fault of the firmware, not of the bridge: ``sitl.firmware.px4_fault``), with how
        many of its threads have a real-time policy."""
        out = []
        for v in self.vehicles if self.sim == "px4" else ():
            fault = px4_fault(v.spec.name, self.log(v.spec.name))
            if fault is not None:
                p = self.procs.get(v.spec.name)
                rt, n = realtime_threads(p.pid) if p is not None else (0, 0)
                out.append(f"{fault}; {rt} of its {n} threads real-time")
        return out

    def wait_for(self, cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
        """``wait_for`` with :meth:`describe` as its detail, that gives up at once when a
        PX4 instance shows its own fault (a minute and more sooner than the timeout)."""

        def watched() -> Any:
            if self.firmware_faults():
                raise AssertionError(f"gave up waiting for {what}\n{self.describe()}")
            return cond()

        return wait_for(watched, timeout_s, what, detail=self.describe)

    def describe(self, tail: int = 12) -> str:
        """Each vehicle as the watcher sees it, and the ends of its processes' logs."""
        lines = self.firmware_faults()
        for i, v in enumerate(self.vehicles):
            s = self.latest(i)
            seen = "no position" if s is None else (
                f"t {s.t_s:.1f} s alt {s.rel_alt_m:.1f} m speed {s.speed_m_s:.2f} m/s"
            )  # fmt: skip
            lines.append(f"== vehicle {i} (sysid {v.sysid}): mode {self.mode(i)}, {seen}")
            for name in (f"bridge{i}", v.spec.name):
                p = self.procs.get(name)
                state = "not started" if p is None else f"exit {p.poll()}"
                lines.append(f"-- {name} ({state}), last {tail} lines:")
                lines += self.log(name).splitlines()[-tail:]
        return "\n".join(lines)

    def close(self) -> None:
        bridges = [k for k in self.procs if k.startswith("bridge")]
        for name in [*bridges, *(k for k in self.procs if k not in bridges)]:
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(30)  # SIGKILL always ends it; a starved machine may take a while
        if self.watcher is not None:
            self.watcher.close()
