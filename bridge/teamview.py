"""A team seen from a ground station: a pure state machine over GCS telemetry.

Fed with decoded HEARTBEAT and GLOBAL_POSITION_INT fields and the time they carry
(simulation time from ``time_boot_ms`` in the harness, wall time in ``bridge.watch``);
says when the mission criteria (guidance.md Sec. 5, the sweep's success rule) have held
for the settle time. Uses the one metrics implementation. ``nf-sitl fly`` and
``python -m bridge.watch`` both judge with it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.frames import MissionFrame
from bridge.guidance import MissionConfig
from bridge.guidance.fisher import eta_d
from bridge.guidance.metrics import (
    min_pair_distance_m,
    mission_met,
    radial_error,
    spacing_error_deg,
)
from bridge.mavlink.autopilots import autopilot_for_heartbeat, is_armed

Array = NDArray[np.float64]

#: The messages a team view reads: HEARTBEAT (0) and GLOBAL_POSITION_INT (33).
TRACKED_MSGIDS = frozenset({0, 33})


@dataclass
class VehicleView:
    sysid: int
    ned_m: Array
    sim_time_s: float
    rel_alt_m: float = 0.0
    mode: str | None = None
    armed: bool = False


@dataclass(frozen=True)
class Status:
    """One evaluation of the team's state (None where not enough vehicles are seen)."""

    sim_time_s: float
    seen: int
    airborne: int
    eta_d: float | None
    radial_error: float | None
    spacing_error_deg: float | None
    min_distance_m: float | None
    ok: bool
    held_s: float
    modes: dict[int, str | None]


@dataclass
class FlightTracker:
    """Latest position per vehicle, the running minimum distance, the criteria clock."""

    n: int  # expected team size; 0 = judge whoever is heard (at least 2)
    frame: MissionFrame
    target_ne_m: Array
    cfg: MissionConfig
    altitude_m: float
    settle_s: float
    require_airborne: bool = True  # armed and above half the mission altitude
    stale_after_s: float = math.inf  # forget a vehicle not heard for this long
    # A moving target: its position at a simulated time (judged about it, not target_ne_m).
    target_at: Callable[[float], Array] | None = None
    vehicles: dict[int, VehicleView] = field(default_factory=dict)
    min_distance_seen_m: float = float("inf")
    _ok_since: float | None = None
    sim_time_s: float = 0.0

    def on_position(
        self, sysid: int, sim_time_s: float, lat: float, lon: float, alt: float, rel_alt_m: float
    ) -> None:
        """A GLOBAL_POSITION_INT: degrees, metres AMSL, metres above home."""
        ned = self.frame.to_ned_m(lat, lon, alt)
        v = self.vehicles.get(sysid)
        if v is None:
            self.vehicles[sysid] = VehicleView(sysid, ned, sim_time_s, rel_alt_m)
        else:
            v.ned_m, v.sim_time_s, v.rel_alt_m = ned, sim_time_s, rel_alt_m
        self.sim_time_s = max(self.sim_time_s, sim_time_s)
        if len(self.vehicles) >= 2:
            q = np.stack([x.ned_m[:2] for x in self.vehicles.values()])
            self.min_distance_seen_m = min(self.min_distance_seen_m, float(min_pair_distance_m(q)))

    def on_message(self, msg: Any, time_s: float | None = None) -> None:
        """Feed one decoded MAVLink message (others are ignored).

        GLOBAL_POSITION_INT is stamped with ``time_s``, or with its own time_boot_ms
        when None; one without a fix (lat = lon = 0) is skipped. HEARTBEAT counts only
        from the autopilot (component 1).
        """
        kind = msg.get_type()
        sysid = msg.get_srcSystem()
        if kind == "GLOBAL_POSITION_INT" and (msg.lat or msg.lon):
            self.on_position(
                sysid,
                msg.time_boot_ms / 1000.0 if time_s is None else time_s,
                msg.lat * 1e-7,
                msg.lon * 1e-7,
                msg.alt / 1000.0,
                msg.relative_alt / 1000.0,
            )
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            ap = autopilot_for_heartbeat(msg.autopilot)
            mode = ap.heartbeat_mode(msg) if ap is not None else None
            self.on_heartbeat(sysid, mode, is_armed(msg.base_mode))

    def advance(self, now_s: float) -> None:
        """Move the clock without a sample (so silent vehicles go stale)."""
        self.sim_time_s = max(self.sim_time_s, now_s)

    def on_heartbeat(self, sysid: int, mode: str | None, armed: bool) -> None:
        v = self.vehicles.get(sysid)
        if v is not None:
            v.mode, v.armed = mode, armed

    def evaluate(self) -> Status:
        vs = sorted(
            (
                v
                for v in self.vehicles.values()
                if self.sim_time_s - v.sim_time_s <= self.stale_after_s
            ),
            key=lambda v: v.sysid,
        )
        modes = {v.sysid: v.mode for v in vs}
        airborne = sum(1 for v in vs if v.armed and v.rel_alt_m > 0.5 * self.altitude_m)
        if len(vs) < max(self.n, 2 if self.n == 0 else 1):
            self._ok_since = None
            return Status(
                self.sim_time_s, len(vs), airborne, None, None, None, None, False, 0.0, modes
            )
        q = np.stack([v.ned_m[:2] for v in vs])
        x = self.target_ne_m if self.target_at is None else self.target_at(self.sim_time_s)
        eta = float(eta_d(q, x, self.cfg))
        rad = float(radial_error(q, x, self.cfg))
        sp = float(spacing_error_deg(q, x))
        mind = float(min_pair_distance_m(q)) if len(vs) > 1 else float("inf")
        collided = self.min_distance_seen_m < self.cfg.collision_radius_m
        ok = (airborne == len(vs) or not self.require_airborne) and mission_met(
            eta, rad, sp, collided=collided
        )
        if ok and self._ok_since is None:
            self._ok_since = self.sim_time_s
        elif not ok:
            self._ok_since = None
        held = 0.0 if self._ok_since is None else self.sim_time_s - self._ok_since
        return Status(self.sim_time_s, len(vs), airborne, eta, rad, sp, mind, ok, held, modes)

    def done(self, status: Status) -> bool:
        return status.ok and status.held_s >= self.settle_s
