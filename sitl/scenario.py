"""Scenarios: one TOML file describes a whole flight (mock, bridges, harness).

Schema (every table and key optional; defaults = the built-in default scenario)::

    name = "default"                      # used in log file names

    [mission]                             # read by every nf-bridge (docs/bridge.md)
    target = [47.398642, 8.545861]        # LAT, LON (deg)
    radius_m = 50.0                       # sweet-spot radius b2
    altitude_m = 20.0                     # above home
    collision_radius_m = 5.0              # delta_1
    max_speed_m_s = 5.0                   # v_max
    end_action = "hold"                   # hold | land | rtl
    # origin = [LAT, LON, ALT]            # mission frame; default target at home altitude
    # geofence_radius_m = 1000.0

    [guidance]                            # optional MissionConfig fields (docs/guidance.md)
    # tau_s = 1.0

    [peers]                               # optional: rate_hz, timeout_s, obstacle_memory_s
    [bridge]                              # optional BridgeConfig fields (e.g. resend_rate_hz)

    [sim]                                 # the autopilots
    simulator = "mock"                    # mock | px4 | ardupilot (real SITL, docs/sitl.md)
    vehicles = 5
    personality = "px4"                   # px4 | ardupilot
    speed = 1.0                           # simulation speed factor
    home = [47.397742, 8.545594, 488.0]   # instance 0's home, LAT, LON, ALT (m AMSL)
    spacing_m = 10.0                      # distance between neighbouring homes
    dynamics = "integrator"               # vehicle model: integrator | px4-sih | arducopter-sitl
    # tau_s = 0.0                         # velocity time constant (default: the model's)
    seed = 0
    extra_args = []                       # more mock-autopilot flags, verbatim
    # (personality, dynamics, tau_s, seed and extra_args describe the mock: real firmware
    # ignores them)

    [harness]
    duration_s = 600.0                    # simulated seconds before giving up
    settle_s = 10.0                       # criteria must hold this long (simulated s)

Unknown tables or keys are refused with the key named, so a typo never goes unnoticed.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from bridge.errors import ConfigError
from bridge.fieldtypes import check_field_types
from bridge.guidance import MissionConfig
from mock_autopilot.dynamics import PRESETS

DEFAULT_HOME = (47.397742, 8.545594, 488.0)
# About 100 m north and 20 m east of the default home: the team, parked on a line,
# flies in and spreads around the circle.
DEFAULT_TARGET = (47.398642, 8.545861)

_TOP = {"name", "mission", "guidance", "peers", "bridge", "sim", "harness", "vehicles"}
_MISSION = {
    "target",
    "origin",
    "radius_m",
    "altitude_m",
    "collision_radius_m",
    "max_speed_m_s",
    "end_action",
    "geofence_radius_m",
}
_SIM = {
    *("simulator", "vehicles", "personality", "speed", "home"),
    *("spacing_m", "tau_s", "seed", "extra_args"),
}
_SIM |= {"dynamics"}
_HARNESS = {"duration_s", "settle_s"}


SIMULATORS = ("mock", "px4", "ardupilot")


@dataclass(frozen=True)
class SimSpec:
    simulator: str = "mock"
    vehicles: int = 5
    personality: str = "px4"
    speed: float = 1.0
    home: tuple[float, float, float] = DEFAULT_HOME
    spacing_m: float = 10.0
    tau_s: float | None = None
    seed: int = 0
    extra_args: tuple[str, ...] = ()
    dynamics: str = "integrator"


@dataclass(frozen=True)
class Scenario:
    """A whole flight. ``mission`` etc. are the raw tables handed on to the bridges."""

    name: str = "default"
    mission: dict[str, Any] = field(
        default_factory=lambda: {
            "target": list(DEFAULT_TARGET),
            "radius_m": 50.0,
            "altitude_m": 20.0,
            "collision_radius_m": 5.0,
            "max_speed_m_s": 5.0,
            "end_action": "hold",
        }
    )
    guidance: dict[str, Any] = field(default_factory=dict)
    peers: dict[str, Any] = field(default_factory=dict)
    bridge: dict[str, Any] = field(default_factory=dict)
    sim: SimSpec = SimSpec()
    duration_s: float = 600.0
    settle_s: float = 10.0

    @property
    def n(self) -> int:
        return self.sim.vehicles

    def mission_config(self) -> MissionConfig:
        """The guidance configuration every bridge will build (validated)."""
        kw = dict(self.guidance)
        for key in ("radius_m", "collision_radius_m", "max_speed_m_s"):
            if key in self.mission:
                kw[key] = self.mission[key]
        return MissionConfig(**kw)

    def with_overrides(
        self,
        vehicles: int | None = None,
        speed: float | None = None,
        duration_s: float | None = None,
        personality: str | None = None,
        simulator: str | None = None,
        dynamics: str | None = None,
    ) -> Scenario:
        sim = self.sim
        if simulator is not None:
            sim = replace(sim, simulator=simulator)
        if dynamics is not None:
            sim = replace(sim, dynamics=dynamics)
        if vehicles is not None:
            sim = replace(sim, vehicles=vehicles)
        if speed is not None:
            sim = replace(sim, speed=speed)
        if personality is not None:
            sim = replace(sim, personality=personality)
        if sim.simulator != "mock":
            sim = replace(sim, personality=sim.simulator)  # the firmware is its own kind
        out = replace(self, sim=sim)
        if duration_s is not None:
            out = replace(out, duration_s=duration_s)
        out.validate()
        return out

    def validate(self) -> None:
        s = self.sim
        check_field_types(s, "sim.")
        if isinstance(s.vehicles, bool) or not isinstance(s.vehicles, int) or s.vehicles < 1:
            raise ConfigError("sim.vehicles", s.vehicles, "must be a whole number >= 1")
        if s.simulator not in SIMULATORS:
            raise ConfigError("sim.simulator", s.simulator, f"must be {' | '.join(SIMULATORS)}")
        if s.personality not in ("px4", "ardupilot"):
            raise ConfigError("sim.personality", s.personality, "must be px4 or ardupilot")
        _positive("sim.speed", s.speed)
        _positive("harness.duration_s", self.duration_s)
        _non_negative("harness.settle_s", self.settle_s)
        if s.tau_s is not None:
            _non_negative("sim.tau_s", s.tau_s)
        if s.dynamics not in PRESETS:
            raise ConfigError("sim.dynamics", s.dynamics, f"use one of {', '.join(PRESETS)}")
        _positive("sim.spacing_m", s.spacing_m)
        if len(s.home) != 3 or not all(math.isfinite(v) for v in s.home):
            raise ConfigError("sim.home", list(s.home), "expected [LAT, LON, ALT]")
        target = self.mission.get("target")
        if not isinstance(target, (list, tuple)) or len(target) != 2:
            raise ConfigError("mission.target", target, "expected [LAT, LON]")
        cfg = self.mission_config()
        cfg.check_team(s.vehicles)
        if s.spacing_m < 2.0 * cfg.collision_radius_m:
            raise ConfigError(
                "sim.spacing_m",
                s.spacing_m,
                f"homes closer than 2 x collision radius ({2 * cfg.collision_radius_m:g} m)",
                "vehicles would start in each other's collision region",
            )


def _positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ConfigError(name, value, "must be a number > 0")
    if not math.isfinite(value):
        raise ConfigError(name, value, "must be finite")


def _non_negative(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise ConfigError(name, value, "must be a number >= 0")


def _numbers(name: str, value: Any, n: int, shape: str) -> tuple[float, ...]:
    """``value`` as ``n`` finite floats, or a ConfigError naming ``name``."""
    if (
        not isinstance(value, (list, tuple))
        or len(value) != n
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        or not all(math.isfinite(v) for v in value)
    ):
        raise ConfigError(name, value, f"expected {shape}: {n} finite numbers")
    return tuple(float(v) for v in value)


def _table(name: str, data: Any) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(name, data, "must be a table")
    return data


def _check(table: str, data: Any, allowed: set[str]) -> dict[str, Any]:
    _table(table, data)
    for key in data:
        if key not in allowed:
            raise ConfigError(
                f"{table}.{key}" if table else key,
                data[key],
                "unknown key",
                f"allowed: {', '.join(sorted(allowed))}",
            )
    return data


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    """Build and validate a scenario from TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("scenario", source, f"not valid TOML: {exc}") from None
    _check("", data, _TOP)
    if "vehicles" in data:
        raise ConfigError(
            "vehicles",
            "[[vehicles]]",
            "is written by the harness (ports are assigned per run)",
            "set [sim] vehicles = N instead",
        )
    base = Scenario()
    mission = dict(base.mission)
    mission.update(_check("mission", data.get("mission", {}), _MISSION))
    sim_t = _check("sim", data.get("sim", {}), _SIM)
    harness_t = _check("harness", data.get("harness", {}), _HARNESS)
    sim_kw: dict[str, Any] = dict(sim_t)
    if "home" in sim_kw:
        sim_kw["home"] = _numbers("sim.home", sim_kw["home"], 3, "[LAT, LON, ALT]")
    if "extra_args" in sim_kw:
        args = sim_kw["extra_args"]
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            raise ConfigError("sim.extra_args", args, "must be a list of strings (flags)")
        sim_kw["extra_args"] = tuple(args)
    if "speed" in sim_kw:
        _positive("sim.speed", sim_kw["speed"])
        sim_kw["speed"] = float(sim_kw["speed"])
    if sim_kw.get("simulator") in ("px4", "ardupilot"):
        sim_kw["personality"] = sim_kw["simulator"]
    duration_s = harness_t.get("duration_s", base.duration_s)
    _positive("harness.duration_s", duration_s)
    settle_s = harness_t.get("settle_s", base.settle_s)
    _non_negative("harness.settle_s", settle_s)
    scenario = Scenario(
        name=str(data.get("name", source if source != "<scenario>" else "scenario")),
        mission=mission,
        guidance=dict(
            _check("guidance", data.get("guidance", {}), set(MissionConfig.__dataclass_fields__))
        ),
        peers=dict(_table("peers", data.get("peers", {}))),
        bridge=dict(_table("bridge", data.get("bridge", {}))),
        sim=SimSpec(**sim_kw),
        duration_s=float(duration_s),
        settle_s=float(settle_s),
    )
    scenario.validate()
    return scenario


def load_scenario(path: str | Path | None) -> Scenario:
    """The scenario in ``path``, or the built-in default when ``path`` is None."""
    if path is None:
        s = Scenario()
        s.validate()
        return s
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("--scenario", str(p), f"cannot read: {exc.strerror}") from None
    return parse_scenario(text, source=p.stem)
