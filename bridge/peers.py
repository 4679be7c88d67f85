"""Peer table: which team members were heard recently, and where they are (pure).

A peer is keyed by its MAVLink system id (the vehicle's). An entry older than
``timeout_s`` leaves the neighbour set, so the spacing parameter follows the team that is
actually there. Time is passed in (``now_s``, the daemon's clock); nothing here reads one.

A peer that falls silent has not necessarily gone: its bridge may have died while its
vehicle holds position (the autopilot's offboard-loss failsafe). So a lost peer stays an
*obstacle* for ``obstacle_memory_s`` (default: for the rest of the flight); it is avoided
but no longer counted in the spacing. Forgetting it at once let a re-spacing team fly
through the silent vehicle (docs/bridge.md, "Peers"). A vehicle whose bridge stops
flies its last setpoint until the firmware's offboard timeout (PX4 COM_OF_LOSS_T, 1 s by
default; ArduPilot GUID_TIMEOUT, 3 s), then stops; a vehicle that lost only its link
stops at once. So a lost peer is avoided along the whole path it may be on: from its last
report along its last velocity for up to ``COAST_MAX_S`` (``PeerTable.obstacles``).
Measured with ``nf-sitl vanish --coast --carry``: holding it at its last report let the
team fly into a vehicle that flew on; carrying it to one point let it fly into one that
stopped; the path avoids both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# A datagram whose time_boot_ms is older than the newest one by less than this is a
# reordered duplicate; further back it is a peer that rebooted, which we accept.
REORDER_WINDOW_MS = 5000
# Peer positions are carried forward with their velocity by at most this much: on a
# 40 % lossy peer network 9 reports in a row go missing now and then. Carried for 1 s
# at 5 m/s under the shaped law's 1.5 m/s^2 a report is at most 0.75 m off, held it is 5 m.
EXTRAPOLATE_MAX_S = 1.0
# A lost peer is avoided along the path it may have flown since its last report: its
# last velocity for up to this long (the longer of the firmwares' offboard timeouts:
# ArduPilot's GUID_TIMEOUT 3 s; PX4's COM_OF_LOSS_T 1 s), as points this far apart.
COAST_MAX_S = 3.0
OBSTACLE_STEP_M = 2.0


@dataclass(frozen=True)
class PeerState:
    """What one peer last told us, in the mission frame."""

    sysid: int
    ne_m: NDArray[np.float64]
    alt_m: float
    vel_ned_m_s: NDArray[np.float64]
    time_boot_ms: int
    heard_at_s: float


@dataclass(frozen=True)
class PeerEvent:
    kind: str  # "joined" | "left" (now an obstacle) | "forgotten" (no longer avoided)
    sysid: int
    n_team: int


class PeerTable:
    """Neighbours heard within ``timeout_s``; the own system id is never a neighbour.

    Lost peers are kept as obstacles for ``obstacle_memory_s`` after they were last heard
    (``math.inf``: for good; 0: forgotten at once).
    """

    def __init__(
        self, timeout_s: float, own_sysid: int | None = None, obstacle_memory_s: float = math.inf
    ) -> None:
        if timeout_s <= 0:
            raise ValueError("timeout_s must be > 0")
        if not obstacle_memory_s >= 0:
            raise ValueError("obstacle_memory_s must be >= 0")
        self.timeout_s = timeout_s
        self.obstacle_memory_s = obstacle_memory_s
        self.own_sysid = own_sysid
        self._peers: dict[int, PeerState] = {}
        self._lost: dict[int, PeerState] = {}

    def update(self, state: PeerState) -> PeerEvent | None:
        """Record a report; returns a ``joined`` event for a new (or returning) peer."""
        if state.sysid == self.own_sysid:
            return None
        old = self._peers.get(state.sysid) or self._lost.get(state.sysid)
        if old is not None and 0 < old.time_boot_ms - state.time_boot_ms < REORDER_WINDOW_MS:
            return None
        self._lost.pop(state.sysid, None)
        is_new = state.sysid not in self._peers
        self._peers[state.sysid] = state
        if is_new:
            return PeerEvent("joined", state.sysid, len(self._peers) + 1)
        return None

    def expire(self, now_s: float) -> list[PeerEvent]:
        """Move peers not heard within the timeout to the obstacles (``left``), and drop
        obstacles older than the memory (``forgotten``); events in system-id order."""
        events = []
        gone = [s for s, p in self._peers.items() if now_s - p.heard_at_s > self.timeout_s]
        for sysid in sorted(gone):
            self._lost[sysid] = self._peers.pop(sysid)
            events.append(PeerEvent("left", sysid, len(self._peers) + 1))
        horizon = self.timeout_s + self.obstacle_memory_s
        stale = [s for s, p in self._lost.items() if now_s - p.heard_at_s > horizon]
        for sysid in sorted(stale):
            del self._lost[sysid]
            events.append(PeerEvent("forgotten", sysid, len(self._peers) + 1))
        return events

    def set_own_sysid(self, sysid: int) -> None:
        self.own_sysid = sysid
        self._peers.pop(sysid, None)
        self._lost.pop(sysid, None)

    def members(self) -> list[PeerState]:
        """Current neighbours, by system id."""
        return [self._peers[s] for s in sorted(self._peers)]

    def lost(self) -> list[PeerState]:
        """Peers that fell silent and are still avoided, by system id."""
        return [self._lost[s] for s in sorted(self._lost)]

    def positions_ne_m(self, now_s: float | None = None) -> NDArray[np.float64]:
        """Neighbour positions, shape (M, 2), M >= 0, ordered by system id.

        With ``now_s`` each is carried forward with its reported velocity from when it
        was heard to now, at most ``EXTRAPOLATE_MAX_S``: a report is up to 1 / peer rate
        old when the guidance uses it (0.1 s at 10 Hz, 0.5 m at 5 m/s), k / peer rate
        when k - 1 reports in a row were lost, plus the network's delay.
        """
        members = self.members()
        q = _stack(members)
        if now_s is None or not members:
            return q
        age = np.array([min(max(now_s - p.heard_at_s, 0.0), EXTRAPOLATE_MAX_S) for p in members])
        vel = np.stack([p.vel_ned_m_s[:2] for p in members]).astype(np.float64)
        return np.asarray(q + vel * age[:, None])

    def beyond(self, own_ne_m: NDArray[np.float64], distance_m: float, now_s: float) -> list[int]:
        """The members farther than ``distance_m`` from ``own_ne_m``, where they are now
        (``positions_ne_m(now_s)``), by system id."""
        members = self.members()
        if not members or not math.isfinite(distance_m):
            return []
        d = np.hypot(*(self.positions_ne_m(now_s) - own_ne_m).T)
        return [p.sysid for p, di in zip(members, d, strict=True) if di > distance_m]

    def obstacles(self, now_s: float | None = None) -> tuple[NDArray[np.float64], list[int]]:
        """The points to avoid the lost peers at, shape (K, 2), and whose each is, by
        system id. Without ``now_s``, each peer's last report. With it, the path the peer
        may have flown since: its last report moved on with its last velocity for the
        time it has been silent, at most ``COAST_MAX_S``, a point every
        ``OBSTACLE_STEP_M`` from the report to the end. Where on that path the vehicle
        is depends on its firmware (it flies its last setpoint until the offboard
        timeout, then stops), so all of it is avoided."""
        points: list[NDArray[np.float64]] = []
        ids: list[int] = []
        for p in self.lost():
            if now_s is None:
                path = p.ne_m[None, :]
            else:
                carried = p.vel_ned_m_s[:2] * min(max(now_s - p.heard_at_s, 0.0), COAST_MAX_S)
                m = math.ceil(float(np.hypot(*carried)) / OBSTACLE_STEP_M) + 1
                path = p.ne_m + np.linspace(0.0, 1.0, m)[:, None] * carried
            points.append(path)
            ids += [p.sysid] * len(path)
        if not points:
            return np.zeros((0, 2), dtype=np.float64), ids
        return np.concatenate(points).astype(np.float64), ids

    def obstacles_ne_m(self, now_s: float | None = None) -> NDArray[np.float64]:
        """The points of :meth:`obstacles` alone."""
        return self.obstacles(now_s)[0]

    def __len__(self) -> int:
        return len(self._peers)


def _stack(states: list[PeerState]) -> NDArray[np.float64]:
    if not states:
        return np.zeros((0, 2), dtype=np.float64)
    return np.stack([p.ne_m for p in states]).astype(np.float64)
