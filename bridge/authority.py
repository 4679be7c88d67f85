"""Whether, and how, the daemon commands its vehicle now (pure: state in, decisions out,
time passed in).

Three things decide it, and this module is where they meet:

- the start-up machine (:mod:`bridge.offboard`): heartbeat, streams, mode, arm, climb;
- the failsafe verdict (:mod:`bridge.safety`): takeover, link loss, geofence, stale fix;
- the end action: once the daemon hands the vehicle back, it streams a hover (a climb
  to the mission altitude) until the firmware shows the mode asked for.

The hot path asks :meth:`Authority.setpoint_kind` before each setpoint; the tick loop runs
:meth:`Authority.evaluate` and :meth:`Authority.startup_step`. Everything worth telling
goes to ``say(level, text)``.
"""

from __future__ import annotations

import enum
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from bridge.autopilot_state import AutopilotState
from bridge.config import BridgeConfig
from bridge.offboard import Command, Phase, SetpointKind, StartupMachine, Timing
from bridge.safety import SafetyInputs, SafetyLimits, SafetyMonitor, Verdict
from bridge.stalls import StallGuard


class Outcome(enum.Enum):
    """How a daemon's run ended."""

    STOPPED = "stopped"  # signal: end action done
    STARTUP_FAILED = "startup_failed"
    GEOFENCE = "geofence"


class Authority:
    """The start-up machine, the safety monitor and the daemon's own commanding state."""

    def __init__(self, cfg: BridgeConfig, say: Callable[[str, str], None]) -> None:
        self.cfg = cfg
        self.say = say
        self.machine = self._new_machine()
        self.safety = SafetyMonitor(
            SafetyLimits(
                link_timeout_s=cfg.link_timeout_s,
                position_timeout_s=cfg.position_timeout_s,
                geofence_radius_m=cfg.geofence_radius_m,
                resume_after_link_loss=cfg.resume_after_link_loss,
            )
        )
        self.commanding = True  # False once taken over / link lost / ended
        self.ending = False  # the end action is under way: stream a hover meanwhile
        self.armed_by_us = False
        #: set once the run must end (start-up failed, geofence); the daemon wakes on it
        self.fatal: Outcome | None = None

    def _new_machine(self) -> StartupMachine:
        cfg = self.cfg
        return StartupMachine(
            altitude_m=cfg.altitude_m,
            position_rate_hz=cfg.position_rate_hz,
            altitude_tolerance_m=cfg.altitude_tolerance_m,
            timing=Timing(
                heartbeat_wait_s=cfg.heartbeat_wait_s,
                ekf_wait_s=cfg.startup_timeout_s,
                # The stream is one setpoint a position, and re-sends into every gap of
                # 1/resend_hz: ask for most of that floor, which a starved host still
                # keeps (PX4 itself wants more than 2 Hz before it takes OFFBOARD).
                prestream_min_rate_hz=0.8 * cfg.resend_hz,
            ),
        )

    def setpoint_kind(self) -> SetpointKind:
        """What kind of setpoint to stream now (NONE: none at all)."""
        if not self.commanding:
            return SetpointKind.NONE
        return SetpointKind.CLIMB if self.ending else self.machine.setpoint_kind()

    @property
    def starting(self) -> bool:
        """The start-up machine still has steps to take."""
        return self.commanding and not self.ending and not self.machine.done

    def evaluate(
        self,
        now_s: float,
        state: AutopilotState,
        target_ne_m: NDArray[np.float64],
        stall: StallGuard,
    ) -> Verdict:
        """The failsafe verdict now (:mod:`bridge.safety`), and what it changes: stop
        commanding, restart the start-up sequence (resume), or end the run (geofence)."""
        ap = self.machine.autopilot
        safety = self.safety
        if ap is None and safety.verdict is Verdict.OK:
            return Verdict.OK  # nothing to guard before the autopilot is known
        before = len(safety.events)
        v = safety.evaluate(
            now_s,
            SafetyInputs(
                heartbeat_at_s=state.hb_at_s,
                position_at_s=state.gpi_at_s,
                mode=state.mode_name(ap),
                armed=state.armed,
                own_ne_m=state.own_ne_m,
                target_ne_m=target_ne_m,
                our_mode=self.machine.confirmed_mode if not self.ending else None,
                armed_by_us=self.armed_by_us,
                failsafe_mode=ap.hold_mode if ap is not None else "",
                offboard_loss_mode=ap.offboard_loss_mode if ap is not None else None,
                stalled_at_s=stall.stalled_at_s,
                stall_s=stall.stall_s,
                link_rx_at_s=state.rx_at_s,
            ),
        )
        for text in safety.events[before:]:
            self.say("warning", f"safety: {text}")
        if v in (Verdict.TAKEN_OVER, Verdict.LINK_LOST, Verdict.IDLE) and self.commanding:
            self.commanding = False
        elif v is Verdict.RESUME:
            self.say("info", "resuming: restarting the start-up sequence")
            self.machine = self._new_machine()
            safety.acknowledge_resume()
            self.commanding = True
        elif v is Verdict.GEOFENCE and self.fatal is None:
            self.fatal = Outcome.GEOFENCE
        return v

    def startup_step(
        self,
        now_s: float,
        state: AutopilotState,
        link_secured: bool,
        target_ne_m: NDArray[np.float64],
    ) -> list[Command]:
        """One step of the start-up machine: the commands to send now. Refuses to take
        off outside the geofence; a failed start-up ends the run (:attr:`fatal`)."""
        machine = self.machine
        commands = machine.step(now_s, state.observed(link_secured))
        for text in machine.events:
            self.say("info", f"start-up: {text}")
        machine.events.clear()
        if state.armed and machine.phase in (Phase.CLIMB, Phase.CONTROL):
            self.armed_by_us = True
        own = state.own_ne_m
        fence_m = self.cfg.geofence_radius_m
        if (
            machine.phase in (Phase.PRESTREAM, Phase.WAIT_EKF)
            and own is not None
            and np.hypot(*(own - target_ne_m)) > fence_m
        ):
            machine.abort(
                now_s,
                f"vehicle is outside the {fence_m:g} m geofence around the target before take-off",
            )
        if machine.phase is Phase.FAILED and self.fatal is None:
            self.fatal = Outcome.STARTUP_FAILED
        return commands
