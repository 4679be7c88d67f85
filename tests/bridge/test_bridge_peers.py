"""Peer table: timeout, own id, reordering (hand-advanced clock)."""

from __future__ import annotations

import numpy as np

from bridge.peers import PeerState, PeerTable


def report(sysid: int, t_s: float, tb_ms: int = 0, n: float = 0.0) -> PeerState:
    return PeerState(sysid, np.array([n, 0.0]), 10.0, np.zeros(3), tb_ms, t_s)


def test_join_timeout_and_rejoin() -> None:
    table = PeerTable(timeout_s=2.0, own_sysid=1)
    ev = table.update(report(2, 0.0))
    assert ev is not None and ev.kind == "joined" and ev.n_team == 2
    assert table.update(report(3, 0.5)) is not None
    assert table.update(report(2, 1.0, 100)) is None  # known peer: no event
    assert table.expire(2.4) == []
    left = table.expire(2.6)  # 3 heard at 0.5 -> gone; 2 heard at 1.0 -> stays
    assert [(e.kind, e.sysid, e.n_team) for e in left] == [("left", 3, 2)]
    assert [p.sysid for p in table.members()] == [2]
    assert table.positions_ne_m().shape == (1, 2)
    assert table.update(report(3, 4.0)) is not None  # appears again


def test_own_reports_are_ignored() -> None:
    table = PeerTable(timeout_s=2.0, own_sysid=4)
    assert table.update(report(4, 0.0)) is None
    assert len(table) == 0 and table.positions_ne_m().shape == (0, 2)
    table.update(report(5, 0.0))
    table.set_own_sysid(5)
    assert len(table) == 0


def test_reordered_datagram_is_dropped_but_reboot_is_not() -> None:
    table = PeerTable(timeout_s=2.0)
    table.update(report(2, 0.0, tb_ms=10_000, n=1.0))
    table.update(report(2, 0.1, tb_ms=9_900, n=2.0))  # late duplicate
    assert table.members()[0].ne_m[0] == 1.0
    table.update(report(2, 0.2, tb_ms=100, n=3.0))  # peer rebooted
    assert table.members()[0].ne_m[0] == 3.0
