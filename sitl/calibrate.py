"""``nf-sitl calibrate``: record velocity-step responses of one vehicle over MAVLink.

One flight per run, on real PX4 SIH, real ArduCopter SITL or the mock: take off to
``ALTITUDE_M`` (PX4 and the mock's PX4 personality: OFFBOARD with a setpoint stream
flowing before arming, then a velocity climb; ArduPilot: EKF ready, GUIDED, arm,
NAV_TAKEOFF), then fly ``SCHEDULE`` with velocity-only setpoints (type_mask 3527,
MAV_FRAME_LOCAL_NED, 20 Hz), holding the altitude with a P loop on the vertical velocity:

    hover      30 s at (0, 0) m/s          the noise of the reported position
    step_up    10 s at (3, 0)              0 -> 3 m/s north
    turn       10 s at (0, 3)              a 90 deg turn at 3 m/s
    step_down  10 s at (0, 0)              3 -> 0 m/s

Every LOCAL_POSITION_NED is recorded against its ``time_boot_ms``; the start of each
segment is stamped with the newest ``time_boot_ms`` seen when its first setpoint left.
The JSON file (``TRACE_FORMAT``) holds the segments and the samples, so fitting and the
figure (``sitl.calibration``) run without firmware.

The firmware is planned by ``sitl.firmware`` (as ``nf-sitl fly --sim`` plans it: the
build found by flag or NF_PX4_SITL / NF_ARDUPILOT_SITL, PX4's links repaired, free
ports), started here with ``subprocess`` (one instance, its own working directory under
/tmp) and always stopped by its PID, also on errors and Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.errors import BridgeError, ConfigError
from sitl.firmware import (
    ardupilot_ports,
    locate,
    plan_ardupilot,
    plan_px4,
    prepare_px4,
    px4_fault,
)
from sitl.plan import ProcessSpec
from sitl.ports import ardupilot_instance_free, free_block, px4_instance_free

TRACE_FORMAT = "nf-calibration-trace/1"
ALTITUDE_M = 10.0
SETPOINT_HZ = 20.0
SETTLE_S = 20.0
TYPE_MASK_VELOCITY = 3527
#: (name, seconds, commanded north/east velocity m/s)
SCHEDULE: tuple[tuple[str, float, tuple[float, float]], ...] = (
    ("hover", 30.0, (0.0, 0.0)),
    ("step_up", 10.0, (3.0, 0.0)),
    ("turn", 10.0, (0.0, 3.0)),
    ("step_down", 10.0, (0.0, 0.0)),
)
HOME = (36.3721, 127.3604, 50.0)
SIMS = ("mock", "px4", "ardupilot")

# PX4 main mode OFFBOARD (custom_mode = 6 << 16); ArduCopter GUIDED = 4.
PX4_OFFBOARD_MAIN = 6
COPTER_GUIDED = 4
EKF_POS_HORIZ_ABS = 16
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
EKF_CONST_POS_MODE = 128


class CalibrationError(BridgeError, RuntimeError):
    """The flight could not be flown (firmware missing, refused, timed out)."""


@dataclass
class Trace:
    """What one flight recorded; ``samples`` maps field -> list (same length)."""

    sim: str
    dynamics: str
    segments: list[dict[str, Any]] = field(default_factory=list)
    samples: dict[str, list[float]] = field(
        default_factory=lambda: {
            k: [] for k in ("t_s", "north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s")
        }
    )
    meta: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        rounded = {
            k: [round(x, 3 if k == "t_s" else 4) for x in v] for k, v in self.samples.items()
        }
        return {
            "format": TRACE_FORMAT,
            "sim": self.sim,
            "dynamics": self.dynamics,
            "meta": self.meta,
            "segments": self.segments,
            "samples": rounded,
        }


# ---------------------------------------------------------------------- firmware processes
def _free_udp_block(n: int) -> int:
    """A port p with p .. p+n-1 free on 127.0.0.1 (UDP) and leased (``sitl.ports``)."""
    return free_block(lambda base: list(range(base, base + n)), n)


def free_instance(sim: str, first: int = 7, last: int = 60) -> int:
    """The first instance number >= ``first`` that no firmware holds now (PX4: its lock
    file; ArduPilot: its TCP ports), by ``sitl.ports``' rules."""
    free = px4_instance_free if sim == "px4" else ardupilot_instance_free
    for i in range(first, last + 1):
        if free(i):
            return i
    raise CalibrationError(f"no free {sim} instance in {first}..{last}")


def _wait_listening(port: int, timeout_s: float, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        if proc.poll() is not None:
            raise CalibrationError(f"the firmware exited ({proc.returncode}) before TCP {port}")
        if time.monotonic() > deadline:
            raise CalibrationError(f"nothing listens on TCP 127.0.0.1:{port} after {timeout_s:g} s")
        time.sleep(0.2)


@dataclass
class Firmware:
    """A started vehicle process and how to talk to it."""

    url: str
    proc: subprocess.Popen[bytes]
    workdir: Path
    log_path: Path


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM, wait up to 5 s, then SIGKILL: the process is gone when this returns."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5.0)


def _spawn(spec: ProcessSpec, log_file: Any) -> subprocess.Popen[bytes]:
    if spec.cwd is not None:
        spec.cwd.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(
        list(spec.argv), env={**os.environ, **spec.env}, cwd=spec.cwd,
        stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip


def recording_fault(sim: str, log_path: Path) -> str | None:
    """PX4's own fault at arming (``sitl.firmware.px4_fault``: its simulated sensors
    stop), if the console log of a PX4 recording shows it; else None."""
    if sim != "px4" or not log_path.exists():
        return None
    return px4_fault(f"px4 ({log_path.parent.name})", log_path.read_text(errors="replace"))


@contextmanager
def start_firmware(
    sim: str,
    instance: int,
    dynamics: str,
    px4_dir: str | None,
    ardupilot_dir: str | None,
    speed: float = 1.0,
) -> Iterator[Firmware]:
    """Start one vehicle, planned by ``sitl.firmware`` as ``nf-sitl fly --sim`` plans
    them (own working dir under /tmp, free ports), and stop it by its PID on exit."""
    workdir = Path(tempfile.mkdtemp(prefix=f"nf-calib-{sim}-{instance}-"))
    log_path = workdir / "firmware.log"
    fw: Firmware | None = None
    try:
        with log_path.open("wb") as log_file:
            if sim == "px4":
                build = locate("px4", px4_dir)
                rc_dir = prepare_px4(build, workdir)
                # The onboard link to `port` (from port+1); the GCS link (port+2 ->
                # port+3) goes to a port nobody reads, so nothing else sees this vehicle.
                port = _free_udp_block(4)
                (vehicle,) = plan_px4(
                    build, workdir, rc_dir, [instance], [port], port + 3, HOME, 0.0, speed
                )
                fw = Firmware(vehicle.connect, _spawn(vehicle.spec, log_file), workdir, log_path)
            elif sim == "ardupilot":
                build = locate("ardupilot", ardupilot_dir)
                (vehicle,) = plan_ardupilot(build, workdir, [instance], HOME, 0.0, speed)
                fw = Firmware(vehicle.connect, _spawn(vehicle.spec, log_file), workdir, log_path)
                _wait_listening(ardupilot_ports(instance)[0], 30.0, fw.proc)
            else:
                port = _free_udp_block(41)
                personality = "ardupilot" if dynamics == "arducopter-sitl" else "px4"
                argv = (
                    str(Path(sys.executable).with_name("mock-autopilot")),
                    "--vehicles", "1", "--personality", personality,
                    "--base-port", str(port), "--gcs-port", "0", "--bind-host", "127.0.0.1",
                    "--dynamics", dynamics, "--seed", "0", "--speed", f"{speed:g}",
                    "--home", f"{HOME[0]},{HOME[1]},{HOME[2]}",
                )  # fmt: skip
                spec = ProcessSpec(name="mock", argv=argv)
                fw = Firmware(f"udpin:127.0.0.1:{port}", _spawn(spec, log_file), workdir, log_path)
        yield fw
    except BaseException as exc:
        # Keep the working directory (the firmware's log) for the post-mortem.
        print(f"calibrate: firmware output kept in {log_path}", file=sys.stderr)
        fault = recording_fault(sim, log_path)
        if fault is not None and isinstance(exc, Exception):
            raise CalibrationError(f"{fault}; then: {exc}") from exc
        raise
    else:
        fault = recording_fault(sim, log_path)
        if fault is not None:  # whatever the trace shows, it is not the firmware's model
            print(f"calibrate: firmware output kept in {log_path}", file=sys.stderr)
            raise CalibrationError(f"{fault}: the recording is not valid")
        shutil.rmtree(workdir, ignore_errors=True)
    finally:
        if fw is not None:
            _stop(fw.proc)


# ---------------------------------------------------------------------- the flight
class Flight:
    """A pymavlink connection to one vehicle, with the newest state kept."""

    def __init__(self, url: str, sim: str, on_sample: Callable[[Any], None]) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, source_system=245, source_component=190)
        self.sim = sim
        self.on_sample = on_sample
        self.t_s: float | None = None
        self.z_m = 0.0
        self.heartbeat: Any = None
        self.ekf_flags = 0
        #: command id -> result of its newest COMMAND_ACK (for error messages)
        self.acks: dict[int, int] = {}
        #: the autopilot's newest STATUSTEXTs (for error messages)
        self.said: deque[str] = deque(maxlen=4)
        self.target_system = 1

    def pump(self, seconds: float = 0.0) -> None:
        """Read everything waiting (and keep reading for ``seconds``)."""
        end = time.monotonic() + seconds
        while True:
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                if time.monotonic() >= end:
                    return
                time.sleep(0.002)
                continue
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.t_s = msg.time_boot_ms / 1000.0
                self.z_m = msg.z
                self.on_sample(msg)
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.heartbeat = msg
                self.target_system = msg.get_srcSystem()
            elif kind == "EKF_STATUS_REPORT":
                self.ekf_flags = msg.flags
            elif kind == "COMMAND_ACK":
                self.acks[int(msg.command)] = int(msg.result)
            elif kind == "STATUSTEXT":
                self.said.append(str(msg.text))

    def state(self) -> str:
        """What the vehicle last said of itself, for error messages."""
        said = "; ".join(self.said) or "none"
        return (
            f"custom_mode {self.custom_mode()}, {'armed' if self.armed() else 'disarmed'}, "
            f"z {self.z_m:.1f} m, newest STATUSTEXTs: {said}"
        )

    def wait(
        self, what: str, cond: Callable[[], bool], timeout_s: float, tick: Callable[[], None]
    ) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise CalibrationError(
                    f"{self.sim}: timed out after {timeout_s:g} s waiting for {what} "
                    f"({self.state()})"
                )
            tick()

    def command(self, cmd: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.conn.mav.command_long_send(self.target_system, 1, cmd, 0, *p)

    def interval(self, msg_id: int, hz: float) -> None:
        self.command(511, float(msg_id), 1e6 / hz)

    def setpoint(self, vn: float, ve: float, vd: float) -> None:
        boot_ms = round((self.t_s or 0.0) * 1000) & 0xFFFFFFFF
        self.conn.mav.set_position_target_local_ned_send(
            boot_ms, self.target_system, 1, 1, TYPE_MASK_VELOCITY,
            0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, 0.0,
        )  # fmt: skip

    def armed(self) -> bool:
        return self.heartbeat is not None and bool(self.heartbeat.base_mode & 128)

    def custom_mode(self) -> int:
        return -1 if self.heartbeat is None else int(self.heartbeat.custom_mode)


def _climb_rate(z_m: float) -> float:
    """Vertical velocity (NED, m/s) that holds ALTITUDE_M: P loop, 1 m/s at most."""
    return max(-1.0, min(1.0, 0.8 * (-ALTITUDE_M - z_m)))


def fly_schedule(
    flight: Flight,
    trace: Trace,
    speed: float = 1.0,
    schedule: tuple[tuple[str, float, tuple[float, float]], ...] = SCHEDULE,
    settle_s: float = SETTLE_S,
) -> None:
    """Take off, then fly SCHEDULE; fills ``trace.segments``.

    Durations are in the vehicle's clock (time_boot_ms); setpoints go out at SETPOINT_HZ
    of vehicle time, assuming the vehicle runs ``speed`` times faster than the wall.
    """
    period = 1.0 / (SETPOINT_HZ * speed)
    cmd = [0.0, 0.0, 0.0]
    # ArduPilot: no setpoints until the take-off is done (a velocity setpoint in GUIDED
    # replaces the take-off target); PX4: setpoints must flow before OFFBOARD and arming.
    stream = [False]
    next_send = [0.0]

    def tick() -> None:
        now = time.monotonic()
        if stream[0] and now >= next_send[0]:
            flight.setpoint(*cmd)
            next_send[0] = now + period
        flight.pump(0.01)

    def command(vn: float, ve: float, vd: float) -> None:
        cmd[:] = [vn, ve, vd]

    def idle() -> None:
        flight.pump(0.1)

    flight.wait("a HEARTBEAT", lambda: flight.heartbeat is not None, 60.0, idle)
    # The procedure follows the autopilot the vehicle says it is (the mock may be either).
    ardupilot = flight.heartbeat.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA
    stream[0] = not ardupilot
    flight.wait("LOCAL_POSITION_NED", lambda: flight.t_s is not None, 60.0, idle)
    flight.interval(32, 25.0)  # LOCAL_POSITION_NED
    if ardupilot:
        flight.interval(193, 2.0)  # EKF_STATUS_REPORT
        flags = EKF_POS_HORIZ_ABS | EKF_CONST_POS_MODE
        flight.wait(
            "the EKF (POS_HORIZ_ABS set, CONST_POS_MODE clear)",
            lambda: (flight.ekf_flags & flags) == EKF_POS_HORIZ_ABS,
            180.0,
            idle,
        )
        _until(flight, "GUIDED", lambda: flight.custom_mode() == COPTER_GUIDED,
               lambda: flight.command(176, 1.0, float(COPTER_GUIDED)), tick)  # fmt: skip
        _until(flight, "armed", flight.armed, lambda: flight.command(400, 1.0), tick)
        flight.command(22, 0, 0, 0, 0, 0, 0, ALTITUDE_M)
        flight.wait("take-off", lambda: flight.z_m < -(ALTITUDE_M - 0.3), 60.0, tick)
        stream[0] = True
    else:
        flight.wait("setpoints to flow", lambda: True, 0.0, tick)
        _until(flight, "OFFBOARD", lambda: flight.custom_mode() == PX4_OFFBOARD_MAIN << 16,
               lambda: flight.command(176, 1.0, float(PX4_OFFBOARD_MAIN), 0.0), tick)  # fmt: skip
        _until(flight, "armed", flight.armed, lambda: flight.command(400, 1.0), tick)
        command(0.0, 0.0, -2.0)
        flight.wait("take-off", lambda: flight.z_m < -(ALTITUDE_M - 0.3), 60.0, tick)
    # Settle at altitude before the record starts (PX4's estimator still walks the
    # reported position by metres in the first 20 s after boot).
    assert flight.t_s is not None
    settle_end = flight.t_s + settle_s
    while flight.t_s < settle_end:
        command(0.0, 0.0, _climb_rate(flight.z_m))
        tick()
    trace.meta["record_start_s"] = flight.t_s
    for name, seconds, (vn, ve) in schedule:
        # Stamped with the newest time_boot_ms when the segment's first setpoint leaves.
        t0 = flight.t_s
        command(vn, ve, _climb_rate(flight.z_m))
        next_send[0] = 0.0
        tick()
        seg = {"name": name, "t0_s": t0, "duration_s": seconds, "vel_ne_m_s": [vn, ve]}
        trace.segments.append(seg)
        while flight.t_s < t0 + seconds:
            command(vn, ve, _climb_rate(flight.z_m))
            tick()
    trace.meta["record_end_s"] = flight.t_s


def _until(
    flight: Flight, what: str, cond: Callable[[], bool], ask: Callable[[], None],
    tick: Callable[[], None], timeout_s: float = 120.0,
) -> None:  # fmt: skip
    """Ask once a second until the HEARTBEAT shows ``cond`` (never trust an ACK alone)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            acks = ", ".join(f"{c}: {r}" for c, r in sorted(flight.acks.items())) or "none"
            raise CalibrationError(
                f"{flight.sim}: not {what} after {timeout_s:g} s (newest COMMAND_ACK "
                f"results by command: {acks})"
            )
        ask()
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not cond():
            tick()


def record(
    sim: str,
    dynamics: str,
    instance: int = 7,
    px4_dir: str | None = None,
    ardupilot_dir: str | None = None,
    speed: float = 1.0,
    schedule: tuple[tuple[str, float, tuple[float, float]], ...] = SCHEDULE,
    settle_s: float = SETTLE_S,
) -> Trace:
    """Start the vehicle, fly the schedule, stop the vehicle; the recorded trace."""
    if sim not in SIMS:
        raise ConfigError("--sim", sim, "unknown", f"use one of {', '.join(SIMS)}")
    trace = Trace(sim=sim, dynamics=dynamics if sim == "mock" else sim)
    s = trace.samples

    def on_sample(msg: Any) -> None:
        for key, value in (
            ("t_s", msg.time_boot_ms / 1000.0), ("north_m", msg.x), ("east_m", msg.y),
            ("down_m", msg.z), ("vn_m_s", msg.vx), ("ve_m_s", msg.vy), ("vd_m_s", msg.vz),
        ):  # fmt: skip
            s[key].append(float(value))

    with start_firmware(sim, instance, dynamics, px4_dir, ardupilot_dir, speed) as fw:
        flight = Flight(fw.url, sim, on_sample)
        try:
            fly_schedule(flight, trace, speed, schedule, settle_s)
        finally:
            flight.conn.close()
    start = trace.meta["record_start_s"]
    end = trace.meta["record_end_s"]
    keep = [i for i, t in enumerate(s["t_s"]) if start <= t <= end]
    for key in s:
        s[key] = [s[key][i] for i in keep]
    trace.meta.update(
        {
            "altitude_m": ALTITUDE_M,
            "setpoint_hz": SETPOINT_HZ,
            "type_mask": TYPE_MASK_VELOCITY,
            "instance": instance,
            "speed": speed,
            "samples": len(keep),
            "recorded_unix_s": math.floor(time.time()),
        }
    )
    return trace


# ---------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    from mock_autopilot.dynamics import PRESETS

    p.add_argument("--sim", choices=SIMS, default="mock", help="vehicle to fly (default mock)")
    p.add_argument(
        "--dynamics",
        choices=sorted(PRESETS),
        default="integrator",
        help="the mock's vehicle model (only with --sim mock)",
    )
    p.add_argument("--out", required=True, help="trace file to write (JSON)")
    p.add_argument(
        "--instance",
        type=int,
        default=None,
        help="firmware instance number (default: the first free one from 7)",
    )
    p.add_argument(
        "--hover-s",
        type=float,
        default=SCHEDULE[0][1],
        help=f"length of the hover segment, vehicle seconds ({SCHEDULE[0][1]:g})",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="simulation speed factor (PX4_SIM_SPEED_FACTOR, SPEEDUP, the mock's --speed); "
        "the committed traces were recorded at 1",
    )
    p.add_argument("--px4-sitl", default=None, help="PX4 SITL folder (else $NF_PX4_SITL)")
    p.add_argument(
        "--ardupilot-sitl", default=None, help="ArduPilot SITL folder (else $NF_ARDUPILOT_SITL)"
    )


def run(args: argparse.Namespace) -> int:
    if args.instance is None:
        args.instance = 7 if args.sim == "mock" else free_instance(args.sim, 7)
    schedule = (("hover", args.hover_s, (0.0, 0.0)), *SCHEDULE[1:])
    trace = record(
        args.sim, args.dynamics, args.instance, args.px4_sitl, args.ardupilot_sitl, args.speed,
        schedule,
    )  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(trace.as_json(), separators=(",", ":")) + "\n")
    print(f"{args.out}: {trace.meta['samples']} samples, {len(trace.segments)} segments")
    return 0
