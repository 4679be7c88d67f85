"""The daemon's tracking shell: ranges in (autopilot link or ``--range-source``), reports
to and from the peers, the estimate out to guidance and the log.

The pure part is :class:`bridge.tracking.OnboardTracker`; this module only decodes,
sends and logs. It starts once the daemon knows its system id and mission frame.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.config import BridgeConfig
from bridge.estimation.ekf import motion_model
from bridge.estimation.team_filter import FilterSpec
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.link import UdpLink, parse_url
from bridge.mavlink.ranges import decode_range, decode_report, encode_report
from bridge.peer_net import PeerExchange
from bridge.tracking import Estimate, OnboardTracker, Placed, peer_report

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


class TrackingShell:
    """One bridge's tracking I/O around an :class:`OnboardTracker`."""

    def __init__(self, cfg: BridgeConfig, on_data: Callable[[], None]) -> None:
        self.cfg = cfg
        self.tracker: OnboardTracker | None = None
        self.sysid: int | None = None
        self._exchange: PeerExchange | None = None
        self._flog: Any = None
        self._wake = on_data
        self._source: UdpLink | None = None
        self._codec = MavlinkCodec(255, 0)
        self.ranges_own = 0
        self.ranges_peer = 0
        self.last: Estimate | None = None

    @property
    def moving(self) -> bool:
        return self.cfg.target_model != "static"

    def start(self, sysid: int, prior_ne_m: Array, exchange: PeerExchange, flog: Any) -> None:
        spec = FilterSpec(self.cfg.target_prior_sigma_m, motion_model(self.cfg.target_model))
        self.tracker = OnboardTracker(
            sysid, spec, self.cfg.mission, prior_ne_m, self.cfg.fusion_lag_s
        )
        self.sysid, self._exchange, self._flog = sysid, exchange, flog

    async def open(self) -> None:
        if self.cfg.range_source != "autopilot":
            self._source = UdpLink(parse_url(self.cfg.range_source), self._on_source_data)
            await self._source.start()

    async def close(self) -> None:
        if self._source is not None:
            await self._source.close()

    # -- inputs -----------------------------------------------------------------------------
    def _on_source_data(self, data: bytes, addr: tuple[str, int]) -> None:
        for msg in self._codec.parse_buffer(data):
            self.on_range_message(msg)

    def on_system_time(self, msg: Any) -> None:
        if self.tracker is not None:
            self.tracker.on_system_time(int(msg.time_unix_usec), int(msg.time_boot_ms))

    def on_position(self, time_boot_ms: int, ned_m: Array) -> None:
        if self.tracker is not None:
            for placed in self.tracker.on_position(time_boot_ms / 1000.0, ned_m):
                self._emit(placed)  # ranges that waited for this position

    def on_range_message(self, msg: Any, sim_time_s: float | None = None) -> None:
        """An own DISTANCE_SENSOR: place it, fuse it later, tell the peers, log it."""
        reading = decode_range(msg)
        if reading is None or self.tracker is None:
            return
        done = self.tracker.on_own_range(reading)
        if done is not None:
            self._emit(done)

    def _emit(self, placed: Placed) -> None:
        """An own range placed: tell the peers, log it (the tracker fuses it)."""
        report, team_us = placed.report, placed.team_us
        self.ranges_own += 1
        if self._exchange is not None:
            self._exchange.send_message(
                lambda mav: encode_report(
                    mav, team_us, report.range_m, report.variance_m2, report.vehicle_ned_m
                )
            )
        if self._flog is not None and self.sysid is not None:
            n, e, d = report.vehicle_ned_m
            self._flog.range(
                placed.time_boot_s, self.sysid, range_m=report.range_m,
                variance_m2=report.variance_m2, north_m=n, east_m=e, down_m=d,
            )  # fmt: skip
        self._wake()

    def on_peer_message(self, msg: Any) -> None:
        pr = decode_report(msg)
        if pr is None or self.tracker is None or pr.sysid == self.sysid:
            return
        report = peer_report(pr.sysid, pr.team_us, pr.range_m, pr.variance_m2, pr.vehicle_ned_m)
        if self.tracker.on_peer_report(report):
            self.ranges_peer += 1

    def summary(self) -> str:
        """What the tracking took in and dropped, for the event log at the end."""
        tr = self.tracker
        if tr is None:
            return "tracking: never started (no own position with a known system id)"
        x = tr.exchange
        fused = 0 if tr.filter is None else tr.filter.fused
        return (
            f"tracking: {self.ranges_own} own and {self.ranges_peer} peer ranges, "
            f"{fused} fused ({x.late_fused} late, fused on arrival); dropped {x.late} late, "
            f"{x.duplicates} duplicate, "
            f"{tr.no_clock} without the team clock, {tr.no_position} without a position"
        )

    # -- output -----------------------------------------------------------------------------
    def update(self, time_boot_s: float) -> None:
        """Fuse what is due and log the estimate: once per own position sample, in every
        phase (guidance only reads the result, ``target``)."""
        tr = self.tracker
        now = None if tr is None else tr.now_s(time_boot_s)
        if tr is None or now is None:
            return
        if tr.update(now) and self._flog is not None and self.sysid is not None:
            est = tr.estimate()
            assert est is not None
            # Logged at the filter's own time (now - lag), on the autopilot's clock.
            at = time_boot_s - (now - est.t_s)
            self._flog.target_estimate(
                at, self.sysid, north_m=float(est.position_ne_m[0]),
                east_m=float(est.position_ne_m[1]), vn_m_s=float(est.velocity_ne_m_s[0]),
                ve_m_s=float(est.velocity_ne_m_s[1]),
                cov_ne_m2=[float(x) for x in est.cov_ne_m2.reshape(4)],
            )  # fmt: skip

    def target(self, time_boot_s: float) -> Estimate | None:
        """The estimate carried to now (None before the first range: fly on the prior)."""
        tr = self.tracker
        now = None if tr is None else tr.now_s(time_boot_s)
        if tr is None or now is None:
            return None
        self.last = tr.estimate(now)
        return self.last
