"""Start-up state machine: from first heartbeat to velocity control, per firmware (pure).

The daemon feeds it an :class:`Observed` snapshot of what the vehicle last reported and
the outcome of each command it asked for; the machine answers with actions (commands to
send) and says what kind of setpoint to stream. It reads no clock: ``now_s`` is passed in.

Sequences (``shared/design/system.md``, "Autopilot behaviour"):

PX4
    heartbeat -> SET_MESSAGE_INTERVAL -> valid global position -> stream zero-velocity
    setpoints (>= 10 Hz for >= 1 s) -> DO_SET_MODE OFFBOARD, confirmed in HEARTBEAT ->
    arm, confirmed in HEARTBEAT -> climb with the altitude hold -> control.
ArduPilot Copter
    heartbeat -> SET_MESSAGE_INTERVAL -> valid global position -> EKF_STATUS_REPORT with
    POS_HORIZ_ABS set and CONST_POS_MODE clear -> DO_SET_MODE GUIDED (confirmed) -> arm
    (confirmed) -> NAV_TAKEOFF param7 = altitude -> altitude reached -> control.
    (GUIDED before the EKF is ready leaves takeoff failing; arming before it can be
    accepted while takeoff is refused.)

With a signing key (``Observed.link_secured`` False until the autopilot signs), the mode
change waits for the signed link, ``signing_wait_s`` at most (ArduPilot takes the key
with SETUP_SIGNING, which the daemon sends; PX4 v1.16 cannot, and is not waited for).

An ACK is never taken as proof: a mode or arming change counts once HEARTBEAT shows it.
ACCEPTED but not confirmed within ``confirm_timeout_s`` -> the command is sent again; a
refusal (any other MAV_RESULT) or no ACK at all -> sent again after ``retry_delay_s``; after
``max_attempts`` the machine fails with a message naming the last result. A vehicle that
is already armed and airborne (a restart or a resume after link loss) skips arming and
takeoff.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from bridge.mavlink.autopilots import MAV_AUTOPILOT_PX4, Autopilot, autopilot_for_heartbeat

MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511

MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_GLOBAL_POSITION_INT = 33
MSG_ID_POSITION_TARGET_LOCAL_NED = 85
MSG_ID_SYS_STATUS = 1
MSG_ID_EKF_STATUS_REPORT = 193
MSG_ID_EXTENDED_SYS_STATE = 245

EKF_POS_HORIZ_ABS = 16
EKF_CONST_POS_MODE = 128

MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}


def result_name(result: int | None) -> str:
    """MAV_RESULT as text; ``None`` means no COMMAND_ACK arrived."""
    if result is None:
        return "no COMMAND_ACK"
    return MAV_RESULT_NAMES.get(result, f"MAV_RESULT {result}")


class Phase(enum.Enum):
    WAIT_HEARTBEAT = "wait_heartbeat"
    REQUEST_STREAMS = "request_streams"
    WAIT_POSITION = "wait_position"
    WAIT_EKF = "wait_ekf"
    PRESTREAM = "prestream"
    SET_MODE = "set_mode"
    ARM = "arm"
    TAKEOFF = "takeoff"
    CLIMB = "climb"
    CONTROL = "control"
    FAILED = "failed"


class SetpointKind(enum.Enum):
    """What the daemon streams right now."""

    NONE = "none"  # send nothing (ArduPilot before control; idle)
    ZERO = "zero"  # zero velocity, altitude hold off (on the ground, before OFFBOARD)
    CLIMB = "climb"  # zero horizontal velocity, vertical from the altitude hold
    GUIDANCE = "guidance"  # the navigation function, vertical from the altitude hold


@dataclass(frozen=True)
class Observed:
    """What the vehicle last reported; times are the daemon clock (s)."""

    heartbeat_at_s: float | None = None
    mav_autopilot: int | None = None
    base_mode: int = 0
    custom_mode: int = 0
    armed: bool = False
    position_at_s: float | None = None
    rel_alt_m: float | None = None
    ekf_flags: int | None = None
    #: False while the autopilot link should be signed and is not yet (ArduPilot before
    #: it took SETUP_SIGNING): the machine does not change the mode or arm meanwhile
    link_secured: bool = True


@dataclass(frozen=True)
class Command:
    """COMMAND_LONG to send. ``label`` comes back in :meth:`StartupMachine.on_result`."""

    label: str
    command: int
    params: tuple[float, float, float, float, float, float, float]
    #: how many times it is sent at most, each waiting 0.5 s for its ACK (once for the
    #: streams ``StartupMachine`` turns off, which nobody waits on)
    attempts: int = 3


@dataclass(frozen=True)
class Timing:
    """Start-up timeouts (simulation seconds)."""

    heartbeat_wait_s: float = 30.0
    position_wait_s: float = 60.0
    ekf_wait_s: float = 180.0
    prestream_s: float = 1.0
    prestream_min_rate_hz: float = 10.0
    confirm_timeout_s: float = 3.0
    retry_delay_s: float = 1.0
    max_attempts: int = 5
    climb_timeout_s: float = 90.0
    signing_wait_s: float = 30.0


@dataclass
class _Pending:
    label: str
    sent_at_s: float
    result: int | None = None
    answered: bool = False
    accepted_at_s: float | None = None


@dataclass
class StartupMachine:
    """Drive one vehicle from its first heartbeat to velocity control."""

    altitude_m: float
    position_rate_hz: float
    altitude_tolerance_m: float = 1.0
    timing: Timing = field(default_factory=Timing)

    phase: Phase = Phase.WAIT_HEARTBEAT
    autopilot: Autopilot | None = None
    failure: str | None = None
    #: the mode this daemon set and saw confirmed (for the pilot-takeover rule)
    confirmed_mode: str | None = None
    events: list[str] = field(default_factory=list)

    _phase_since_s: float | None = None
    _pending: _Pending | None = None
    _attempts: int = 0
    _retry_at_s: float | None = None
    _last_result: str = ""
    _stream_queue: list[Command] = field(default_factory=list)
    _streams_off: list[Command] = field(default_factory=list)
    _prestream_times: list[float] = field(default_factory=list)
    _prestream_first_s: float | None = None

    # -- inputs --------------------------------------------------------------------------
    def on_result(self, label: str, result: int | None, now_s: float) -> None:
        """Outcome of a command: its final MAV_RESULT, or ``None`` if never ACKed."""
        p = self._pending
        if p is None or p.label != label:
            return
        p.answered = True
        p.result = result
        if result == 0:
            p.accepted_at_s = now_s

    def on_setpoint_sent(self, now_s: float) -> None:
        """The daemon sent one setpoint (counts towards the PX4 pre-stream)."""
        if self.phase is Phase.PRESTREAM:
            if self._prestream_first_s is None:
                self._prestream_first_s = now_s
            self._prestream_times.append(now_s)

    def abort(self, now_s: float, why: str) -> None:
        """Give up (a pre-flight check of the daemon failed)."""
        if not self.done:
            self._fail(now_s, why)

    # -- outputs -------------------------------------------------------------------------
    @property
    def is_px4(self) -> bool:
        return self.autopilot is not None and self.autopilot.mav_autopilot == MAV_AUTOPILOT_PX4

    def setpoint_kind(self) -> SetpointKind:
        if self.phase is Phase.CONTROL:
            return SetpointKind.GUIDANCE
        if not self.is_px4:
            return SetpointKind.NONE
        if self.phase in (Phase.PRESTREAM, Phase.SET_MODE):
            return SetpointKind.ZERO
        if self.phase in (Phase.ARM, Phase.CLIMB):
            return SetpointKind.CLIMB if self.phase is Phase.CLIMB else SetpointKind.ZERO
        return SetpointKind.NONE

    @property
    def done(self) -> bool:
        return self.phase in (Phase.CONTROL, Phase.FAILED)

    def step(self, now_s: float, obs: Observed) -> list[Command]:
        """Advance with the latest observation; returns commands to send now."""
        if self._phase_since_s is None:
            self._phase_since_s = now_s
        handler = {
            Phase.WAIT_HEARTBEAT: self._wait_heartbeat,
            Phase.REQUEST_STREAMS: self._request_streams,
            Phase.WAIT_POSITION: self._wait_position,
            Phase.WAIT_EKF: self._wait_ekf,
            Phase.PRESTREAM: self._prestream,
            Phase.SET_MODE: self._set_mode,
            Phase.ARM: self._arm,
            Phase.TAKEOFF: self._takeoff,
            Phase.CLIMB: self._climb,
        }.get(self.phase)
        if handler is None:
            return []
        return handler(now_s, obs)

    # -- helpers -------------------------------------------------------------------------
    def _goto(self, phase: Phase, now_s: float, note: str = "") -> None:
        self.events.append(f"{self.phase.value} -> {phase.value}" + (f": {note}" if note else ""))
        self.phase = phase
        self._phase_since_s = now_s
        self._pending = None
        self._attempts = 0
        self._retry_at_s = None
        self._last_result = ""

    def _fail(self, now_s: float, why: str) -> list[Command]:
        self.failure = why
        self._goto(Phase.FAILED, now_s, why)
        return []

    def _elapsed(self, now_s: float) -> float:
        return now_s - (self._phase_since_s if self._phase_since_s is not None else now_s)

    def _confirmed_step(
        self, now_s: float, cmd: Command, confirmed: bool, what: str
    ) -> tuple[list[Command], bool]:
        """Send ``cmd`` until ``confirmed`` holds; (commands, done)."""
        if confirmed:
            return [], True
        p = self._pending
        if p is not None:
            if not p.answered:
                return [], False
            if p.result == 0:
                assert p.accepted_at_s is not None
                if now_s - p.accepted_at_s < self.timing.confirm_timeout_s:
                    return [], False
                self._last_result = "ACCEPTED but not shown in HEARTBEAT"
            else:
                self._last_result = result_name(p.result)
            self._pending = None
            self._retry_at_s = now_s if p.result == 0 else now_s + self.timing.retry_delay_s
            self.events.append(f"{what}: {self._last_result}; retrying")
        if self._retry_at_s is not None and now_s < self._retry_at_s:
            return [], False
        if self._attempts >= self.timing.max_attempts:
            self._fail(
                now_s,
                f"{what} failed after {self._attempts} attempts (last: {self._last_result})",
            )
            return [], False
        self._attempts += 1
        self._pending = _Pending(cmd.label, now_s)
        return [cmd], False

    def _mode_shown(self, obs: Observed, mode: str) -> bool:
        assert self.autopilot is not None
        return self.autopilot.mode_name(obs.custom_mode, obs.base_mode) == mode

    def _airborne(self, obs: Observed) -> bool:
        return obs.armed and obs.rel_alt_m is not None and obs.rel_alt_m > 1.0

    # -- phases --------------------------------------------------------------------------
    def _wait_heartbeat(self, now_s: float, obs: Observed) -> list[Command]:
        if obs.heartbeat_at_s is not None and obs.mav_autopilot is not None:
            ap = autopilot_for_heartbeat(obs.mav_autopilot)
            if ap is None:
                return self._fail(
                    now_s,
                    f"HEARTBEAT.autopilot={obs.mav_autopilot} is neither PX4 (12) "
                    "nor ArduPilot (3)",
                )
            self.autopilot = ap
            rate_us = 1e6 / self.position_rate_hz
            self._stream_queue = [
                Command(
                    "interval GLOBAL_POSITION_INT",
                    MAV_CMD_SET_MESSAGE_INTERVAL,
                    (MSG_ID_GLOBAL_POSITION_INT, rate_us, 0, 0, 0, 0, 0),
                ),
                Command(
                    "interval EXTENDED_SYS_STATE",
                    MAV_CMD_SET_MESSAGE_INTERVAL,
                    (MSG_ID_EXTENDED_SYS_STATE, 500_000, 0, 0, 0, 0, 0),
                ),
            ]
            if self.is_px4:
                # Read only by the flight log's command-latency check: at 10 Hz its own
                # phase made it a wake-up of its own beside each position (docs/benchmarks.md).
                self._stream_queue.append(
                    Command(
                        "interval POSITION_TARGET_LOCAL_NED",
                        MAV_CMD_SET_MESSAGE_INTERVAL,
                        (MSG_ID_POSITION_TARGET_LOCAL_NED, 500_000, 0, 0, 0, 0, 0),
                    )
                )
                # Not read here, kept for the log (battery, sensor health); PX4's onboard
                # link sends it at 5 Hz unasked.
                self._stream_queue.append(
                    Command(
                        "interval SYS_STATUS",
                        MAV_CMD_SET_MESSAGE_INTERVAL,
                        (MSG_ID_SYS_STATUS, 1_000_000, 0, 0, 0, 0, 0),
                    )
                )
            else:
                self._stream_queue.append(
                    Command(
                        "interval EKF_STATUS_REPORT",
                        MAV_CMD_SET_MESSAGE_INTERVAL,
                        (MSG_ID_EKF_STATUS_REPORT, 500_000, 0, 0, 0, 0, 0),
                    )
                )
            # Then what nobody here reads, off (-1), all in one go and once each: a
            # stream left on costs only decoding, while 25 requests in turn, each waited
            # for, took up to 40 s of a starved 64-vehicle start-up (docs/bridge.md).
            # LOCAL_POSITION_NED: geometry comes from GLOBAL_POSITION_INT, and it is the
            # busiest stream on PX4's onboard link (50 Hz; docs/sitl.md).
            unread = (("LOCAL_POSITION_NED", MSG_ID_LOCAL_POSITION_NED), *ap.unused_streams)
            self._streams_off = [
                Command(
                    f"interval {name} off",
                    MAV_CMD_SET_MESSAGE_INTERVAL,
                    (msgid, -1, 0, 0, 0, 0, 0),
                    attempts=1,
                )
                for name, msgid in unread
            ]
            self._goto(Phase.REQUEST_STREAMS, now_s, f"autopilot {ap.name}")
            return self._request_streams(now_s, obs)
        if self._elapsed(now_s) > self.timing.heartbeat_wait_s:
            return self._fail(
                now_s,
                f"no autopilot HEARTBEAT within {self.timing.heartbeat_wait_s:g} s "
                "(is the autopilot running and sending to the --connect address?)",
            )
        return []

    def _request_streams(self, now_s: float, obs: Observed) -> list[Command]:
        # Stream requests are best effort: a firmware that refuses one may stream anyway.
        p = self._pending
        if p is not None:
            if not p.answered:
                return []
            if p.result != 0:
                self.events.append(f"{p.label}: {result_name(p.result)} (continuing)")
            self._pending = None
        if not self._stream_queue:
            off, self._streams_off = self._streams_off, []
            self._goto(Phase.WAIT_POSITION, now_s, f"{len(off)} unread streams asked off")
            return off + self._wait_position(now_s, obs)
        cmd = self._stream_queue.pop(0)
        self._pending = _Pending(cmd.label, now_s)
        return [cmd]

    def _wait_position(self, now_s: float, obs: Observed) -> list[Command]:
        if obs.position_at_s is not None and obs.position_at_s >= (self._phase_since_s or 0.0):
            if self.is_px4:
                self._goto(Phase.PRESTREAM, now_s)
                self._prestream_times = []
                self._prestream_first_s = None
                return []
            self._goto(Phase.WAIT_EKF, now_s)
            return self._wait_ekf(now_s, obs)
        if self._elapsed(now_s) > self.timing.position_wait_s:
            return self._fail(
                now_s,
                f"no valid GLOBAL_POSITION_INT within {self.timing.position_wait_s:g} s",
            )
        return []

    def _wait_ekf(self, now_s: float, obs: Observed) -> list[Command]:
        flags = obs.ekf_flags
        if flags is not None and flags & EKF_POS_HORIZ_ABS and not flags & EKF_CONST_POS_MODE:
            self._goto(Phase.SET_MODE, now_s, "EKF has an absolute position")
            return self._set_mode(now_s, obs)
        if self._elapsed(now_s) > self.timing.ekf_wait_s:
            return self._fail(
                now_s,
                f"EKF_STATUS_REPORT showed no usable absolute position within "
                f"{self.timing.ekf_wait_s:g} s (flags={flags})",
            )
        return []

    def _prestream(self, now_s: float, obs: Observed) -> list[Command]:
        first = self._prestream_first_s
        if first is None:
            return []
        # The last prestream_s seconds must hold >= prestream_s x min rate setpoints.
        window = self.timing.prestream_s
        self._prestream_times = [t for t in self._prestream_times if t > now_s - window - 1e-9]
        needed = window * self.timing.prestream_min_rate_hz
        count = len(self._prestream_times)
        if now_s - first >= window - 1e-9 and count >= needed - 1e-9:
            self._goto(Phase.SET_MODE, now_s, f"{count} setpoints in the last {window:g} s")
            return self._set_mode(now_s, obs)
        return []

    def _set_mode(self, now_s: float, obs: Observed) -> list[Command]:
        assert self.autopilot is not None
        if not obs.link_secured:
            if self._elapsed(now_s) > self.timing.signing_wait_s:
                return self._fail(
                    now_s,
                    f"the autopilot did not start signing within "
                    f"{self.timing.signing_wait_s:g} s of SETUP_SIGNING (armed? "
                    "does this firmware support signing?)",
                )
            return []
        mode = self.autopilot.offboard_mode
        cmd = Command(f"mode {mode}", MAV_CMD_DO_SET_MODE, self.autopilot.set_mode_params(mode))
        out, done = self._confirmed_step(now_s, cmd, self._mode_shown(obs, mode), f"mode {mode}")
        if done:
            self.confirmed_mode = mode
            self._goto(Phase.ARM, now_s, f"HEARTBEAT shows {mode}")
            return self._arm(now_s, obs)
        return out

    def _arm(self, now_s: float, obs: Observed) -> list[Command]:
        cmd = Command("arm", MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0))
        out, done = self._confirmed_step(now_s, cmd, obs.armed, "arm")
        if done:
            if self.is_px4 or self._airborne(obs):
                self._goto(Phase.CLIMB, now_s, "HEARTBEAT shows armed")
            else:
                self._goto(Phase.TAKEOFF, now_s, "HEARTBEAT shows armed")
                return self._takeoff(now_s, obs)
        return out

    def _takeoff(self, now_s: float, obs: Observed) -> list[Command]:
        cmd = Command(
            "takeoff", MAV_CMD_NAV_TAKEOFF, (0, 0, 0, float("nan"), 0, 0, self.altitude_m)
        )
        # Confirmation of a takeoff is the climb itself, watched in CLIMB.
        p = self._pending
        if p is not None and p.answered and p.result == 0:
            self._goto(Phase.CLIMB, now_s, "takeoff accepted")
            return []
        out, _ = self._confirmed_step(now_s, cmd, False, "takeoff")
        return out

    def _climb(self, now_s: float, obs: Observed) -> list[Command]:
        alt = obs.rel_alt_m
        if alt is not None and alt >= self.altitude_m - self.altitude_tolerance_m:
            self._goto(Phase.CONTROL, now_s, f"at {alt:.1f} m")
            return []
        if not obs.armed and self._elapsed(now_s) > self.timing.confirm_timeout_s:
            return self._fail(now_s, "vehicle disarmed during the climb")
        if self._elapsed(now_s) > self.timing.climb_timeout_s:
            return self._fail(
                now_s,
                f"altitude {self.altitude_m:g} m not reached within "
                f"{self.timing.climb_timeout_s:g} s (now {alt})",
            )
        return []
