"""The bridge against real firmware: PX4 v1.16 SIH and ArduCopter 4.7 SITL.

One team of three per firmware, each vehicle under its own nf-bridge; once all three fly
under the bridges' control, three things happen to three vehicles at once:

- vehicle 0: its bridge is SIGKILLed. PX4 must leave OFFBOARD after COM_OF_LOSS_T for
  its failsafe: with v1.16's defaults (COM_OBL_RC_ACT 0, "position mode") and no RC,
  HEARTBEAT shows POSCTL and the vehicle descends and lands (measured here; not the
  hold one might expect). ArduPilot stays in GUIDED and stops after GUID_TIMEOUT (3 s).
- vehicle 1: a second link (a pilot's ground station) switches it to the hold mode. The
  bridge must see the takeover, stop commanding and never switch back.
- vehicle 2: its bridge gets SIGTERM and flies its end action (land); the HEARTBEAT
  must show the landing mode, the bridge exit 0 and the vehicle land.
- then vehicle 0's bridge is restarted with the same flags while the vehicle is still in
  the air: it must take it back without an arm or takeoff command.

Skipped, with the reason, when NF_PX4_SITL / NF_ARDUPILOT_SITL is not set.
"""

from __future__ import annotations

import bisect
import math
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from bridge_fleet import default_mission, wait_for
from sitl_team import RERUN_ON_FIRMWARE_FAULT, SitlTeam

from bridge.mavlink.autopilots import AUTOPILOTS

# One worker flies the real firmware, one flight at a time (make test: --dist loadgroup):
# two at once on two cores starve each other, and the event loops stall for seconds.
# The timeout covers every wait below timing out in turn, so that a failure reports the
# wait that failed and the team's state (``detail``) rather than pytest-timeout's stack.
pytestmark = [
    RERUN_ON_FIRMWARE_FAULT,
    pytest.mark.realsitl,
    pytest.mark.slow,
    pytest.mark.xdist_group("realsitl"),
    pytest.mark.timeout(420),
]

MAV_CMD_DO_SET_MODE = 176
# Speed factors: PX4 SIH costs about 6 % of a core per instance per 1x. At 4x a CI run
# on a slower, shared machine failed both PX4 tests (in time, not in kind) where quiet
# runs here pass even beside two busy loops; 2x halves what PX4 asks for. ArduPilot SITL
# is cheaper and its 40 s EKF start is what the factor saves.
SPEED = {"px4": 2.0, "ardupilot": 8.0}
# PX4's start-up script multiplies COM_OF_LOSS_T (1 s) by PX4_SIM_SPEED_FACTOR.
PX4_OF_LOSS_T_S = 1.0 * SPEED["px4"]
PX4_OFFBOARD_LOSS_MODE = "POSCTL"
GUID_TIMEOUT_S = 3.0


@pytest.fixture(params=["px4", "ardupilot"])
def team(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[SitlTeam]:
    t = SitlTeam(request.param, 3, tmp_path, speed=SPEED[request.param])
    try:
        yield t
    finally:
        t.close()


def _flying(team: SitlTeam, i: int) -> bool:
    s = team.latest(i)
    ap = AUTOPILOTS[team.sim]
    return (
        s is not None
        and s.rel_alt_m > 0.8 * team.mission.altitude_m
        and team.mode(i) == ap.offboard_mode
    )


def test_offboard_loss_takeover_and_end_action(team: SitlTeam) -> None:
    ap = AUTOPILOTS[team.sim]
    team.start_firmware()
    team.start_watcher()
    for i in range(3):
        team.start_bridge(i, *(("--end-action", "land") if i == 2 else ()))
    team.wait_for(lambda: all(_flying(team, i) for i in range(3)), 150, "three under control")
    # Kill vehicle 0's bridge while the guidance has it flying, so that "it stops" means
    # something.
    killed_at = wait_for(
        lambda: (s := team.latest(0)) is not None and s.speed_m_s > 2.0 and s,
        60,
        "v0 at 2 m/s",
        detail=team.describe,
    )
    team.signal("bridge0", signal.SIGKILL)
    team.send_command(1, MAV_CMD_DO_SET_MODE, *ap.set_mode_params(ap.hold_mode))
    team.signal("bridge2", signal.SIGTERM)
    # ``killed_at`` bounds the kill in vehicle 0's clock from below, this from above.
    killed_by = team.clock_after_now(0) if team.sim == "ardupilot" else math.inf

    # Vehicle 2: the end action, confirmed in HEARTBEAT, and a clean exit.
    assert team.procs["bridge2"].wait(15) == 0, team.log("bridge2")
    assert f"end action: HEARTBEAT shows {ap.land_mode}" in team.log("bridge2")

    # Vehicle 1: the bridge saw the takeover and does not fight it.
    wait_for(
        lambda: "-> taken_over" in team.log("bridge1"),
        20,
        "bridge1 to see the takeover",
        detail=team.describe,
    )
    t1 = team.latest(1)
    assert t1 is not None
    wait_for(
        lambda: (s := team.latest(1)) is not None and s.t_s > t1.t_s + 5.0,
        30,
        "5 s more",
        detail=team.describe,
    )
    assert team.mode(1) == ap.hold_mode, "the bridge must not take the vehicle back"
    assert team.procs["bridge1"].poll() is None, "a taken-over bridge keeps running, idle"

    # Vehicle 0: the firmware's own offboard-loss behaviour.
    if team.sim == "px4":
        wait_for(
            lambda: team.mode(0) != ap.offboard_mode,
            30,
            "PX4 to leave OFFBOARD",
            detail=team.describe,
        )
        left = team.latest(0)
        assert left is not None
        delay_s = left.t_s - killed_at.t_s
        assert team.mode(0) == PX4_OFFBOARD_LOSS_MODE
        # Not before COM_OF_LOSS_T. (``killed_at`` is the last sample seen before the
        # kill, so it is never later than the kill: the delay seen is never shorter than
        # the real one. How much longer depends on how late this test's listener reads on
        # a loaded machine, 1 to 3.5 s here; the mock's tests time the switch exactly.)
        assert delay_s >= PX4_OF_LOSS_T_S, delay_s
        wait_for(
            lambda: (s := team.latest(0)) is not None and s.t_s > left.t_s + 4.0,
            20,
            "4 s",
            detail=team.describe,
        )
        descent = left.rel_alt_m - team.samples_after(0, left.t_s + 4.0)[0].rel_alt_m
        assert descent > 1.0, f"the failsafe descends ({descent:.2f} m in 4 s)"
    else:
        # It keeps the last velocity until GUID_TIMEOUT, then brakes to a stop. Flying on
        # is judged from the kill's lower bound, the stop from its upper one (at 8x, the
        # half second this test may read late on a loaded machine is 4 s of ArduPilot's).
        t_stop = killed_by + GUID_TIMEOUT_S + 4.0
        wait_for(
            lambda: (s := team.latest(0)) is not None and s.t_s > t_stop + 2.0,
            30,
            "stop",
            detail=team.describe,
        )
        assert team.mode(0) == ap.offboard_mode, "ArduPilot stays in GUIDED"
        before = [
            s.speed_m_s
            for s in team.samples_after(0, killed_at.t_s + 0.5)
            if s.t_s < killed_at.t_s + GUID_TIMEOUT_S - 0.5
        ]
        assert before and min(before) > 1.0, f"still flying before GUID_TIMEOUT: {before}"
        after = [s.speed_m_s for s in team.samples_after(0, t_stop)]
        assert after and max(after) < 0.5, f"stopped after GUID_TIMEOUT: {after}"
        s0 = team.latest(0)
        assert s0 is not None and s0.rel_alt_m > 0.5 * team.mission.altitude_m, "still airborne"
    # Vehicle 0 again: the same bridge, the same flags, restarted while the vehicle is in
    # the air (PX4 descending in POSCTL, ArduPilot stopped in GUIDED). It takes the
    # vehicle back without arming or taking off: the firmware shows it armed and airborne.
    assert team.procs["bridge0"].wait(5) == -signal.SIGKILL
    team.start_bridge(0)  # its log starts afresh
    wait_for(
        lambda: "climb -> control" in team.log("bridge0") and _flying(team, 0),
        60,
        "v0 under control again",
        detail=team.describe,
    )
    again = team.log("bridge0")
    assert "arm -> climb: HEARTBEAT shows armed" in again, again[-3000:]
    assert "command arm" not in again and "command takeoff" not in again
    # Vehicle 2 lands.
    wait_for(
        lambda: (s := team.latest(2)) is not None and s.rel_alt_m < 1.0,
        60,
        "v2 to land",
        detail=team.describe,
    )


def _closest_m(team: SitlTeam, after_t_s: float) -> float:
    """Smallest distance between vehicles 0 and 1 after ``after_t_s``: each sample of 0
    against 1's latest sample at or before it (boot clocks agree to a few ms here)."""
    f = team.mission.frame
    other = team.samples_after(1, after_t_s)
    times = [s.t_s for s in other]
    best = math.inf
    for a in team.samples_after(0, after_t_s):
        k = bisect.bisect_right(times, a.t_s) - 1
        if k >= 0:
            b = other[k]
            d = np.subtract(f.to_ne_m(a.lat_deg, a.lon_deg), f.to_ne_m(b.lat_deg, b.lon_deg))
            best = min(best, math.hypot(*d))
    return best


@pytest.mark.parametrize("sim", ["px4", "ardupilot"])
def test_frozen_bridge_on_real_firmware(sim: str, tmp_path: Path) -> None:
    """One bridge of two SIGSTOPped for 6 s simulated while its vehicle flies, then
    continued. ArduCopter keeps GUIDED and stops after GUID_TIMEOUT: the thawed bridge
    flies on. PX4 leaves OFFBOARD after COM_OF_LOSS_T for its default failsafe, POSCTL
    (a descent), which is not the hold a bridge may resume from (it could be a pilot's):
    the thawed bridge stops commanding and leaves the vehicle to the firmware. Either way the stall
    is reported and the two never come within delta_1."""
    ap = AUTOPILOTS[sim]
    team = SitlTeam(sim, 2, tmp_path, speed=SPEED[sim], mission=default_mission(2))
    try:
        team.start_firmware()
        team.start_watcher()
        for i in range(2):
            team.start_bridge(i)
        flying = team.wait_for(
            lambda: (
                (s := team.latest(0)) is not None and _flying(team, 0) and s.speed_m_s > 1.0 and s
            ),
            150,
            "v0 flying under control",
        )
        team.signal("bridge0", signal.SIGSTOP)
        try:
            wait_for(
                lambda: (s := team.latest(0)) is not None and s.t_s > flying.t_s + 6.0,
                30,
                "6 s simulated",
                detail=team.describe,
            )
        finally:
            team.signal("bridge0", signal.SIGCONT)
        wait_for(lambda: "event loop stalled" in team.log("bridge0"), 10, "the stall reported")
        if sim == "px4":
            # A stall longer than the link timeout is a link loss (then idle: no
            # --resume); a shorter one that PX4's failsafe followed, a takeover (POSCTL).
            wait_for(
                lambda: any(v in team.log("bridge0") for v in ("-> idle", "-> taken_over")),
                20,
                "bridge0 stands down",
                detail=team.describe,
            )
            t = team.latest(0)
            assert t is not None
            wait_for(lambda: (s := team.latest(0)) is not None and s.t_s > t.t_s + 2.0, 20, "2 s")
            assert team.mode(0) == PX4_OFFBOARD_LOSS_MODE, "the bridge must not take it back"
        else:
            wait_for(
                lambda: (s := team.latest(0)) is not None and s.speed_m_s > 1.0,
                30,
                "v0 flying again",
                detail=team.describe,
            )
            assert team.mode(0) == ap.offboard_mode
        assert team.procs["bridge0"].poll() is None
        closest = _closest_m(team, flying.t_s - 5.0)
        assert closest > team.mission.collision_radius_m, closest
    finally:
        team.close()
