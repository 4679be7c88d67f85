"""The per-vehicle daemon: receive -> decode -> update state -> compute -> encode -> send -> log.

This is the I/O shell around the pure parts: :mod:`bridge.offboard` (start-up),
:mod:`bridge.safety` (failsafes), :mod:`bridge.peers` (neighbour table) and
:mod:`bridge.guidance` (the navigation function). Only this module reads clocks.

Clock: ``now_s`` = simulation seconds at the rate the autopilot's own clock is measured to
run (:class:`bridge.clock.RateClock`; ``time_scale``, the requested speed factor, until it
is measured), so a simulator that does not reach its speed factor does not make timeouts
fire early. Every timeout and rate of the configuration is in that clock. The guidance
itself is paced by the autopilot: each new own GLOBAL_POSITION_INT triggers one step and
one setpoint, so the loop keeps pace at any speed; the re-send timer only fills gaps
(``resend_rate_hz`` in that clock), which keeps the autopilot's offboard watchdog
(counted in simulation time) fed.
Flight-log time is the autopilot's ``time_boot_ms`` (extrapolated between messages by
:class:`bridge.boottime.BootClock`, which never steps back), so logs of vehicles of one
simulator share a time line.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.boottime import BootClock
from bridge.clock import MonotonicRateClock
from bridge.config import BridgeConfig
from bridge.drift import PositionRate
from bridge.errors import BridgeError, ConfigError
from bridge.estimation.team_filter import FilterSpec
from bridge.frames import MissionFrame
from bridge.guidance import NFStep
from bridge.mavlink.autopilots import MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW, is_armed
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.commands import CommandSender
from bridge.mavlink.dispatch import Dispatcher
from bridge.mavlink.link import SerialLink, TcpLink, UdpLink, open_link, parse_url
from bridge.mavlink.signing import LinkSigning
from bridge.offboard import (
    MAV_CMD_DO_SET_MODE,
    Observed,
    Phase,
    SetpointKind,
    StartupMachine,
    Timing,
)
from bridge.peer_net import MAV_COMP_ID_ONBOARD_COMPUTER, PeerExchange
from bridge.peers import PeerState, PeerTable
from bridge.safety import (
    SafetyInputs,
    SafetyLimits,
    SafetyMonitor,
    Verdict,
)
from bridge.setpoint_law import GuidanceInputs, SetpointLaw
from bridge.signing_io import SigningShell
from bridge.stalls import CATCH_UP_READS, StallGuard
from bridge.tracking_io import TrackingShell

log = logging.getLogger(__name__)

MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
NON_VEHICLE_TYPES = {MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER, 26, 27}  # + gimbal, ADSB

EXIT_OK = 0
EXIT_STARTUP_FAILED = 1
EXIT_GEOFENCE = 3


class StartupFailed(BridgeError):
    """The start-up sequence could not bring the vehicle under control."""


class Outcome(enum.Enum):
    STOPPED = "stopped"  # signal: end action done
    STARTUP_FAILED = "startup_failed"
    GEOFENCE = "geofence"


class _Adapter(logging.LoggerAdapter):  # type: ignore[type-arg,unused-ignore]
    def process(self, msg: Any, kwargs: Any) -> tuple[Any, Any]:
        return f"[{self.extra['vehicle'] if self.extra else '?'}] {msg}", kwargs


class Daemon:
    """One vehicle's offboard controller. ``await run(stop)`` until ``stop`` is set."""

    def __init__(self, cfg: BridgeConfig, clock: Callable[[], float] | None = None) -> None:
        self.cfg = cfg
        # The autopilot-paced clock unless a test passes its own.
        self._rate_clock: MonotonicRateClock | None = None
        if clock is None:
            self._rate_clock = MonotonicRateClock(cfg.time_scale)
            clock = self._rate_clock
        self.now: Callable[[], float] = clock
        self._extra: dict[str, Any] = {"vehicle": cfg.log_name}
        self.log = _Adapter(log, self._extra)
        self.spec = parse_url(cfg.connect)
        self.link: UdpLink | TcpLink | SerialLink = open_link(
            self.spec, self._on_link_data, self._on_link_batch
        )
        self.dispatcher = Dispatcher(cfg.log_name)
        self._rx_codecs: dict[tuple[str, int], MavlinkCodec] = {}
        # Signing and the link lock (bridge/signing_io.py, docs/bridge.md "Signing").
        self.signing = SigningShell(cfg.signing_key, self.link, self.event)
        # Our identity towards the autopilot until we know its system id.
        self.tx = self._tx_codec(245)
        self.sysid: int | None = None
        self.peers = PeerTable(cfg.peer_timeout_s, obstacle_memory_s=cfg.obstacle_memory_s)
        self.exchange = PeerExchange(
            self._on_peer,
            cfg.peer_listen,
            cfg.peers,
            cfg.peer_broadcast_port,
            cfg.peer_broadcast_addr,
            label=cfg.log_name,
            on_range=self._on_peer_range if cfg.estimate else None,
            signing=self.signing.peers,
        )
        # Range-only tracking (bridge/tracking_io.py); None: the target is known.
        self.tracking = TrackingShell(cfg, self._wake_up) if cfg.estimate else None
        self.machine = self._new_machine()
        self.safety = SafetyMonitor(
            SafetyLimits(
                link_timeout_s=cfg.link_timeout_s,
                position_timeout_s=cfg.position_timeout_s,
                geofence_radius_m=cfg.geofence_radius_m,
                resume_after_link_loss=cfg.resume_after_link_loss,
            )
        )
        self.sender: CommandSender | None = None
        # Latest vehicle state.
        self.hb_at_s: float | None = None
        self.rx_at_s: float | None = None  # last valid message from the autopilot's system
        self.mav_autopilot: int | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.ekf_flags: int | None = None
        self.gpi: Any = None
        self.gpi_at_s: float | None = None
        self._peer_sent_tb_ms: int | None = None  # the fix last reported to the peers
        self.rel_alt_m: float | None = None
        self.own_ne_m: NDArray[np.float64] | None = None
        self.home_alt_m: float | None = None
        self.frame: MissionFrame | None = None
        self.target_ne_m = np.zeros(2)
        self.boot_clock = BootClock()
        # The setpoint: NF step, shaping, drift compensation, limits (bridge/setpoint_law.py).
        self.law = SetpointLaw(cfg)
        # The drift measured from the reported position (--drift-source position): the
        # newest velocity of the own fixes, on the autopilot's clock.
        self.position_rate = (
            # Faster than twice the speed limit (and the drift it may cancel): a jump.
            PositionRate(max_speed_m_s=2.0 * cfg.mission.max_speed_m_s + cfg.drift_limit_m_s)
            if cfg.drift_source == "position"
            else None
        )
        self.position_velocity: tuple[float, NDArray[np.float64]] | None = None
        self._step_at_s: float | None = None  # the instant of the setpoint being computed
        # Commanding.
        self.commanding = True  # False once taken over / link lost / ended
        self.ending = False
        self.armed_by_us = False
        self.last_setpoint: tuple[NDArray[np.float64], float] | None = None
        self.last_sent_at_s = -math.inf
        self.setpoints_sent = 0
        # Our own stalls, and what we may do after one (bridge/stalls.py).
        self.stall = StallGuard(time.monotonic())
        self._control_due = False  # an own position arrived in the batch being read
        self._drops_told_at_s = -math.inf
        self.last_step: NFStep | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._fatal: Outcome | None = None
        self._wake = asyncio.Event()
        self._flog: Any = None
        self.events: list[str] = []
        # What each message from the autopilot does; the sockets open in run().
        d = self.dispatcher
        d.on("HEARTBEAT", self._on_heartbeat)
        d.on("GLOBAL_POSITION_INT", self._on_gpi)
        d.on("EKF_STATUS_REPORT", self._on_ekf)
        d.on("SYSTEM_TIME", self._on_system_time)
        if cfg.estimate and cfg.range_source == "autopilot":
            d.on("DISTANCE_SENSOR", self._on_range)
        d.on("STATUSTEXT", self._on_statustext)

    def _wake_up(self) -> None:
        self._wake.set()

    def _tx_codec(self, sysid: int) -> MavlinkCodec:
        return self.signing.codec(sysid, MAV_COMP_ID_ONBOARD_COMPUTER)

    def _new_machine(self) -> StartupMachine:
        return StartupMachine(
            altitude_m=self.cfg.altitude_m,
            position_rate_hz=self.cfg.position_rate_hz,
            altitude_tolerance_m=self.cfg.altitude_tolerance_m,
            timing=Timing(
                heartbeat_wait_s=self.cfg.heartbeat_wait_s, ekf_wait_s=self.cfg.startup_timeout_s
            ),
        )

    # -- time ------------------------------------------------------------------------------
    def sim_time_s(self) -> float:
        """Autopilot time (s since its boot) from our clock (:mod:`bridge.boottime`).

        0 until the first stamped message: nothing is known of the autopilot's clock yet,
        and our own clock (started with this process) would put those records ahead of
        the ones that follow, which the log would then have to clamp."""
        t = self.boot_clock.time_s(self.now())
        return 0.0 if t is None else t

    def time_rate(self) -> float:
        """Simulation seconds per wall second (to turn simulated waits into wall ones)."""
        return self._rate_clock.rate if self._rate_clock is not None else self.cfg.time_scale

    def _stamp(self, msg: Any) -> None:
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None and self._rate_clock is not None:
            self._rate_clock.observe(int(tb) / 1000.0)
        if tb is not None and self.boot_clock.observe(int(tb), self.now()):
            self.event("warning", "autopilot clock went back (rebooted?): log time restarts")

    # -- events -----------------------------------------------------------------------------
    def event(self, level: str, text: str) -> None:
        self.events.append(text)
        getattr(self.log, "warning" if level in ("warning", "error") else "info")(text)
        if self._flog is not None:
            self._flog.event(self.sim_time_s(), level, self.sysid, text)

    # -- receive ----------------------------------------------------------------------------
    def _on_link_data(self, data: bytes, addr: tuple[str, int]) -> None:
        codec = self._rx_codecs.get(addr)
        if codec is None:
            codec = self.signing.codec(255, 0, datagram=not self.link.is_stream)
            self._rx_codecs[addr] = codec
        msgs = codec.parse_buffer(data)
        if self._flog is not None and self.sysid is not None:
            self._flog.mavlink(self.sysid, self.sim_time_s(), "in", data)
        for msg in msgs:
            if self.sysid is not None and msg.get_srcSystem() != self.sysid:
                continue
            if self.sysid is not None:
                self.rx_at_s = self.now()  # any valid message proves the link (safety.py)
            self.dispatcher.dispatch(msg)
            if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == 1:
                self.signing.heard_autopilot(msg, addr, self.spec.kind == "udpin")

    def _on_link_batch(self, dropped: int) -> None:
        """After everything one read brought: judge a stall, then one guidance step on the
        newest own position. Never on a sample older than the rest of the backlog: after
        a stall, the oldest datagrams come first, and acting on each in turn would command
        from what was true before the stall (a mode the firmware has since left)."""
        wall = time.monotonic()
        self.stall.begin(wall)  # what this read decides dates from here
        self._check_stall(wall)
        link = self.link
        if dropped and self.sysid is not None and isinstance(link, UdpLink):
            # Dropped while we stalled: the newest, so the mode we know may be stale.
            now = self.now()
            held = self.stall.stalled_recently(now)
            if held:
                self.stall.hold_until_drain(link.drains, link.drained)
            if now - self._drops_told_at_s >= 1.0:  # a flood: one line a second
                self._drops_told_at_s = now
                self.event(
                    "warning",
                    f"autopilot link: receive buffer full, {link.dropped} datagrams dropped "
                    "by the kernel in all"
                    + ("; no setpoints until a fresh HEARTBEAT" if held else ""),
                )
        if not self.stall.read(getattr(link, "drained", True)):
            return  # more of the backlog queued: act once it is all read
        if self._control_due:
            self._control_due = False
            self._control(self.now())
            self._report_to_peers(self.gpi)

    def _check_stall(self, wall_s: float) -> None:
        late_s = self.stall.judge(wall_s, self.now(), self.time_rate())
        if late_s is not None:
            # Nothing we send goes out meanwhile: worth knowing when a watchdog trips.
            self.event("warning", f"event loop stalled for {late_s:.2f} s wall (CPU?)")

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.get_srcComponent() != 1 or msg.type in NON_VEHICLE_TYPES:
            return
        if msg.autopilot == MAV_AUTOPILOT_INVALID:
            return
        now = self.now()
        if self.sysid is None:
            self.sysid = msg.get_srcSystem()
            self._extra["vehicle"] = f"sysid {self.sysid}"
            self.tx = self._tx_codec(self.sysid)
            self.peers.set_own_sysid(self.sysid)
            self.exchange.set_identity(self.sysid)
            self.sender = CommandSender(
                self.dispatcher,
                self.send_msg,
                self.tx.mav,
                self.sysid,
                1,
                ack_timeout_s=0.5,
                attempts=3,
            )
        self.hb_at_s = now
        if isinstance(self.link, UdpLink):
            self.stall.heard_heartbeat(self.link.drains)
        self.mav_autopilot = int(msg.autopilot)
        old = (self.base_mode, self.custom_mode)
        self.base_mode = int(msg.base_mode)
        self.custom_mode = int(msg.custom_mode)
        if old != (self.base_mode, self.custom_mode) and self.machine.autopilot is not None:
            self.log.info("HEARTBEAT: mode %s armed=%s", self.mode_name(), self.armed)
        self._wake.set()

    def _on_gpi(self, msg: Any) -> None:
        if msg.lat == 0 and msg.lon == 0:
            return  # no fix yet
        now = self.now()
        self._stamp(msg)
        self.gpi = msg
        self.gpi_at_s = now
        self.rel_alt_m = msg.relative_alt / 1000.0
        alt_m = msg.alt / 1000.0
        if self.home_alt_m is None:
            self.home_alt_m = alt_m - self.rel_alt_m
            self._make_frame()
        assert self.frame is not None
        lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
        ned = self.frame.to_ned_m(lat, lon, alt_m)
        self.own_ne_m = ned[:2]
        if self.position_rate is not None:
            t_fix = msg.time_boot_ms / 1000.0
            v = self.position_rate.update(t_fix, self.own_ne_m)
            if v is not None:
                self.position_velocity = (t_fix, v)
        if self.tracking is not None and self.sysid is not None:
            if self.tracking.tracker is None:
                self.tracking.start(self.sysid, self.target_ne_m, self.exchange, self._flog)
            self.tracking.on_position(int(msg.time_boot_ms), ned)
            self.tracking.update(self.sim_time_s())
        t = self.sim_time_s()
        if self._flog is not None and self.sysid is not None:
            self._flog.vehicle_state(
                self.sysid, t, north_m=ned[0], east_m=ned[1], down_m=ned[2],
                vn_m_s=msg.vx / 100.0, ve_m_s=msg.vy / 100.0, vd_m_s=msg.vz / 100.0,
                lat_deg=lat, lon_deg=lon, alt_m=alt_m, mode=self.mode_name() or "",
                armed=self.armed, phase=self.machine.phase.value,
            )  # fmt: skip
        self._control_due = True  # once the whole batch is read (_on_link_batch)

    def _report_to_peers(self, gpi: Any) -> None:
        """The newest own fix to the peers once a read is done, at most ``--peer-rate`` of
        the fixes' own time: a report is as fresh as its fix, and it goes out in the
        wake-up that read it (a timer of its own woke the process 10 more times a second
        and re-sent fixes, docs/benchmarks.md). After a stall only the newest fix of the
        backlog goes; a fix is never sent twice. Half a position period of tolerance keeps
        the rate when the fixes come at exactly it; a clock that went back (a reboot)
        starts again."""
        tb_ms = int(gpi.time_boot_ms)
        last = self._peer_sent_tb_ms
        min_gap_ms = 1000.0 / self.cfg.peer_rate_hz - 500.0 / self.cfg.position_rate_hz
        if last is None or tb_ms < last or tb_ms - last >= max(min_gap_ms, 1.0):
            self._peer_sent_tb_ms = tb_ms
            self.exchange.send_position(gpi)

    def _on_ekf(self, msg: Any) -> None:
        self.ekf_flags = int(msg.flags)

    def _on_statustext(self, msg: Any) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        level = "warning" if int(msg.severity) <= 4 else "info"
        self.event(level, f"autopilot: {text.rstrip(chr(0))}")

    def _on_system_time(self, msg: Any) -> None:
        self._stamp(msg)
        if self.tracking is not None:
            self.tracking.on_system_time(msg)

    def _on_range(self, msg: Any) -> None:
        if self.tracking is not None:
            self.tracking.on_range_message(msg)

    def _on_peer_range(self, msg: Any) -> None:
        if self.tracking is not None:
            self.tracking.on_peer_message(msg)

    def _on_peer(self, msg: Any) -> None:
        if self.frame is None or (msg.lat == 0 and msg.lon == 0):
            return
        ned = self.frame.to_ned_m(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt / 1000.0)
        ev = self.peers.update(
            PeerState(
                sysid=msg.get_srcSystem(),
                ne_m=ned[:2],
                alt_m=msg.alt / 1000.0,
                vel_ned_m_s=np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64) / 100.0,
                time_boot_ms=int(msg.time_boot_ms),
                heard_at_s=self.now(),
            )
        )
        if ev is not None:
            self.event("info", f"peer {ev.sysid} joined: team of {ev.n_team}")

    def _make_frame(self) -> None:
        cfg = self.cfg
        if cfg.origin_lla is not None:
            self.frame = MissionFrame(*cfg.origin_lla)
        else:
            assert self.home_alt_m is not None
            self.frame = MissionFrame(cfg.target_lat_deg, cfg.target_lon_deg, self.home_alt_m)
        self.target_ne_m = self.frame.to_ne_m(cfg.target_lat_deg, cfg.target_lon_deg)
        self.event(
            "info",
            f"mission frame origin {self.frame.lat0_deg:.7f},{self.frame.lon0_deg:.7f},"
            f"{self.frame.alt0_m:.2f}; target at N {self.target_ne_m[0]:.1f} "
            f"E {self.target_ne_m[1]:.1f} m",
        )
        if self._flog is not None and not cfg.estimate:  # estimating: the truth is unknown
            self._flog.target(
                self.sim_time_s(), self.target_ne_m[0], self.target_ne_m[1],
                cfg.mission.radius_m, lat_deg=cfg.target_lat_deg, lon_deg=cfg.target_lon_deg,
            )  # fmt: skip

    # -- state views ------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return is_armed(self.base_mode)

    def mode_name(self) -> str | None:
        ap = self.machine.autopilot
        return None if ap is None else ap.mode_name(self.custom_mode, self.base_mode)

    def observed(self) -> Observed:
        return Observed(
            heartbeat_at_s=self.hb_at_s,
            mav_autopilot=self.mav_autopilot,
            base_mode=self.base_mode,
            custom_mode=self.custom_mode,
            armed=self.armed,
            position_at_s=self.gpi_at_s,
            rel_alt_m=self.rel_alt_m,
            ekf_flags=self.ekf_flags,
            link_secured=self.signing.link_secured,
        )

    # -- send -------------------------------------------------------------------------------
    def send_msg(self, msg: Any, *, secret: bool = False, setpoint: bool = False) -> bool:
        """Send to the autopilot (signed when we have a key); ``secret``: not into the
        flight log (SETUP_SIGNING carries the key in the clear). A ``setpoint`` decided
        before a stall is not sent, and False returned (bridge/stalls.py, rule 3): the link
        judges it the instant before its system call, so that a stop during the encoding
        is caught too. One whose send a stall interrupted is counted."""
        data = self.tx.encode(msg)
        if not setpoint:
            sent = self.link.send(data)
        else:
            late = self.link.late_drops
            sent = self.link.send(data, not_after_s=self.stall.send_deadline())
            if self.link.late_drops != late:
                self.stall.dropped_stale()
                return False
            if self.stall.sent(time.monotonic()):
                self.event("warning", "a setpoint was sent across a stall: it may have left late")
        if sent and self._flog is not None and self.sysid is not None and not secret:
            self._flog.mavlink(self.sysid, self.sim_time_s(), "out", data)
        return True

    def _send_setup_signing(self, signing: LinkSigning) -> None:
        assert self.sysid is not None
        msg = self.tx.mav.setup_signing_encode(
            self.sysid, 1, list(signing.state.secret_key), signing.state.timestamp
        )
        self.send_msg(msg, secret=True)

    def _send_setpoint(self, now: float, vel_ned_m_s: NDArray[np.float64], yaw_rad: float) -> None:
        # One instant per step: a guidance setpoint carries the time it was shaped at (the
        # clock estimate read again ms later is, at 10x, tens of ms further on).
        t = self._step_at_s if self._step_at_s is not None else self.sim_time_s()
        self._step_at_s = None
        if self.sysid is None:
            return
        tb = int(t * 1000) & 0xFFFFFFFF
        msg = self.tx.mav.set_position_target_local_ned_encode(
            tb, self.sysid, 1, MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW,
            0, 0, 0, float(vel_ned_m_s[0]), float(vel_ned_m_s[1]), float(vel_ned_m_s[2]),
            0, 0, 0, float(yaw_rad), 0,
        )  # fmt: skip
        if not self.send_msg(msg, setpoint=True):
            # The process froze between the decision and the socket (SIGSTOP, a starved
            # CPU). Seen in whole-suite runs: a frozen bridge's first act on thawing took
            # PX4 out of its failsafe (once in 7 runs before this check, once in 10 with
            # it made before the encoding).
            self.event("warning", "a setpoint decided before a stall was not sent")
            return
        self.last_setpoint = (vel_ned_m_s, yaw_rad)
        self.last_sent_at_s = now
        self.setpoints_sent += 1
        self.machine.on_setpoint_sent(now)
        if self._flog is not None:
            self._flog.setpoint(
                self.sysid, t, vn_m_s=vel_ned_m_s[0], ve_m_s=vel_ned_m_s[1],
                vd_m_s=vel_ned_m_s[2], yaw_rad=yaw_rad, type_mask=TYPE_MASK_VELOCITY_YAW,
            )  # fmt: skip

    def _compute(self, now: float) -> tuple[NDArray[np.float64], float] | None:
        """The setpoint to send now (velocity NED, yaw), or None to send nothing."""
        law, own, target = self.law, self.own_ne_m, self.target_ne_m
        kind = SetpointKind.CLIMB if self.ending else self.machine.setpoint_kind()
        if not self.commanding or kind is SetpointKind.NONE:
            law.reset()
            return None
        if not self.stall.mode_known:
            return None  # the mode is not known afresh yet
        if kind is SetpointKind.ZERO or self.safety.verdict is Verdict.STALE or own is None:
            return law.hover(own, target)
        if kind is SetpointKind.CLIMB:
            return law.climb(own, self.rel_alt_m, target)
        nb = self.peers.positions_ne_m(now)
        obstacles = self.peers.obstacles_ne_m()
        target, feed_forward = self._guidance_target()
        t = self.sim_time_s()
        measured = self._measured_velocity()
        sp = law.guidance(
            GuidanceInputs(t, own, self.rel_alt_m, nb, obstacles, target, feed_forward, measured)
        )
        if sp.team_warning is not None:
            self.event("warning", sp.team_warning)
        self.last_step = sp.step
        self._step_at_s = t
        if self._flog is not None and self.sysid is not None:
            self._flog.guidance(
                self.sysid, t, own_ne_m=own, neighbours_ne_m=nb, target_ne_m=target,
                step=sp.step, neighbour_ids=[p.sysid for p in self.peers.members()],
                obstacles_ne_m=obstacles, obstacle_ids=[p.sysid for p in self.peers.lost()],
            )  # fmt: skip
        return sp.vel_ned_m_s, sp.yaw_rad

    def _measured_velocity(self) -> tuple[float, NDArray[np.float64]] | None:
        """The own ground velocity the drift estimate takes (``drift_source``): the
        autopilot's report, or the velocity of its reported position."""
        if self.position_rate is not None:
            return self.position_velocity
        gpi = self.gpi
        if gpi is None or self.gpi_at_s is None:
            return None
        return (self.gpi_at_s, np.array([gpi.vx, gpi.vy], dtype=np.float64) / 100.0)

    def _guidance_target(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Where guidance puts the circle, and the target velocity to add to the command:
        the known target, or the team's estimate (the prior until the first range)."""
        if self.tracking is None:
            return self.target_ne_m, np.zeros(2)
        est = self.tracking.target(self.sim_time_s())
        if est is None:
            return self.target_ne_m, np.zeros(2)
        ff = est.velocity_ne_m_s if self.tracking.moving else np.zeros(2)
        return est.position_ne_m, ff

    def _control(self, now: float) -> None:
        """One guidance step per own position sample."""
        self._evaluate_safety(now)
        sp = self._compute(now)
        if sp is not None:
            self._send_setpoint(now, *sp)

    # -- safety -----------------------------------------------------------------------------
    def _evaluate_safety(self, now: float) -> Verdict:
        ap = self.machine.autopilot
        if ap is None and self.safety.verdict is Verdict.OK:
            return Verdict.OK  # nothing to guard before the autopilot is known
        before = len(self.safety.events)
        v = self.safety.evaluate(
            now,
            SafetyInputs(
                heartbeat_at_s=self.hb_at_s,
                position_at_s=self.gpi_at_s,
                mode=self.mode_name(),
                armed=self.armed,
                own_ne_m=self.own_ne_m,
                target_ne_m=self.target_ne_m,
                our_mode=self.machine.confirmed_mode if not self.ending else None,
                armed_by_us=self.armed_by_us,
                failsafe_mode=ap.hold_mode if ap is not None else "",
                offboard_loss_mode=ap.offboard_loss_mode if ap is not None else None,
                stalled_at_s=self.stall.stalled_at_s,
                stall_s=self.stall.stall_s,
                link_rx_at_s=self.rx_at_s,
            ),
        )
        for text in self.safety.events[before:]:
            self.event("warning", f"safety: {text}")
        if v in (Verdict.TAKEN_OVER, Verdict.LINK_LOST, Verdict.IDLE) and self.commanding:
            self.commanding = False
        elif v is Verdict.RESUME:
            self.event("info", "resuming: restarting the start-up sequence")
            self.machine = self._new_machine()
            self.safety.acknowledge_resume()
            self.commanding = True
        elif v is Verdict.GEOFENCE and self._fatal is None:
            self._fatal = Outcome.GEOFENCE
            self._wake.set()
        return v

    # -- periodic work ------------------------------------------------------------------------
    async def _tick_loop(self) -> None:
        tick_s = 0.1  # start-up and safety tick (simulation seconds)
        resend_s = 1.0 / self.cfg.resend_rate_hz
        last_hb = -math.inf
        # Lateness is judged from one wake-up to the next, so that a stall anywhere in the
        # cycle counts (SIGSTOP in a message handler or in this loop's own work too), not
        # only one that falls inside the wait.
        woke_at = time.monotonic()
        self.stall.begin(woke_at)
        while True:
            now = self.now()
            if now - last_hb >= 1.0:
                last_hb = now
                self.send_msg(
                    self.tx.mav.heartbeat_encode(
                        MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                    )
                )
            self._expire_peers(now)
            self._evaluate_safety(now)
            self.signing.step(
                now,
                known=self.machine.autopilot is not None and self.sysid is not None,
                is_px4=self.machine.is_px4,
                armed=self.armed,
                send_setup=self._send_setup_signing,
            )
            if self.commanding and not self.ending and not self.machine.done:
                self._startup_step(now)
            if now - self.last_sent_at_s >= resend_s and self.commanding:
                self._resend(now)
            self._wake.clear()
            wait_s = tick_s
            if self.commanding:
                wait_s = min(wait_s, self.last_sent_at_s + resend_s - self.now())
            woke_at = await self._wait(woke_at, max(wait_s, 0.0005) / self.time_rate())
            self.stall.begin(woke_at)
            if self._fatal is not None:
                return

    def _expire_peers(self, now: float) -> None:
        for ev in self.peers.expire(now):
            if ev.kind == "left":
                self.event(
                    "info",
                    f"peer {ev.sysid} left: team of {ev.n_team}; "
                    "still avoided at its last position",
                )
            else:
                self.event("info", f"peer {ev.sysid} forgotten: no longer avoided")

    def _startup_step(self, now: float) -> None:
        """One step of the start-up machine: its commands, its events, its failures."""
        for cmd in self.machine.step(now, self.observed()):
            self._spawn(self._run_command(cmd.label, cmd.command, cmd.params))
        for text in self.machine.events:
            self.event("info", f"start-up: {text}")
        self.machine.events.clear()
        if self.armed and self.machine.phase in (Phase.CLIMB, Phase.CONTROL):
            self.armed_by_us = True
        if (
            self.machine.phase in (Phase.PRESTREAM, Phase.WAIT_EKF)
            and self.own_ne_m is not None
            and np.hypot(*(self.own_ne_m - self.target_ne_m)) > self.cfg.geofence_radius_m
        ):
            self.machine.abort(
                now,
                f"vehicle is outside the {self.cfg.geofence_radius_m:g} m geofence "
                "around the target before take-off",
            )
        if self.machine.phase is Phase.FAILED and self._fatal is None:
            self._fatal = Outcome.STARTUP_FAILED
            self._wake.set()

    def _resend(self, now: float) -> None:
        """No own position came for a resend period: keep the stream alive."""
        if not self.stall.mode_known:
            return
        kind = SetpointKind.CLIMB if self.ending else self.machine.setpoint_kind()
        sp: tuple[NDArray[np.float64], float] | None = None
        if kind is SetpointKind.GUIDANCE and self.safety.verdict is Verdict.OK:
            sp = self.last_setpoint  # no new sample: re-send the last command
        if sp is None and kind is not SetpointKind.NONE:
            sp = self._compute(now)
        if sp is not None:
            self._send_setpoint(now, *sp)

    async def _wait(self, woke_at: float, wait_wall_s: float) -> float:
        """Sleep until woken or ``wait_wall_s`` has passed; after a stall, let the link
        read its backlog first (bridge/stalls.py). Returns the wall time the next unit of
        work begins at: the very reading the stall was judged by, so that a stop between
        the two is not missed (a stop after it is the send check's)."""
        self.stall.wait_until(woke_at + wait_wall_s)
        stalls = self.stall.stalls
        woke = math.inf
        try:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait_wall_s):
                    await self._wake.wait()
        finally:
            # Judged here, or by the first read after the stall (_on_link_batch).
            woke = time.monotonic()
            self._check_stall(woke)
            self.stall.stop_waiting()
        if self.stall.stalls != stalls:
            # The backlog first (each loop pass reads up to 1024 datagrams of it): act
            # on what is true now, not on what was true before the stall.
            for _ in range(CATCH_UP_READS + 1):
                await asyncio.sleep(0)
                if not self.stall.catching_up:
                    break
            self.stall.caught_up()  # nothing was queued (a silent link)
            woke = time.monotonic()
        return woke

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _run_command(self, label: str, command: int, params: tuple[float, ...]) -> None:
        assert self.sender is not None
        self.log.info("command %s", label)
        result = await self.sender.send_command(
            command, params, label=label, ack_timeout_s=0.5 / self.time_rate()
        )
        self.machine.on_result(label, result, self.now())
        self._wake.set()

    # -- end action ---------------------------------------------------------------------------
    async def end_action(self, budget_wall_s: float) -> None:
        """Hand the vehicle to the firmware's hold / land / RTL, within ``budget_wall_s``."""
        deadline = time.monotonic() + budget_wall_s
        ap = self.machine.autopilot
        flying = self.armed and self.machine.confirmed_mode is not None
        if not self.commanding or ap is None or self.sender is None or not flying:
            why = "not commanding" if not self.commanding else "vehicle not under our control"
            self.event("info", f"end action skipped: {why}")
            self.commanding = False
            return
        mode = {"hold": ap.hold_mode, "land": ap.land_mode, "rtl": ap.rtl_mode}[self.cfg.end_action]
        self.ending = True  # keep streaming a hover while the mode changes
        self.event("info", f"end action {self.cfg.end_action}: mode {mode}")
        result = None
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(max(0.05, deadline - time.monotonic() - 0.3)):
                result = await self.sender.send_command(
                    MAV_CMD_DO_SET_MODE,
                    ap.set_mode_params(mode),
                    label=f"end mode {mode}",
                    ack_timeout_s=min(0.4, budget_wall_s / 4),
                    attempts=2,
                )
        while time.monotonic() < deadline - 0.05 and self.mode_name() != mode:
            await asyncio.sleep(0.02)
        shown = self.mode_name()
        if shown == mode:
            self.event("info", f"end action: HEARTBEAT shows {mode}")
        else:
            self.event(
                "warning", f"end action: {mode} not confirmed (ACK {result}, HEARTBEAT {shown})"
            )
        self.commanding = False

    # -- run ----------------------------------------------------------------------------------
    def end_summary(self) -> str:
        """The flight's counts of what did not go as sent: one line at the end."""
        st = self.stall
        return (
            f"end: {self.setpoints_sent} setpoints sent, {st.stale_setpoints} not sent "
            f"(decided before a stall), {st.sent_across} sent across a stall; "
            f"{st.stalls} stalls; autopilot link: "
            f"{self.link.send_errors} writes refused or cut short, "
            f"{getattr(self.link, 'dropped', 0)} datagrams dropped by the kernel"
        )

    def _mission_record(self) -> dict[str, Any]:
        m = asdict(self.cfg.mission)
        m.update(
            vehicle_index=self.cfg.vehicle_index,
            target_lat_deg=self.cfg.target_lat_deg,
            target_lon_deg=self.cfg.target_lon_deg,
            altitude_m=self.cfg.altitude_m,
            connect=self.cfg.connect,
            end_action=self.cfg.end_action,
            time_scale=self.cfg.time_scale,
        )
        if self.cfg.estimate:
            m.update(
                estimate=True,
                target_prior_sigma_m=self.cfg.target_prior_sigma_m,
                target_velocity_prior_sigma_m_s=FilterSpec.velocity_prior_sigma_m_s,
                target_model=self.cfg.target_model,
                range_lag_s=self.cfg.fusion_lag_s,
            )
        if self.cfg.origin_lla is not None:
            m.update(
                origin_lat_deg=self.cfg.origin_lla[0],
                origin_lon_deg=self.cfg.origin_lla[1],
                origin_alt_m=self.cfg.origin_lla[2],
            )
        return m

    async def run(self, stop: asyncio.Event, log_start_unix_ns: int | None = None) -> Outcome:
        """Fly until ``stop`` is set (then end action) or a fatal condition."""
        if self.cfg.log_path is not None:
            from bridge.flightlog import FlightLogWriter

            try:
                self.cfg.log_path.parent.mkdir(parents=True, exist_ok=True)
                self._flog = FlightLogWriter(
                    self.cfg.log_path,
                    mission=self._mission_record(),
                    start_unix_ns=log_start_unix_ns
                    if log_start_unix_ns is not None
                    else time.time_ns(),
                )
            except OSError as exc:
                raise ConfigError(
                    "--log", str(self.cfg.log_path), f"cannot write: {exc.strerror or exc}"
                ) from None
        try:
            await self.link.start()
            await self.exchange.start()
            if self.tracking is not None:
                await self.tracking.open()
            self.event("info", f"listening on {self.spec}; waiting for an autopilot HEARTBEAT")
            tick = asyncio.ensure_future(self._tick_loop())
            stopper = asyncio.ensure_future(stop.wait())
            try:
                await asyncio.wait({tick, stopper}, return_when=asyncio.FIRST_COMPLETED)
                if tick.done() and tick.exception() is not None:
                    raise tick.exception()  # type: ignore[misc]
                if stop.is_set():
                    tick.cancel()
                    await self.end_action(1.6)
                    return Outcome.STOPPED
                if self._fatal is Outcome.GEOFENCE:
                    await self.end_action(3.0)
                    return Outcome.GEOFENCE
                raise StartupFailed(self.machine.failure or "start-up failed")
            finally:
                for t in (tick, stopper, *self._tasks):
                    t.cancel()
                await asyncio.gather(tick, stopper, *self._tasks, return_exceptions=True)
        finally:
            self.event("info", self.end_summary())
            for summary in self.signing.summaries():
                self.event("info", summary)
            if self.tracking is not None:
                self.event("info", self.tracking.summary())
                await self.tracking.close()
            await self.exchange.close()
            await self.link.close()
            if self._flog is not None:
                self._flog.close()
