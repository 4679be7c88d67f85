"""Failsafe rules with a hand-advanced clock."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bridge.safety import (
    SafetyInputs,
    SafetyLimits,
    SafetyMonitor,
    Verdict,
    altitude_hold_vz_m_s,
    limit_velocity,
)

BASE = SafetyInputs(
    heartbeat_at_s=10.0,
    position_at_s=10.0,
    mode="OFFBOARD",
    armed=True,
    own_ne_m=np.array([50.0, 0.0]),
    target_ne_m=np.zeros(2),
    our_mode="OFFBOARD",
    armed_by_us=True,
    failsafe_mode="AUTO.LOITER",
    offboard_loss_mode="AUTO.LOITER",  # PX4's, with COM_OBL_RC_ACT = 5
)


def mon(**kw: object) -> SafetyMonitor:
    return SafetyMonitor(SafetyLimits(**kw))  # type: ignore[arg-type]


def test_all_clear() -> None:
    m = mon()
    assert m.evaluate(10.1, BASE) is Verdict.OK
    assert m.events == []


def test_stale_position_then_fresh_again() -> None:
    m = mon(position_timeout_s=0.5)
    assert m.evaluate(10.6, replace(BASE, heartbeat_at_s=10.6)) is Verdict.STALE
    assert m.evaluate(10.7, replace(BASE, heartbeat_at_s=10.7, position_at_s=10.7)) is Verdict.OK
    assert len(m.events) == 2 and "zero velocity" in m.events[0]


def test_mode_change_we_did_not_make_is_latched_takeover() -> None:
    m = mon()
    x = replace(BASE, mode="POSCTL")
    assert m.evaluate(10.1, x) is Verdict.TAKEN_OVER
    # Even if the mode goes back to ours, the daemon never takes the vehicle back.
    assert m.evaluate(10.2, BASE) is Verdict.TAKEN_OVER
    assert "someone else" in m.events[0]


def test_disarm_by_someone_else_is_takeover() -> None:
    assert mon().evaluate(10.1, replace(BASE, armed=False)) is Verdict.TAKEN_OVER


def test_no_takeover_rule_before_our_mode_is_confirmed() -> None:
    x = replace(BASE, mode="POSCTL", our_mode=None, armed_by_us=False, armed=False)
    assert mon().evaluate(10.1, x) is Verdict.OK


def test_link_loss_without_resume_goes_idle_for_good() -> None:
    m = mon(link_timeout_s=3.0)
    assert m.evaluate(13.5, replace(BASE, position_at_s=13.5)) is Verdict.LINK_LOST
    back = replace(BASE, heartbeat_at_s=20.0, position_at_s=20.0, mode="AUTO.LOITER")
    assert m.evaluate(20.0, back) is Verdict.IDLE
    assert m.evaluate(21.0, replace(back, mode="OFFBOARD")) is Verdict.IDLE


def test_link_loss_with_resume_resumes_from_failsafe_hold() -> None:
    m = mon(link_timeout_s=3.0, resume_after_link_loss=True)
    assert m.evaluate(14.0, BASE) is Verdict.LINK_LOST
    back = replace(BASE, heartbeat_at_s=20.0, position_at_s=20.0, mode="AUTO.LOITER")
    assert m.evaluate(20.0, back) is Verdict.RESUME
    m.acknowledge_resume()
    assert m.evaluate(20.1, replace(back, our_mode=None, armed_by_us=False)) is Verdict.OK


def test_link_back_in_a_pilot_mode_is_takeover_even_with_resume() -> None:
    m = mon(link_timeout_s=3.0, resume_after_link_loss=True)
    m.evaluate(14.0, BASE)
    back = replace(BASE, heartbeat_at_s=20.0, position_at_s=20.0, mode="POSCTL")
    assert m.evaluate(20.0, back) is Verdict.TAKEN_OVER


def test_geofence_breach_latched() -> None:
    m = mon(geofence_radius_m=200.0)
    out = replace(BASE, own_ne_m=np.array([150.0, 150.0]))
    assert m.evaluate(10.1, out) is Verdict.GEOFENCE
    assert m.evaluate(10.2, BASE) is Verdict.GEOFENCE


def test_takeover_beats_stale_position() -> None:
    x = replace(BASE, mode="POSCTL", position_at_s=0.0)
    assert mon().evaluate(10.1, x) is Verdict.TAKEN_OVER


def test_speed_limit_and_nan() -> None:
    v = limit_velocity(np.array([30.0, 40.0, -9.0]), 5.0, 2.0)
    assert np.hypot(v[0], v[1]) == pytest.approx(5.0)
    assert v[2] == -2.0
    assert np.all(limit_velocity(np.array([np.nan, np.inf, 1.0]), 5, 2)[:2] == 0.0)


def test_altitude_hold_sign_and_saturation() -> None:
    assert altitude_hold_vz_m_s(0.0, 20.0, 1.0, 2.0) == -2.0  # below: climb (NED up < 0)
    assert altitude_hold_vz_m_s(20.5, 20.0, 1.0, 2.0) == pytest.approx(0.5)


@pytest.mark.parametrize("resume", [False, True])
def test_failsafe_hold_right_after_our_own_stall_is_our_link_loss(resume: bool) -> None:
    m = mon(link_timeout_s=3.0, resume_after_link_loss=resume)
    held = replace(BASE, heartbeat_at_s=12.0, mode="AUTO.LOITER", stalled_at_s=11.0, stall_s=1.5)
    assert m.evaluate(12.0, held) is Verdict.LINK_LOST
    assert "stalled for 1.5 s" in m.events[-1] and "not a pilot" in m.events[-1]
    assert m.evaluate(12.1, replace(held, heartbeat_at_s=12.1)) is (
        Verdict.RESUME if resume else Verdict.IDLE
    )


def test_a_failsafe_we_do_not_resume_from_is_left_to_the_firmware_and_said_so() -> None:
    """PX4's default offboard-loss action is POSCTL (a descent): after our own stall it is
    our link loss, and with resume on the bridge still does not fly out of it. It says
    so, not that a pilot took over."""
    m = mon(link_timeout_s=3.0, resume_after_link_loss=True)
    px4 = replace(BASE, offboard_loss_mode="POSCTL")
    x = replace(px4, heartbeat_at_s=12.0, mode="POSCTL", stalled_at_s=11.0, stall_s=6.0)
    assert m.evaluate(12.0, x) is Verdict.LINK_LOST
    assert m.evaluate(12.1, replace(x, heartbeat_at_s=12.1)) is Verdict.TAKEN_OVER
    assert "keeps the vehicle in POSCTL" in m.events[-1] and "left to the firmware" in m.events[-1]
    assert "someone else" not in m.events[-1]


@pytest.mark.parametrize(
    ("mode", "stalled_at_s"),
    [
        ("AUTO.LOITER", None),  # no stall of ours: whoever chose the hold, it was not us
        ("AUTO.LOITER", 8.5),  # our stall ended more than link_timeout_s before
        ("POSCTL", 11.9),  # right after a stall, but not the firmware's failsafe mode
    ],
)
def test_other_mode_changes_stay_takeovers(mode: str, stalled_at_s: float | None) -> None:
    m = mon(link_timeout_s=3.0, resume_after_link_loss=True)
    x = replace(BASE, heartbeat_at_s=12.0, mode=mode, stalled_at_s=stalled_at_s, stall_s=1.5)
    assert m.evaluate(12.0, x) is Verdict.TAKEN_OVER


def test_a_hold_after_our_stall_is_a_takeover_where_the_firmware_never_picks_it() -> None:
    """ArduCopter answers missing setpoints with GUID_TIMEOUT, staying GUIDED: a LOITER
    right after our stall was a pilot's (seen on real ArduCopter SITL, where a takeover
    0.3 s after a 2 s stall was taken for our own link loss)."""
    m = mon(link_timeout_s=3.0, resume_after_link_loss=True)
    ardu = replace(BASE, mode="GUIDED", our_mode="GUIDED", failsafe_mode="LOITER",
                   offboard_loss_mode=None)  # fmt: skip
    x = replace(ardu, heartbeat_at_s=12.0, mode="LOITER", stalled_at_s=11.9, stall_s=2.1)
    assert m.evaluate(12.0, x) is Verdict.TAKEN_OVER
    assert "someone else has the vehicle" in m.events[-1]


def test_lossy_link_with_positions_arriving_is_not_lost() -> None:
    # Heartbeats (1 Hz) lost for 5 s while positions keep arriving: the link is alive.
    m = mon(link_timeout_s=3.0)
    x = replace(BASE, heartbeat_at_s=10.0, position_at_s=15.0, link_rx_at_s=15.0)
    assert m.evaluate(15.05, x) is Verdict.OK
    assert m.events == []


def test_silence_of_every_message_is_link_loss() -> None:
    m = mon(link_timeout_s=3.0)
    x = replace(BASE, heartbeat_at_s=9.0, position_at_s=10.0, link_rx_at_s=10.0)
    assert m.evaluate(13.1, x) is Verdict.LINK_LOST
    assert "nothing from the autopilot for 3.1 s" in m.events[0]


def test_link_back_waits_for_a_heartbeat_newer_than_the_loss() -> None:
    # Positions return first; the mode shown before the loss is no evidence of the mode
    # now, so neither resume nor takeover until a new HEARTBEAT.
    m = mon(link_timeout_s=3.0, resume_after_link_loss=True)
    lost = replace(BASE, heartbeat_at_s=10.0, link_rx_at_s=10.0)
    assert m.evaluate(13.5, lost) is Verdict.LINK_LOST
    back = replace(lost, position_at_s=14.0, link_rx_at_s=14.0)
    assert m.evaluate(14.0, back) is Verdict.LINK_LOST
    hb = replace(back, heartbeat_at_s=14.2, link_rx_at_s=14.2, mode="AUTO.LOITER")
    assert m.evaluate(14.2, hb) is Verdict.RESUME
