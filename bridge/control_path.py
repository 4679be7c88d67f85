"""The daemon's hot path: datagram in -> decode -> vehicle state -> guidance step ->
setpoint out -> log.

One read of the autopilot link (:mod:`bridge.mavlink.link`) calls :meth:`on_link_data`
for each datagram, then :meth:`on_link_batch` once. The messages update the vehicle's
state (:mod:`bridge.autopilot_state`); a new own position makes the batch end in one
guidance step (:meth:`control`) and one SET_POSITION_TARGET_LOCAL_NED, and sends the fix
to the peers; the peers' reports queued since the step before are read then, not as they
come (:mod:`bridge.peer_net`). Whether to command, and what kind of setpoint, is the
:class:`~bridge.authority.Authority`'s to say; what to record is the
:class:`~bridge.recorder.Recorder`'s. The start-up sequence, the failsafes' timers and the
end action run in the daemon's tick loop (:mod:`bridge.daemon`), which calls
:meth:`resend` to keep the stream alive between positions.

Time: ``now()`` is the daemon clock (:mod:`bridge.clock`); records carry the autopilot's
time since boot (:meth:`sim_time_s`). This path never sleeps and never awaits.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.authority import Authority
from bridge.autopilot_state import AutopilotState, has_fix, home_alt_m, is_vehicle_heartbeat
from bridge.boottime import BootClock
from bridge.clock import MonotonicRateClock
from bridge.config import BridgeConfig
from bridge.drift import PositionRate
from bridge.frames import MissionFrame
from bridge.guidance import NFStep
from bridge.guidance.shaping import reach_m
from bridge.mavlink.autopilots import MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.dispatch import Dispatcher
from bridge.mavlink.link import SerialLink, TcpLink, UdpLink, open_link, parse_url
from bridge.offboard import SetpointKind
from bridge.peer_net import MAV_COMP_ID_ONBOARD_COMPUTER, PeerExchange
from bridge.peers import PeerState, PeerTable
from bridge.recorder import Recorder
from bridge.safety import Verdict
from bridge.setpoint_law import GuidanceInputs, SetpointLaw
from bridge.signing_io import SigningShell
from bridge.stalls import StallGuard
from bridge.tracking_io import TrackingShell

Setpoint = tuple[NDArray[np.float64], float]  # velocity NED (m/s), yaw (rad)


#: How often a far peer's report is read (simulation seconds; at most a quarter of the
#: peer timeout, so that a far peer is never forgotten for it).
FAR_PEER_EVERY_S = 0.5


class ControlPath:
    """One vehicle's receive-to-setpoint path, and the parts it owns: the link, the
    vehicle state, the peer table and exchange, the tracking shell and the setpoint law."""

    def __init__(
        self,
        cfg: BridgeConfig,
        clock: Callable[[], float] | None,
        authority: Authority,
        rec: Recorder,
    ) -> None:
        self.cfg = cfg
        # The autopilot-paced clock unless a test passes its own.
        self.rate_clock: MonotonicRateClock | None = None
        if clock is None:
            self.rate_clock = MonotonicRateClock(cfg.time_scale)
            clock = self.rate_clock
        self.now: Callable[[], float] = clock
        self.boot_clock = BootClock()
        self.authority = authority
        self.rec = rec
        self.wake = asyncio.Event()  # the tick loop's: something worth acting on came
        self.tick_due_at_s = -math.inf  # when the tick loop wants to run next (its clock)
        # A step wakes the tick this early (half a position period): the sample that
        # would come just after the tick's instant is then the one it rides on.
        self._tick_early_s = 0.5 / cfg.position_rate_hz
        self.spec = parse_url(cfg.connect)
        self.link: UdpLink | TcpLink | SerialLink = open_link(
            self.spec, self.on_link_data, self.on_link_batch
        )
        self._rx_codecs: dict[tuple[str, int], MavlinkCodec] = {}
        # Signing and the link lock (bridge/signing_io.py, docs/bridge.md "Signing").
        self.signing = SigningShell(cfg.signing_key, self.link, self.event)
        self.tx = self._tx_codec(245)  # our identity until we know the autopilot's system
        self.sysid: int | None = None
        self.state = AutopilotState(
            # Faster than twice the speed limit (and the drift it may cancel): a jump.
            PositionRate(max_speed_m_s=2.0 * cfg.mission.max_speed_m_s + cfg.drift_limit_m_s)
            if cfg.drift_source == "position"
            else None
        )
        self.frame: MissionFrame | None = None
        self.target_ne_m = np.zeros(2)
        self.peers = PeerTable(cfg.peer_timeout_s, obstacle_memory_s=cfg.obstacle_memory_s)
        # Range-only tracking (bridge/tracking_io.py); None: the target is known.
        self.tracking = TrackingShell(cfg, self.wake.set) if cfg.estimate else None
        self.exchange = PeerExchange(
            self.on_peer,
            cfg.peer_listen,
            cfg.peers,
            cfg.peer_broadcast_port,
            cfg.peer_broadcast_addr,
            label=cfg.log_name,
            on_range=self.tracking.on_peer_message if self.tracking is not None else None,
            signing=self.signing.peers,
        )
        self._peer_sent_tb_ms: int | None = None  # the fix last reported to the peers
        # The setpoint: NF step, shaping, drift compensation, limits (bridge/setpoint_law.py).
        self.law = SetpointLaw(cfg)
        # Our own stalls, and what we may do after one (bridge/stalls.py).
        self.stall = StallGuard(time.monotonic())
        self._control_due = False  # an own position arrived in the batch being read
        self._drops_told_at_s = -math.inf
        self._step_at_s: float | None = None  # the instant of the setpoint being computed
        self.last_step: NFStep | None = None
        self.last_setpoint: Setpoint | None = None
        self.last_sent_at_s = -math.inf
        self.setpoints_sent = 0
        self.dispatcher = Dispatcher(cfg.log_name)
        d = self.dispatcher
        d.on("HEARTBEAT", self.on_heartbeat)
        d.on("GLOBAL_POSITION_INT", self.on_position)
        d.on("EKF_STATUS_REPORT", self.state.ekf_status)
        d.on("SYSTEM_TIME", self._on_system_time)
        if self.tracking is not None and cfg.range_source == "autopilot":
            d.on("DISTANCE_SENSOR", self.tracking.on_range_message)
        d.on("STATUSTEXT", self._on_statustext)

    def _tx_codec(self, sysid: int) -> MavlinkCodec:
        return self.signing.codec(sysid, MAV_COMP_ID_ONBOARD_COMPUTER)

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
        return self.rate_clock.rate if self.rate_clock is not None else self.cfg.time_scale

    def _stamp(self, msg: Any) -> None:
        tb = getattr(msg, "time_boot_ms", None)
        if tb is None:
            return
        if self.rate_clock is not None:
            self.rate_clock.observe(int(tb) / 1000.0)
        if self.boot_clock.observe(int(tb), self.now()):
            self.event("warning", "autopilot clock went back (rebooted?): log time restarts")

    def event(self, level: str, text: str) -> None:
        self.rec.event(self.sim_time_s(), level, text)

    # -- receive ----------------------------------------------------------------------------
    def on_link_data(self, data: bytes, addr: tuple[str, int]) -> None:
        """One datagram (or stream chunk) from the autopilot link."""
        codec = self._rx_codecs.get(addr)
        if codec is None:
            codec = self.signing.codec(255, 0, datagram=not self.link.is_stream)
            self._rx_codecs[addr] = codec
        # Only what a handler or a waiter reads is decoded; the log keeps every byte.
        msgs = codec.parse_buffer(data, wanted=self.dispatcher.wanted)
        self.rec.mavlink(self.sim_time_s(), "in", data)
        for msg in msgs:
            src = msg.get_srcSystem()
            if self.sysid is not None:
                if src != self.sysid:
                    continue
                self.state.heard(self.now())  # any message it reads proves the link
            self.dispatcher.dispatch(msg)
            if src == self.sysid and msg.get_srcComponent() == 1:
                self.signing.heard_autopilot(msg, addr, self.spec.kind == "udpin")

    def on_heartbeat(self, msg: Any) -> None:
        if not is_vehicle_heartbeat(msg):
            return
        if self.sysid is None:
            self._identify(msg.get_srcSystem())
        if self.state.heartbeat(msg, self.now()) and self.authority.machine.autopilot is not None:
            self.rec.log.info("HEARTBEAT: mode %s armed=%s", self.mode_name(), self.state.armed)
        if isinstance(self.link, UdpLink):
            self.stall.heard_heartbeat(self.link.drains)
        self.wake.set()

    def _identify(self, sysid: int) -> None:
        """The first vehicle HEARTBEAT names the system this bridge flies."""
        self.sysid = sysid
        self.rec.identify(sysid)
        self.tx = self._tx_codec(sysid)
        self.peers.set_own_sysid(sysid)
        self.exchange.set_identity(sysid)

    def on_position(self, msg: Any) -> None:
        """GLOBAL_POSITION_INT: the own state; the step waits for the end of the batch."""
        if not has_fix(msg):
            return
        now = self.now()
        self._stamp(msg)
        frame = self.frame if self.frame is not None else self._make_frame(home_alt_m(msg))
        ned = self.state.position(msg, now, frame)
        if self.tracking is not None and self.sysid is not None:
            if self.tracking.tracker is None:
                self.tracking.start(self.sysid, self.target_ne_m, self.exchange, self.rec.writer)
            self.tracking.on_position(int(msg.time_boot_ms), ned)
            self.tracking.update(self.sim_time_s())
        self.rec.vehicle_state(
            self.sim_time_s(), north_m=ned[0], east_m=ned[1], down_m=ned[2],
            vn_m_s=msg.vx / 100.0, ve_m_s=msg.vy / 100.0, vd_m_s=msg.vz / 100.0,
            lat_deg=msg.lat * 1e-7, lon_deg=msg.lon * 1e-7, alt_m=msg.alt / 1000.0,
            mode=self.mode_name() or "", armed=self.state.armed,
            phase=self.authority.machine.phase.value,
        )  # fmt: skip
        self._control_due = True  # once the whole batch is read (on_link_batch)

    def on_peer(self, msg: Any, age_wall_s: float = 0.0) -> None:
        """A peer's GLOBAL_POSITION_INT, received ``age_wall_s`` ago (from
        :meth:`bridge.peer_net.PeerExchange.drain`)."""
        if self.frame is None or not has_fix(msg):
            return
        ned = self.frame.to_ned_m(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt / 1000.0)
        ev = self.peers.update(
            PeerState(
                sysid=msg.get_srcSystem(),
                ne_m=ned[:2],
                alt_m=msg.alt / 1000.0,
                vel_ned_m_s=np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64) / 100.0,
                time_boot_ms=int(msg.time_boot_ms),
                heard_at_s=self.now() - age_wall_s * self.time_rate(),
            )
        )
        if ev is not None:
            self.event("info", f"peer {ev.sysid} joined: team of {ev.n_team}")

    def on_link_batch(self, dropped: int) -> None:
        """After everything one read brought: judge a stall, then one guidance step on the
        newest own position. Never on a sample older than the rest of the backlog: after
        a stall, the oldest datagrams come first, and acting on each in turn would command
        from what was true before the stall (a mode the firmware has since left)."""
        wall = time.monotonic()
        self.stall.begin(wall)  # what this read decides dates from here
        self.check_stall(wall)
        link = self.link
        if dropped and self.sysid is not None and isinstance(link, UdpLink):
            self._dropped(link)
        if not self.stall.read(getattr(link, "drained", True)):
            return  # more of the backlog queued: act once it is all read
        if self._control_due:
            self._control_due = False
            self.control(self.now())
            self._report_to_peers(self.state.gpi)

    # -- compute ----------------------------------------------------------------------------
    def control(self, now: float) -> None:
        """One guidance step per own position sample, on the peer reports queued since
        the last."""
        self.exchange.drain()
        self.authority.evaluate(now, self.state, self.target_ne_m, self.stall)
        if self.authority.fatal is not None:
            self.wake.set()
        sp = self.compute(now)
        if sp is not None:
            self.send_setpoint(now, *sp)
        self._read_far_peers(now)
        if now >= self.tick_due_at_s - self._tick_early_s:
            self.wake.set()  # the tick's work in this wake-up, not in one of its own

    def compute(self, now: float) -> Setpoint | None:
        """The setpoint to send now, or None to send nothing."""
        law, own, target = self.law, self.state.own_ne_m, self.target_ne_m
        kind = self.authority.setpoint_kind()
        if kind is SetpointKind.NONE:
            law.reset()
            return None
        if not self.stall.mode_known:
            return None  # the mode is not known afresh yet
        if (
            kind is SetpointKind.ZERO
            or self.authority.safety.verdict is Verdict.STALE
            or own is None
        ):
            return law.hover(own, target)
        if kind is SetpointKind.CLIMB:
            return law.climb(own, self.state.rel_alt_m, target)
        nb = self.peers.positions_ne_m(now)
        obstacles, obstacle_ids = self.peers.obstacles(now)
        target, feed_forward = self._guidance_target()
        t = self.sim_time_s()
        sp = law.guidance(
            GuidanceInputs(
                t, own, self.state.rel_alt_m, nb, obstacles, target, feed_forward,
                self.state.measured_velocity(),
            )
        )  # fmt: skip
        if sp.team_warning is not None:
            self.event("warning", sp.team_warning)
        self.last_step = sp.step
        self._step_at_s = t
        self.rec.guidance(
            t, sp.step, own_ne_m=own, neighbours_ne_m=nb, target_ne_m=target,
            neighbour_ids=[p.sysid for p in self.peers.members()],
            obstacles_ne_m=obstacles, obstacle_ids=obstacle_ids,
        )  # fmt: skip
        return sp.vel_ned_m_s, sp.yaw_rad

    def _read_far_peers(self, now: float) -> None:
        """Peers beyond the law's reach (``shaping.reach_m``) with a margin for what they
        and we can fly until their next report is read: of those, one report in
        ``FAR_PEER_EVERY_S`` is decoded (``PeerExchange.read_far_peers``). In a team of 64
        on its circle most peers are that far, and decoding their reports was much of a
        bridge's cost (docs/benchmarks.md, "Far peers")."""
        own = self.state.own_ne_m
        every_s = min(FAR_PEER_EVERY_S, self.cfg.peer_timeout_s / 4.0)
        far: list[int] = []
        if own is not None:
            m = self.cfg.mission
            # Two reports may go missing: 2 x every_s at up to v_max each way, and delta_1.
            margin = 4.0 * m.max_speed_m_s * every_s + m.collision_radius_m
            far = self.peers.beyond(own, reach_m(len(self.peers) + 1, m) + margin, now)
        self.exchange.read_far_peers(far, every_s / self.time_rate())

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

    # -- send -------------------------------------------------------------------------------
    def send_setpoint(self, now: float, vel_ned_m_s: NDArray[np.float64], yaw_rad: float) -> None:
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
        self.authority.machine.on_setpoint_sent(now)
        self.rec.setpoint(t, vel_ned_m_s, yaw_rad)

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
        if sent and not secret:
            self.rec.mavlink(self.sim_time_s(), "out", data)
        return True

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

    def resend(self, now: float) -> None:
        """No own position came for a resend period: keep the stream alive (the tick
        loop's call)."""
        if not self.stall.mode_known:
            return
        kind = self.authority.setpoint_kind()
        sp: Setpoint | None = None
        if kind is SetpointKind.GUIDANCE and self.authority.safety.verdict is Verdict.OK:
            sp = self.last_setpoint  # no new sample: re-send the last command
        if sp is None and kind is not SetpointKind.NONE:
            sp = self.compute(now)
        if sp is not None:
            self.send_setpoint(now, *sp)

    # -- beside the path --------------------------------------------------------------------
    def mode_name(self) -> str | None:
        return self.state.mode_name(self.authority.machine.autopilot)

    def check_stall(self, wall_s: float) -> None:
        late_s = self.stall.judge(wall_s, self.now(), self.time_rate())
        if late_s is not None:
            # Nothing we send goes out meanwhile: worth knowing when a watchdog trips.
            self.event("warning", f"event loop stalled for {late_s:.2f} s wall (CPU?)")

    def _dropped(self, link: UdpLink) -> None:
        """The kernel dropped datagrams while we stalled: the newest, so the mode we know
        may be stale."""
        now = self.now()
        held = self.stall.stalled_recently(now)
        if held:
            self.stall.hold_until_drain(link.drains, link.drained)
        if now - self._drops_told_at_s >= 1.0:  # a flood: one line a second
            self._drops_told_at_s = now
            self.event(
                "warning",
                f"autopilot link: receive buffer full, {link.dropped} datagrams dropped "
                "by the kernel in all" + ("; no setpoints until a fresh HEARTBEAT" if held else ""),
            )

    def _make_frame(self, home_alt_m: float) -> MissionFrame:
        """The mission frame, on the first fix: at ``--origin``, or at the target on the
        ground of the vehicle's home."""
        cfg = self.cfg
        if cfg.origin_lla is not None:
            frame = MissionFrame(*cfg.origin_lla)
        else:
            frame = MissionFrame(cfg.target_lat_deg, cfg.target_lon_deg, home_alt_m)
        self.frame = frame
        self.target_ne_m = frame.to_ne_m(cfg.target_lat_deg, cfg.target_lon_deg)
        self.event(
            "info",
            f"mission frame origin {frame.lat0_deg:.7f},{frame.lon0_deg:.7f},"
            f"{frame.alt0_m:.2f}; target at N {self.target_ne_m[0]:.1f} "
            f"E {self.target_ne_m[1]:.1f} m",
        )
        self.rec.target(self.sim_time_s(), self.target_ne_m)
        return frame

    def _on_statustext(self, msg: Any) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        level = "warning" if int(msg.severity) <= 4 else "info"
        self.event(level, f"autopilot: {text.rstrip(chr(0))}")

    def _on_system_time(self, msg: Any) -> None:
        self._stamp(msg)
        if self.tracking is not None:
            self.tracking.on_system_time(msg)
