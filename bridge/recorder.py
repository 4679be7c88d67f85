"""The daemon's flight record: its events and, with ``--log``, its MCAP log.

Every hook here is a no-op without a log, and the per-vehicle ones also before the
vehicle's system id is known (the topics are named by it), so the hot path calls them
unconditionally. Events also go to the text log (with the vehicle in each record) and to
:attr:`Recorder.events`, which the tests and the end summary read.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.config import BridgeConfig
from bridge.errors import ConfigError
from bridge.estimation.team_filter import FilterSpec
from bridge.guidance import NFStep
from bridge.mavlink.autopilots import TYPE_MASK_VELOCITY_YAW

log = logging.getLogger("bridge.daemon")


class _Adapter(logging.LoggerAdapter):  # type: ignore[type-arg,unused-ignore]
    def process(self, msg: Any, kwargs: Any) -> tuple[Any, Any]:
        return f"[{self.extra['vehicle'] if self.extra else '?'}] {msg}", kwargs


def mission_record(cfg: BridgeConfig) -> dict[str, Any]:
    """The log's ``mission`` metadata: the mission, and how this bridge flew it."""
    m = asdict(cfg.mission)
    m.update(
        vehicle_index=cfg.vehicle_index,
        target_lat_deg=cfg.target_lat_deg,
        target_lon_deg=cfg.target_lon_deg,
        altitude_m=cfg.altitude_m,
        connect=cfg.connect,
        end_action=cfg.end_action,
        time_scale=cfg.time_scale,
    )
    if cfg.estimate:
        m.update(
            estimate=True,
            target_prior_sigma_m=cfg.target_prior_sigma_m,
            target_velocity_prior_sigma_m_s=FilterSpec.velocity_prior_sigma_m_s,
            target_model=cfg.target_model,
            range_lag_s=cfg.fusion_lag_s,
        )
    if cfg.origin_lla is not None:
        m.update(
            origin_lat_deg=cfg.origin_lla[0],
            origin_lon_deg=cfg.origin_lla[1],
            origin_alt_m=cfg.origin_lla[2],
        )
    return m


class Recorder:
    """Events and flight-log records of one daemon."""

    def __init__(self, cfg: BridgeConfig) -> None:
        self.cfg = cfg
        self._extra: dict[str, Any] = {"vehicle": cfg.log_name}
        self.log = _Adapter(log, self._extra)
        self.sysid: int | None = None
        #: the MCAP writer (:class:`bridge.flightlog.FlightLogWriter`) once opened
        self.writer: Any = None
        self.events: list[str] = []

    def open(self, start_unix_ns: int | None) -> None:
        """Open ``--log`` (if given). An unwritable path is a :class:`ConfigError`."""
        path = self.cfg.log_path
        if path is None:
            return
        from bridge.flightlog import FlightLogWriter

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = FlightLogWriter(
                path,
                mission=mission_record(self.cfg),
                start_unix_ns=start_unix_ns if start_unix_ns is not None else time.time_ns(),
            )
        except OSError as exc:
            raise ConfigError("--log", str(path), f"cannot write: {exc.strerror or exc}") from None

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def identify(self, sysid: int) -> None:
        """The vehicle's system id is known: name the records by it."""
        self.sysid = sysid
        self._extra["vehicle"] = f"sysid {sysid}"

    @property
    def _vehicle(self) -> Any:
        """The writer, if the per-vehicle topics can be written now."""
        return self.writer if self.sysid is not None else None

    # -- hooks ------------------------------------------------------------------------------
    def event(self, t_s: float, level: str, text: str) -> None:
        self.events.append(text)
        getattr(self.log, "warning" if level in ("warning", "error") else "info")(text)
        if self.writer is not None:
            self.writer.event(t_s, level, self.sysid, text)

    def mavlink(self, t_s: float, direction: str, data: bytes) -> None:
        if (w := self._vehicle) is not None:
            w.mavlink(self.sysid, t_s, direction, data)

    def vehicle_state(self, t_s: float, **fields: Any) -> None:
        if (w := self._vehicle) is not None:
            w.vehicle_state(self.sysid, t_s, **fields)

    def setpoint(self, t_s: float, vel_ned_m_s: NDArray[np.float64], yaw_rad: float) -> None:
        if (w := self._vehicle) is not None:
            w.setpoint(
                self.sysid, t_s, vn_m_s=vel_ned_m_s[0], ve_m_s=vel_ned_m_s[1],
                vd_m_s=vel_ned_m_s[2], yaw_rad=yaw_rad, type_mask=TYPE_MASK_VELOCITY_YAW,
            )  # fmt: skip

    def guidance(self, t_s: float, step: NFStep, **fields: Any) -> None:
        if (w := self._vehicle) is not None:
            w.guidance(self.sysid, t_s, step=step, **fields)

    def target(self, t_s: float, target_ne_m: NDArray[np.float64]) -> None:
        """The known target (not when estimating: then the truth is not the bridge's)."""
        cfg = self.cfg
        if self.writer is not None and not cfg.estimate:
            self.writer.target(
                t_s, target_ne_m[0], target_ne_m[1], cfg.mission.radius_m,
                lat_deg=cfg.target_lat_deg, lon_deg=cfg.target_lon_deg,
            )  # fmt: skip
