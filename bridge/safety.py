"""Failsafe rules of the daemon (pure: state in, verdict out, time passed in).

Rules, in order of precedence:

1. Pilot takeover: once the daemon has seen *its* mode (OFFBOARD / GUIDED) confirmed, a
   HEARTBEAT showing another mode, or disarmed, while the link is healthy, means someone
   else took the vehicle. Verdict ``TAKEN_OVER``, latched forever: stop commanding at
   once and never switch back.
2. Link loss: no valid message at all from the autopilot's system (any type, not only
   HEARTBEAT) for ``link_timeout_s`` -> ``LINK_LOST``: stop commanding and let the
   autopilot's own failsafe act. Our own outage counts the same: if the daemon's process
   stalled (SIGSTOP, CPU starvation) and the vehicle shows the firmware's failsafe hold
   within ``link_timeout_s`` after the stall ended, our setpoints stopped reaching it;
   that is a link loss on our side, not a pilot's takeover. Judging by HEARTBEAT alone
   (1 Hz) declared a lossy link dead while its 10 Hz of positions kept arriving: at 20 %
   loss three heartbeats in a row go missing every 2 minutes or so per vehicle.
   QGroundControl judges a vehicle's
   link the same way (any message but RADIO_STATUS restarts its 3.5 s timer). When the
   link returns the verdict waits for a HEARTBEAT newer than the loss (the mode is known
   afresh), then is ``RESUME`` if resuming is configured *and* the vehicle is in the
   daemon's mode or in the firmware's own failsafe hold (what an offboard-loss failsafe
   leaves it in); any other mode then is a pilot's, so ``TAKEN_OVER``. Without resume:
   ``IDLE``, latched.
3. Geofence: own horizontal distance from the target above ``geofence_radius_m`` ->
   ``GEOFENCE``, latched: the daemon runs its end action and stops.
4. Stale own position: the last own GLOBAL_POSITION_INT older than
   ``position_timeout_s`` -> ``STALE``: command zero velocity until a fresh one arrives.

Otherwise ``OK``. Each change of verdict is reported once as an event string.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


class Verdict(enum.Enum):
    OK = "ok"
    STALE = "stale_position"
    LINK_LOST = "link_lost"
    RESUME = "resume"
    IDLE = "idle"
    GEOFENCE = "geofence"
    TAKEN_OVER = "taken_over"


@dataclass(frozen=True)
class SafetyLimits:
    link_timeout_s: float = 3.0
    position_timeout_s: float = 1.0
    geofence_radius_m: float = 1000.0
    resume_after_link_loss: bool = False


@dataclass(frozen=True)
class SafetyInputs:
    """One evaluation's view. ``mode`` is the name the last HEARTBEAT showed (None if
    unknown)."""

    heartbeat_at_s: float | None
    position_at_s: float | None
    mode: str | None
    armed: bool
    own_ne_m: NDArray[np.float64] | None
    target_ne_m: NDArray[np.float64]
    #: the mode this daemon set and saw confirmed; None before that
    our_mode: str | None
    #: the daemon has seen the vehicle armed (after its own arm command)
    armed_by_us: bool
    #: the firmware's failsafe hold mode (accepted on resume)
    failsafe_mode: str
    #: when the daemon's own last stall (nothing sent meanwhile) ended; None if never
    stalled_at_s: float | None = None
    #: the mode the firmware switches to by itself when setpoints stop (None: none)
    offboard_loss_mode: str | None = None
    #: how long that stall was (daemon clock s)
    stall_s: float = 0.0
    #: the last valid message of any type from the autopilot's system (None: only
    #: heartbeats are known, and they alone judge the link)
    link_rx_at_s: float | None = None


@dataclass
class SafetyMonitor:
    limits: SafetyLimits
    verdict: Verdict = Verdict.OK
    events: list[str] = field(default_factory=list)
    _latched: Verdict | None = None
    _link_lost: bool = False
    _our_outage: bool = False  # the last link loss was our own stall
    _lost_at_s: float = -math.inf

    def evaluate(self, now_s: float, x: SafetyInputs) -> Verdict:
        v = self._decide(now_s, x)
        if v is not self.verdict:
            self.events.append(f"{self.verdict.value} -> {v.value}: {self._why(now_s, x, v)}")
            self.verdict = v
        return v

    def acknowledge_resume(self) -> None:
        """The daemon restarted its start-up sequence after a link loss."""
        self._link_lost = self._our_outage = False
        self.verdict = Verdict.OK

    def _decide(self, now_s: float, x: SafetyInputs) -> Verdict:
        if self._latched is not None:
            return self._latched
        heard = _latest(x.heartbeat_at_s, x.link_rx_at_s)
        alive = heard is not None and now_s - heard <= self.limits.link_timeout_s
        if heard is not None and not alive:
            if not self._link_lost:
                self._link_lost, self._lost_at_s = True, now_s
            return Verdict.LINK_LOST
        if (
            not self._link_lost
            and x.our_mode is not None
            and x.offboard_loss_mode is not None
            and x.mode == x.offboard_loss_mode
            and x.mode != x.our_mode
            and x.stalled_at_s is not None
            and 0.0 <= now_s - x.stalled_at_s <= self.limits.link_timeout_s
        ):
            # The HEARTBEAT showing the hold is the news: the mode is known afresh.
            self._link_lost = self._our_outage = True
            self._lost_at_s = x.heartbeat_at_s if x.heartbeat_at_s is not None else now_s
            return Verdict.LINK_LOST
        if self._link_lost:
            if x.heartbeat_at_s is None or x.heartbeat_at_s < self._lost_at_s:
                return Verdict.LINK_LOST  # messages again, but the mode is not known yet
            if not self.limits.resume_after_link_loss:
                self._latched = Verdict.IDLE
                return Verdict.IDLE
            if x.mode in (x.our_mode, x.failsafe_mode) and (x.armed or not x.armed_by_us):
                return Verdict.RESUME
            self._latched = Verdict.TAKEN_OVER
            return Verdict.TAKEN_OVER
        if (
            x.our_mode is not None
            and alive
            and (x.mode != x.our_mode or (x.armed_by_us and not x.armed))
        ):
            self._latched = Verdict.TAKEN_OVER
            return Verdict.TAKEN_OVER
        if x.own_ne_m is not None and x.armed_by_us:
            dist = float(np.hypot(*(x.own_ne_m - x.target_ne_m)))
            if dist > self.limits.geofence_radius_m:
                self._latched = Verdict.GEOFENCE
                return Verdict.GEOFENCE
        if x.position_at_s is None or now_s - x.position_at_s > self.limits.position_timeout_s:
            return Verdict.STALE
        return Verdict.OK

    def _why(self, now_s: float, x: SafetyInputs, v: Verdict) -> str:
        if v is Verdict.TAKEN_OVER and self._our_outage and x.mode == x.offboard_loss_mode:
            return (
                f"after our stall the firmware's failsafe keeps the vehicle in {x.mode}, "
                f"not a mode to resume from (only {x.our_mode} or {x.failsafe_mode}): "
                "left to the firmware; not commanding any more"
            )
        if v is Verdict.TAKEN_OVER:
            hint = ""
            if x.mode == x.failsafe_mode:
                hint = " (the firmware's failsafe mode: did our setpoints stop reaching it?)"
            return (
                f"HEARTBEAT shows mode {x.mode} armed={x.armed}, we set {x.our_mode}: "
                f"someone else has the vehicle{hint}; not commanding any more"
            )
        if v is Verdict.LINK_LOST and self._our_outage:
            return (
                f"this process stalled for {x.stall_s:.1f} s and the firmware's failsafe "
                f"took the vehicle ({x.mode}): our link loss, not a pilot's; stopped commanding"
            )
        if v is Verdict.LINK_LOST:
            heard = _latest(x.heartbeat_at_s, x.link_rx_at_s)
            age = now_s - (now_s if heard is None else heard)
            return f"nothing from the autopilot for {age:.1f} s; stopped commanding"
        if v is Verdict.IDLE:
            return "link back; not resuming (resume_after_link_loss is off)"
        if v is Verdict.RESUME:
            return f"link back in mode {x.mode}; resuming"
        if v is Verdict.GEOFENCE:
            return f"outside the {self.limits.geofence_radius_m:g} m geofence around the target"
        if v is Verdict.STALE:
            since = "never" if x.position_at_s is None else f"{now_s - x.position_at_s:.2f} s old"
            return f"own position {since}; commanding zero velocity"
        return "all clear"


def _latest(*times: float | None) -> float | None:
    known = [t for t in times if t is not None]
    return max(known) if known else None


def limit_velocity(
    vel_ned_m_s: NDArray[np.float64], max_horizontal_m_s: float, max_vertical_m_s: float
) -> NDArray[np.float64]:
    """Clamp the horizontal norm and the vertical magnitude; NaN/inf become zero."""
    v = np.where(np.isfinite(vel_ned_m_s), vel_ned_m_s, 0.0).astype(np.float64)
    h = math.hypot(float(v[0]), float(v[1]))
    if h > max_horizontal_m_s:
        v[:2] *= max_horizontal_m_s / h
    v[2] = min(max(float(v[2]), -max_vertical_m_s), max_vertical_m_s)
    return v


def altitude_hold_vz_m_s(
    rel_alt_m: float, altitude_m: float, gain_1_s: float, max_climb_m_s: float
) -> float:
    """Down velocity (NED, + is down) from a proportional altitude hold, saturated."""
    vz = -gain_1_s * (altitude_m - rel_alt_m)
    return min(max(vz, -max_climb_m_s), max_climb_m_s)
