"""Peer table: timeout, own id, reordering, silent peers kept as obstacles (hand-advanced
clock)."""

from __future__ import annotations

import numpy as np

from bridge.peers import COAST_MAX_S, OBSTACLE_STEP_M, PeerState, PeerTable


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


def test_a_silent_peer_stays_an_obstacle_until_heard_again() -> None:
    table = PeerTable(timeout_s=2.0, own_sysid=1)
    table.update(report(2, 0.0, n=7.0))
    table.update(report(3, 0.0, n=9.0))
    table.update(report(3, 1.5, 1500, n=9.5))
    assert [e.kind for e in table.expire(2.5)] == ["left"]  # 2 is silent
    assert [p.sysid for p in table.members()] == [3]  # not in the spacing any more
    assert table.obstacles_ne_m().tolist() == [[7.0, 0.0]]  # but avoided where last heard
    table.update(report(3, 1e6, 9000, n=9.5))
    assert table.expire(1e6) == []  # no memory limit by default...
    assert [p.sysid for p in table.lost()] == [2]  # ...so it is never forgotten
    assert table.update(report(2, 1e6 + 1, 100, n=8.0)) is not None  # back: a member again
    assert table.obstacles_ne_m().shape == (0, 2)
    assert [p.sysid for p in table.members()] == [2, 3]


def test_obstacle_memory_forgets_after_its_time() -> None:
    table = PeerTable(timeout_s=2.0, own_sysid=1, obstacle_memory_s=10.0)
    table.update(report(2, 0.0))
    assert [e.kind for e in table.expire(2.1)] == ["left"]
    assert table.expire(11.9) == []  # 2 s timeout + 10 s memory after it was last heard
    ev = table.expire(12.1)
    assert [(e.kind, e.sysid, e.n_team) for e in ev] == [("forgotten", 2, 1)]
    assert table.obstacles_ne_m().shape == (0, 2)
    now = PeerTable(timeout_s=2.0, obstacle_memory_s=0.0)  # the old behaviour
    now.update(report(2, 0.0))
    assert [e.kind for e in now.expire(2.1)] == ["left", "forgotten"]
    assert now.lost() == []


def test_neighbours_are_carried_forward_with_their_velocity_to_now() -> None:
    table = PeerTable(timeout_s=2.0, own_sysid=1)
    table.update(PeerState(2, np.array([10.0, 0.0]), 10.0, np.array([3.0, -4.0, 1.0]), 0, 5.0))
    table.update(report(3, 5.0, n=20.0))  # hovering: stays put
    np.testing.assert_allclose(table.positions_ne_m(), [[10.0, 0.0], [20.0, 0.0]])
    np.testing.assert_allclose(table.positions_ne_m(5.1), [[10.3, -0.4], [20.0, 0.0]])
    # Never backwards, and never further than EXTRAPOLATE_MAX_S ahead.
    np.testing.assert_allclose(table.positions_ne_m(4.0)[0], [10.0, 0.0])
    np.testing.assert_allclose(table.positions_ne_m(9.0)[0], [13.0, -4.0])


def test_a_lost_peer_is_avoided_along_the_path_it_may_have_flown() -> None:
    """It may have stopped at its last report (its link died) or flown on at its last
    velocity until its firmware's offboard timeout (its bridge died): every point of
    that path, up to COAST_MAX_S, is avoided, and the path stops growing then."""
    table = PeerTable(timeout_s=2.0, own_sysid=1)
    table.update(PeerState(2, np.array([10.0, 0.0]), 10.0, np.array([4.0, 3.0, 0.0]), 0, 5.0))
    table.update(report(3, 5.0, n=-30.0))  # hovering
    assert [e.kind for e in table.expire(7.1)] == ["left", "left"]
    points, ids = table.obstacles(7.1)  # silent 2.1 s at 5 m/s: 10.5 m, 7 points 1.75 m apart
    assert ids == [2] * 7 + [3]
    np.testing.assert_allclose(points[0], [10.0, 0.0])  # its last report
    np.testing.assert_allclose(points[6], [10.0 + 4.0 * 2.1, 3.0 * 2.1])  # flown on
    steps = np.hypot(*np.diff(points[:7], axis=0).T)
    assert np.all(steps <= OBSTACLE_STEP_M + 1e-9) and np.allclose(steps, steps[0])
    np.testing.assert_allclose(points[7], [-30.0, 0.0])  # a hovering one: one point
    far, _ = table.obstacles(60.0)
    np.testing.assert_allclose(far[0], [10.0, 0.0])
    np.testing.assert_allclose(far[len(far) - 2], [10.0 + 4.0 * COAST_MAX_S, 3.0 * COAST_MAX_S])
    assert table.obstacles_ne_m().tolist() == [[10.0, 0.0], [-30.0, 0.0]]  # no time: reports
