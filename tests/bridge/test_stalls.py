"""The stall rules (bridge/stalls.py) on hand-set clocks: no process, no sleep."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.stalls import CATCH_UP_READS, DROPS_AFTER_STALL_S, STALL_REPORT_S, StallGuard


def stalled_guard(late_wall_s: float = 5.0) -> StallGuard:
    """A guard whose tick was due at wall 10 s and that ran again ``late_wall_s`` later."""
    g = StallGuard(wall_s=0.0)
    g.wait_until(10.0)
    assert g.judge(10.0 + late_wall_s, now_s=100.0, time_rate=2.0) == pytest.approx(late_wall_s)
    return g


def test_on_time_and_slightly_late_wake_ups_are_not_stalls() -> None:
    g = StallGuard(wall_s=0.0)
    g.wait_until(1.0)
    assert g.judge(1.0 + STALL_REPORT_S, now_s=1.0, time_rate=1.0) is None
    assert g.judge(0.5, now_s=0.5, time_rate=1.0) is None
    assert g.stalls == 0 and g.stalled_at_s is None and not g.catching_up


def test_a_stall_is_reported_once_in_own_time() -> None:
    g = stalled_guard(late_wall_s=5.0)
    assert g.stalls == 1
    assert g.stalled_at_s == 100.0
    assert g.stall_s == pytest.approx(10.0)  # 5 s of wall at 2x
    # The tick loop and a link read both judge the same stall: only the first reports it.
    assert g.judge(16.0, now_s=101.0, time_rate=2.0) is None
    assert g.stalls == 1


def test_not_waiting_is_never_late() -> None:
    g = StallGuard(wall_s=0.0)
    g.wait_until(1.0)
    g.stop_waiting()
    assert g.judge(1000.0, now_s=0.0, time_rate=1.0) is None
    assert g.stalls == 0


def test_reads_act_at_once_without_a_stall() -> None:
    g = StallGuard(wall_s=0.0)
    assert g.read(drained=False)
    assert g.read(drained=True)


def test_after_a_stall_nothing_acts_until_a_read_drains_the_link() -> None:
    g = stalled_guard()
    assert g.catching_up
    assert not g.read(drained=False)
    assert not g.read(drained=False)
    assert g.read(drained=True)
    assert not g.catching_up
    assert g.read(drained=False)  # caught up: the next reads act


def test_a_backlog_that_never_drains_is_acted_on_after_catch_up_reads() -> None:
    g = stalled_guard()
    verdicts = [g.read(drained=False) for _ in range(CATCH_UP_READS)]
    assert verdicts == [False] * (CATCH_UP_READS - 1) + [True]
    assert not g.catching_up


def test_a_silent_link_ends_the_catch_up() -> None:
    g = stalled_guard()
    g.caught_up()
    assert not g.catching_up and g.read(drained=False)


@given(began=st.floats(0.0, 1e6), late=st.floats(0.0, 1e6))
def test_a_unit_of_work_may_send_until_the_report_threshold(began: float, late: float) -> None:
    g = StallGuard(wall_s=late)
    g.begin(began)
    assert g.send_deadline() == began + STALL_REPORT_S  # whenever the guard was made


def test_a_new_unit_of_work_renews_the_deadline() -> None:
    g = StallGuard(wall_s=0.0)
    assert g.send_deadline() == STALL_REPORT_S
    g.begin(3.0)
    assert g.send_deadline() == 3.0 + STALL_REPORT_S


def test_drops_soon_after_a_stall_hold_until_a_heartbeat_after_the_backlog() -> None:
    g = stalled_guard()  # judged at own time 100 s
    assert g.stalled_recently(100.0 + DROPS_AFTER_STALL_S)
    assert not g.stalled_recently(100.0 + DROPS_AFTER_STALL_S + 0.01)
    # The read that saw the drops had not emptied the socket (7 drains so far): the
    # backlog ends with the next drain, so a HEARTBEAT read before it is old.
    g.hold_until_drain(drains=7, drained=False)
    assert not g.mode_known
    g.heard_heartbeat(drains=7)
    assert not g.mode_known
    g.heard_heartbeat(drains=8)
    assert g.mode_known


def test_drops_seen_by_a_read_that_drained_need_a_heartbeat_of_that_drain() -> None:
    g = stalled_guard()
    g.hold_until_drain(drains=7, drained=True)
    g.heard_heartbeat(drains=6)
    assert not g.mode_known
    g.heard_heartbeat(drains=7)
    assert g.mode_known


def test_no_stall_no_recent_stall() -> None:
    g = StallGuard(wall_s=0.0)
    assert not g.stalled_recently(0.0)
    assert g.mode_known
    g.heard_heartbeat(drains=0)
    assert g.mode_known


def test_a_send_a_stall_interrupted_is_counted() -> None:
    g = StallGuard(wall_s=5.0)
    assert g.send_deadline() == 5.0 + STALL_REPORT_S
    assert not g.sent(after_wall_s=g.send_deadline() + STALL_REPORT_S)
    assert g.sent(after_wall_s=8.0)
    assert g.sent_across == 1
    g.dropped_stale()
    assert g.stale_setpoints == 1
