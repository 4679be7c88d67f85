"""The simulated vehicle's state types, shared by the per-tick path and its handlers.

:mod:`mock_autopilot.vehicle` owns one of each and hands every part the piece it needs:
the telemetry reads a :class:`Status` and the airframe's ``physics.VehicleState``; the
command, setpoint and ground-station handlers get the state they read, the
:class:`Outbox` sinks they write (``send``, ``say``) and an addressee check
(:class:`Addressee`). This module imports none of them, so the imports run one way
(docs/mock_autopilot.md, "Module layout").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Protocol

from bridge.mavlink.autopilots import SetpointKind
from bridge.mavlink.codec import mavlink2
from mock_autopilot.dynamics import PRESETS, Dynamics
from mock_autopilot.mavconst import LandedState
from mock_autopilot.personality import Personality
from mock_autopilot.rangesensor import RangeSensorConfig

__all__ = [
    "EPS_S",
    "Addressee",
    "Counters",
    "ForUs",
    "Handler",
    "Hold",
    "Msg",
    "Outbox",
    "Say",
    "Send",
    "Setpoint",
    "Status",
    "VehicleConfig",
]

Msg = Any  # a pymavlink MAVLink_message
#: An inbound message's handler: (msg, simulated time).
Handler = Callable[[Msg, float], None]

#: Tolerance of timer comparisons, so float noise in the clock cannot move a timeout by
#: a grid step.
EPS_S = 1e-6


@dataclass(frozen=True)
class VehicleConfig:
    """Everything one simulated vehicle needs; built and validated at the CLI edge."""

    personality: Personality
    sysid: int = 1
    compid: int = 1
    instance: int = 0
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    #: The vehicle model (``--dynamics``); ``tau_s`` and ``pos_noise_m``, when given,
    #: replace the model's own values (``model`` is the result).
    dynamics: Dynamics = PRESETS["integrator"]
    tau_s: float | None = None
    wind_ne_m_s: tuple[float, float] = (0.0, 0.0)
    pos_noise_m: float | None = None
    ekf_init_s: float | None = None
    failsafe: str = "position"
    telemetry_hz: float | None = None
    seed: int = 0
    unix_start_us: int = 0
    param_overrides: tuple[tuple[str, float], ...] = ()
    #: The simulated target's range sensor; None: no target, no sensor.
    ranges: RangeSensorConfig | None = None

    @cached_property
    def model(self) -> Dynamics:
        return self.dynamics.with_overrides(tau_s=self.tau_s, pos_noise_m=self.pos_noise_m)


@dataclass
class Setpoint:
    """The active SET_POSITION_TARGET_LOCAL_NED, converted to the local NED frame."""

    kind: SetpointKind
    frame: int
    type_mask: int
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    yaw_rad: float | None
    yaw_rate_rad_s: float
    received_s: float
    #: ArduPilot's GUID_TIMEOUT has zeroed this (velocity) setpoint.
    timed_out: bool = False


@dataclass
class Hold:
    """The point the hold and position controllers keep (local NED, m)."""

    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0


@dataclass
class Counters:
    """For tests and the log: what the vehicle ignored and why."""

    ignored_not_for_us: int = 0
    ignored_setpoints: int = 0
    commands: int = 0
    setpoints: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)


@dataclass
class Status:
    """What the vehicle is doing, as its telemetry reports it and its commands change it.

    ``t_s`` is how far the physics has been advanced (simulated s); the boot clock
    (``time_boot_ms``) counts from ``boot_s``.
    """

    mode: str
    boot_s: float
    t_s: float
    ekf_init_s: float
    armed: bool = False
    landed: LandedState = LandedState.ON_GROUND
    setpoint: Setpoint | None = None
    hold: Hold = field(default_factory=Hold)

    @property
    def time_boot_ms(self) -> int:
        return self.boot_ms_at(self.t_s)

    def boot_ms_at(self, t_s: float) -> int:
        """The boot clock (ms, wrapping at 32 bits as MAVLink's field does) at ``t_s``."""
        return round((t_s - self.boot_s) * 1000.0) & 0xFFFFFFFF

    def ekf_ready(self, now_s: float) -> bool:
        return now_s - self.boot_s >= self.ekf_init_s - EPS_S


class Send(Protocol):
    """A sink for one outbound message."""

    def __call__(self, msg: Msg, /) -> None: ...


class Say(Protocol):
    """A sink for one STATUSTEXT."""

    def __call__(self, severity: int, text: str, /) -> None: ...


class ForUs(Protocol):
    """Whether a message with these target ids is for this vehicle (counted if not)."""

    def __call__(self, target_system: int, target_component: int | None = None, /) -> bool: ...


class Outbox:
    """The messages one call of ``handle`` or ``step`` sends, in order."""

    def __init__(self) -> None:
        self._msgs: list[Msg] = []

    def send(self, msg: Msg) -> None:
        self._msgs.append(msg)

    def say(self, severity: int, text: str) -> None:
        self._msgs.append(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def drain(self) -> list[Msg]:
        out, self._msgs = self._msgs, []
        return out


@dataclass(frozen=True)
class Addressee:
    """This vehicle's ids, checking the target ids of what comes in."""

    sysid: int
    compid: int
    counters: Counters

    def for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.sysid) and (
            target_component is None or target_component in (0, self.compid)
        )
        if not ok:
            self.counters.ignored_not_for_us += 1
        return ok
