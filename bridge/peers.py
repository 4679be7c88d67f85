"""Peer table: which team members were heard recently, and where they are (pure).

A peer is keyed by its MAVLink system id (the vehicle's). An entry older than
``timeout_s`` leaves the neighbour set, so the spacing parameter follows the team that is
actually there. Time is passed in (``now_s``, the daemon's clock); nothing here reads one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# A datagram whose time_boot_ms is older than the newest one by less than this is a
# reordered duplicate; further back it is a peer that rebooted, which we accept.
REORDER_WINDOW_MS = 5000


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
    kind: str  # "joined" | "left"
    sysid: int
    n_team: int


class PeerTable:
    """Neighbours heard within ``timeout_s``; the own system id is never a neighbour."""

    def __init__(self, timeout_s: float, own_sysid: int | None = None) -> None:
        if timeout_s <= 0:
            raise ValueError("timeout_s must be > 0")
        self.timeout_s = timeout_s
        self.own_sysid = own_sysid
        self._peers: dict[int, PeerState] = {}

    def update(self, state: PeerState) -> PeerEvent | None:
        """Record a report; returns a ``joined`` event for a new (or returning) peer."""
        if state.sysid == self.own_sysid:
            return None
        old = self._peers.get(state.sysid)
        if old is not None and 0 < old.time_boot_ms - state.time_boot_ms < REORDER_WINDOW_MS:
            return None
        self._peers[state.sysid] = state
        if old is None:
            return PeerEvent("joined", state.sysid, len(self._peers) + 1)
        return None

    def expire(self, now_s: float) -> list[PeerEvent]:
        """Drop peers not heard within the timeout; one ``left`` event each."""
        gone = [s for s, p in self._peers.items() if now_s - p.heard_at_s > self.timeout_s]
        events = []
        for sysid in sorted(gone):
            del self._peers[sysid]
            events.append(PeerEvent("left", sysid, len(self._peers) + 1))
        return events

    def set_own_sysid(self, sysid: int) -> None:
        self.own_sysid = sysid
        self._peers.pop(sysid, None)

    def members(self) -> list[PeerState]:
        """Current neighbours, by system id."""
        return [self._peers[s] for s in sorted(self._peers)]

    def positions_ne_m(self) -> NDArray[np.float64]:
        """Neighbour positions, shape (M, 2), M >= 0, ordered by system id."""
        members = self.members()
        if not members:
            return np.zeros((0, 2), dtype=np.float64)
        return np.stack([p.ne_m for p in members]).astype(np.float64)

    def __len__(self) -> int:
        return len(self._peers)
