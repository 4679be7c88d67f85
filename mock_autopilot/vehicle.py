"""One simulated vehicle as a pure state machine: ``handle(msg, now_s)`` and ``step(now_s)``.

Both take the simulation time in seconds and return the MAVLink messages (pymavlink
objects, not yet encoded) the vehicle sends in response. Nothing here reads a clock,
touches a socket or sleeps, so tests drive it with a hand-advanced clock.

Behaviour reproduced (see docs/mock_autopilot.md for the full table):

* Modes and DO_SET_MODE per :mod:`bridge.mavlink.autopilots`.
* PX4 offboard: on the ground OFFBOARD is accepted without setpoints but arming is
  refused (TEMPORARILY_REJECTED) until a >= 2 Hz setpoint stream flows; in flight,
  without a stream, DO_SET_MODE OFFBOARD is ACKed ACCEPTED and the mode does not change;
  OFFBOARD is left COM_OF_LOSS_T after the last setpoint for the COM_OBL_RC_ACT action:
  0 (PX4 v1.16's default, "position mode"), with no RC as here, shows POSCTL and descends
  at MPC_LAND_SPEED to a landing and a disarm, after which HEARTBEAT shows the mode the
  user had asked for (OFFBOARD), disarmed: measured on the real PX4 SIH
  (tests/bridge/test_bridge_realsitl.py); 5 holds (AUTO.LOITER); 4 lands (AUTO.LAND).
  NAV_TAKEOFF climbs to MIS_TAKEOFF_ALT then holds.
  Auto-disarm COM_DISARM_PRFLT after arming without takeoff, COM_DISARM_LAND after landing.
* ArduPilot Copter: EKF initialisation for ``ekf_init_s`` after boot (EKF_STATUS_REPORT
  without POS_HORIZ_ABS, CONST_POS_MODE set); position modes (GUIDED, LOITER, RTL)
  refused with FAILED before it; arming accepted, NAV_TAKEOFF refused with FAILED unless
  GUIDED, armed and EKF ready; takeoff to param7 metres; velocity ignored while disarmed
  or landed; velocity zeroed GUID_TIMEOUT after the last one; auto-disarm DISARM_DELAY
  after arming without takeoff.
* Every COMMAND_LONG/COMMAND_INT addressed to us gets exactly one COMMAND_ACK, in the
  same call (so within any latency bound the shell keeps).
* Input that is not for us (other target system/component), setpoints in a frame or
  type_mask the personality does not accept, and non-finite numbers are ignored; the
  setpoint cases produce one STATUSTEXT warning per distinct cause.
* With a simulated target (``VehicleConfig.ranges``), a range sensor
  (:mod:`mock_autopilot.rangesensor`) measured at its own instants of simulated time,
  inside the physics steps, sent as DISTANCE_SENSOR with the telemetry. It measures from
  where the vehicle is: the physics' position moved by the model's wander, which the
  position reports carry too (PX4 SIH's vehicle drifts and reports where it is;
  docs/mock_autopilot.md, "It is the vehicle that wanders").

This module is the per-tick path, top to bottom: ``handle`` and ``step`` advance the
physics on the fixed grid (``_advance``), each grid step asking the control law
(:mod:`mock_autopilot.flight`) for a command, integrating it (:mod:`mock_autopilot.physics`),
sampling the range sensor and running the timers and failsafes
(:mod:`mock_autopilot.failsafes`); then the due telemetry (:mod:`mock_autopilot.telemetry`).
Inbound messages go to the handlers of :mod:`mock_autopilot.commands`,
:mod:`mock_autopilot.setpoints` and :mod:`mock_autopilot.gcs_protocol`, each given the
state it reads and the sinks it writes (:mod:`mock_autopilot.state`); none of them
imports this module.
"""

from __future__ import annotations

import math

from mock_autopilot import failsafes, physics, telemetry
from mock_autopilot.commands import CommandHandlers
from mock_autopilot.dynamics import wander_ne
from mock_autopilot.flight import Flight
from mock_autopilot.gcs_protocol import GcsProtocol
from mock_autopilot.mavconst import LandedState
from mock_autopilot.params import ParamStore
from mock_autopilot.rangesensor import Ned, RangeSensor
from mock_autopilot.setpoints import SetpointInput
from mock_autopilot.state import (
    Addressee,
    Counters,
    Handler,
    Msg,
    Outbox,
    Setpoint,
    Status,
    VehicleConfig,
)
from mock_autopilot.streams import StreamScheduler

__all__ = ["GRID_S", "LandedState", "Setpoint", "Vehicle", "VehicleConfig"]

#: Integration grid (simulated s): physics is advanced in steps ending on multiples of
#: this, whatever the wall-clock tick pattern, so --speed does not change the result.
GRID_S = 0.01


class Vehicle:
    """A simulated multirotor with one autopilot personality. See the module docstring."""

    def __init__(self, cfg: VehicleConfig, now_s: float = 0.0) -> None:
        # ------------------------------------------------------------ start-up
        self.cfg = cfg
        self.p = p = cfg.personality
        self.ap = p.autopilot
        overrides = dict(cfg.param_overrides)
        overrides.setdefault(self.ap.sysid_param, cfg.sysid)
        if p.name == "px4":
            overrides.setdefault("COM_OBL_RC_ACT", failsafes.FAILSAFE_ACTIONS[cfg.failsafe])
        self.params = ParamStore(p.params, overrides)
        self.ekf_init_s = cfg.ekf_init_s if cfg.ekf_init_s is not None else p.ekf_init_default_s
        self.status = Status(mode=p.boot_mode, boot_s=now_s, t_s=now_s, ekf_init_s=self.ekf_init_s)
        self.state = physics.VehicleState()
        self._last_where: tuple[tuple[float, float, Ned], Ned] | None = None
        self.counters = Counters()
        rates = dict(p.rates_hz)
        if cfg.telemetry_hz is not None:
            for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                rates[name] = cfg.telemetry_hz
        self.streams = StreamScheduler(rates, now_s)
        self.ranges = (
            RangeSensor(cfg.ranges, cfg.instance, now_s) if cfg.ranges is not None else None
        )
        # ------------------------------------------------------------ the parts
        self._outbox = out = Outbox()
        for_us = Addressee(cfg.sysid, cfg.compid, self.counters).for_us
        self.flight = Flight(cfg, self.status, self.state, self.params, say=out.say)
        self.telemetry = telemetry.Telemetry(cfg, self.status, self.state)
        self.gcs = GcsProtocol(
            cfg.sysid, p, self.params, self.streams, self.status, self.telemetry,
            for_us=for_us, send=out.send, say=out.say,
        )  # fmt: skip
        commands = CommandHandlers(
            p, cfg.home_alt_m, self.flight, self.counters,
            other=self.gcs.run_command, for_us=for_us, send=out.send, say=out.say,
        )  # fmt: skip
        setpoints = SetpointInput(
            p, self.status, self.state, self.counters, for_us=for_us, say=out.say
        )
        self._handlers: dict[str, Handler] = {
            **commands.handlers(),
            **setpoints.handlers(),
            **self.gcs.handlers(),
        }

    # ------------------------------------------------------------------ the per-tick path
    def handle(self, msg: Msg, now_s: float) -> list[Msg]:
        """Process one decoded inbound message at simulated time ``now_s``."""
        self._advance(now_s)
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, now_s)
        return self._outbox.drain()

    def step(self, now_s: float) -> list[Msg]:
        """Advance to ``now_s``: physics, timers, failsafes; return due telemetry."""
        self._advance(now_s)
        out = self._outbox.drain()  # what the physics steps said, then the telemetry
        noise: tuple[float, float, float] | None = None
        for name in self.streams.due(now_s):
            if name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT") and noise is None:
                noise = telemetry.position_noise(self.cfg, self.status.time_boot_ms)
            built = self.telemetry.build(name, now_s, noise)
            if built is not None:
                out.append(built)
        return out

    def next_deadline(self) -> float:
        """Simulated time of the next due stream or range (the shell sleeps until then)."""
        deadline = self.streams.next_deadline()
        if self.ranges is not None:
            deadline = min(deadline, self.ranges.next_s)
        return deadline

    def _advance(self, now_s: float) -> None:
        st = self.status
        while st.t_s < now_s - 1e-12:
            grid_next = (math.floor(st.t_s / GRID_S + 1e-9) + 1) * GRID_S
            t_next = min(grid_next, now_s)
            t0_s, s = st.t_s, self.state
            ned0_m = (s.north_m, s.east_m, s.down_m)
            self._integrate(t_next - st.t_s, t_next)
            st.t_s = t_next
            if self.ranges is not None:
                self._measure_ranges(self.ranges, t0_s, ned0_m)
            failsafes.check(self.flight, t_next)

    def _integrate(self, dt_s: float, t_end_s: float) -> None:
        cmd = self.flight.command(dt_s, t_end_s)
        s = self.state
        was_on_ground = s.on_ground
        physics.advance(
            s,
            cmd,
            dt_s,
            model=self.cfg.model,
            wind_ne_m_s=self.cfg.wind_ne_m_s if not was_on_ground else (0.0, 0.0),
        )
        if s.on_ground and not was_on_ground:
            self.flight.touched_down(t_end_s)
        elif not s.on_ground and self.status.landed == LandedState.ON_GROUND:
            self.flight.lifted_off()

    def _measure_ranges(
        self, sensor: RangeSensor, t0_s: float, ned0_m: tuple[float, float, float]
    ) -> None:
        # Here rather than in step(): a range falls due inside a physics step whether the
        # step was driven by a tick or by an inbound message, and is measured where the
        # vehicle was at that instant, not where it is when the shell next wakes.
        s = self.state
        t1_s = self.status.t_s
        ned1_m = (s.north_m, s.east_m, s.down_m)
        at0, at1 = self._where_it_is(t0_s, ned0_m), self._where_it_is(t1_s, ned1_m)
        for sample in sensor.sample(t0_s, at0, t1_s, at1):
            self._outbox.send(self.telemetry.range_message(sample))

    def _where_it_is(self, t_s: float, ned_m: tuple[float, float, float]) -> Ned:
        """The physics' position at ``t_s`` moved by the model's wander, as the position
        reports of the same instant move it (on the boot clock, to the millisecond)."""
        model = self.cfg.model
        if model.wander_m <= 0.0:
            return ned_m
        # A step's start is the last step's end: that one is worked out once.
        key = (t_s, self.status.boot_s, ned_m)
        if self._last_where is not None and self._last_where[0] == key:
            return self._last_where[1]
        boot_ms = self.status.boot_ms_at(t_s)
        w = wander_ne(model, self.cfg.seed, self.cfg.instance, boot_ms / 1000.0)
        at = (ned_m[0] + float(w[0]), ned_m[1] + float(w[1]), ned_m[2])
        self._last_where = (key, at)
        return at

    # ------------------------------------------------------------------ for the shell and tests
    # (the parts read and write ``status``; these views keep the old names)
    @property
    def mode(self) -> str:
        return self.status.mode

    @property
    def armed(self) -> bool:
        return self.status.armed

    @property
    def landed(self) -> LandedState:
        return self.status.landed

    @property
    def setpoint(self) -> Setpoint | None:
        return self.status.setpoint

    @property
    def signing_setup(self) -> tuple[bytes, int] | None:
        """A SETUP_SIGNING accepted and not yet applied by the shell: (key, timestamp)."""
        return self.gcs.signing_setup

    @signing_setup.setter
    def signing_setup(self, value: tuple[bytes, int] | None) -> None:
        self.gcs.signing_setup = value
