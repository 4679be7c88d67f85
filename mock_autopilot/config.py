"""Configuration of a mock-autopilot run: one frozen dataclass, validated once at the edge.

Ports (contract, PX4 SITL's convention without its cap): instance ``i`` has system id
``sysid_base + i``, sends to ``target_host:(base_port + i)`` from local port
``base_port + local_port_offset(N) + i`` and optionally streams to
``target_host:gcs_port``. The offset is PX4's 40 (14580 + i to 14540 + i) for up to 40
vehicles and ``MAX_VEHICLES`` (250) above that, so no vehicle's local port is another's
offboard port. System ids 1..250 leave 251 to 255 to ground stations (255) and other
tools.

Homes: instance 0 at ``home``; the others at ``spacing_m`` apart, on a line towards
``line_bearing_deg`` (default 90 = east) or on a square grid (rows north, columns east),
converted with pymap3d so the geodesy matches the bridge's mission frame.

Target: with ``target_lat_lon_deg`` set, a simulated ground target at instance 0's home
altitude, moving by ``TargetMotion(target_velocity_ne_m_s, target_turn_rate_deg_s)``,
and a range sensor on every vehicle (``mock_autopilot.rangesensor``); None: neither.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

from bridge.errors import ConfigError
from bridge.estimation.target import TargetMotion
from mock_autopilot.dynamics import preset
from mock_autopilot.geodesy import geodetic_to_ned
from mock_autopilot.personality import PERSONALITIES
from mock_autopilot.rangesensor import RangeModel, RangeSensorConfig, SimTarget
from mock_autopilot.state import VehicleConfig

__all__ = ["MockConfig"]

MAX_VEHICLES = 250
#: PX4 SITL's distance from an instance's offboard port to the port it sends from.
PX4_LOCAL_OFFSET = 40


def local_port_offset(vehicles: int) -> int:
    """From instance i's offboard port to its local (send-from) port, for N vehicles."""
    return PX4_LOCAL_OFFSET if vehicles <= PX4_LOCAL_OFFSET else MAX_VEHICLES


#: Fastest range sensor (simulated Hz), as for the telemetry streams.
MAX_RANGE_HZ = 1000.0


@dataclass(frozen=True)
class MockConfig:
    vehicles: int = 1
    personality: str = "px4"
    base_port: int = 14540
    gcs_port: int = 14550
    target_host: str = "127.0.0.1"
    bind_host: str = "0.0.0.0"
    speed: float = 1.0
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    spacing_m: float = 10.0
    layout: str = "line"
    line_bearing_deg: float = 90.0
    seed: int = 0
    sysid_base: int = 1
    #: Vehicle model (mock_autopilot.dynamics.PRESETS); ``tau_s`` / ``pos_noise_m``
    #: replace its values when not None.
    dynamics: str = "integrator"
    tau_s: float | None = None
    wind_ne_m_s: tuple[float, float] = (0.0, 0.0)
    pos_noise_m: float | None = None
    ekf_init_s: float | None = None
    failsafe: str = "position"
    telemetry_hz: float | None = None
    duration_s: float | None = None
    param_overrides: tuple[tuple[str, float], ...] = ()
    #: MAVLink 2 signing: 32-byte secret key (None = off); sign everything we send and
    #: drop unsigned/badly signed input unless ``allow_unsigned``.
    signing_key: bytes | None = None
    allow_unsigned: bool = False
    #: The simulated target's start (deg); None = no target and no range sensor.
    target_lat_lon_deg: tuple[float, float] | None = None
    target_velocity_ne_m_s: tuple[float, float] = (0.0, 0.0)
    #: Positive = clockwise seen from above (north towards east).
    target_turn_rate_deg_s: float = 0.0
    range_rate_hz: float = 10.0
    #: (b2 m, b1, sigma0 m^2) of the variance b1 (b2 - s)^2 + sigma0.
    range_model: tuple[float, float, float] = (50.0, 0.1, 1.0)
    range_seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.vehicles <= MAX_VEHICLES:
            raise ConfigError("vehicles", self.vehicles, f"must be 1..{MAX_VEHICLES}")
        if self.personality not in PERSONALITIES:
            raise ConfigError(
                "personality", self.personality, "unknown", f"use one of {sorted(PERSONALITIES)}"
            )
        offset = local_port_offset(self.vehicles)
        if not 1 <= self.base_port <= 65535 - offset - self.vehicles:
            raise ConfigError(
                "base_port", self.base_port, f"ports base..base+{offset}+N must fit below 65536"
            )
        if not 0 <= self.gcs_port <= 65535:
            raise ConfigError("gcs_port", self.gcs_port, "must be 0 (off) or a UDP port")
        used = set(range(self.base_port, self.base_port + self.vehicles))
        used |= {self.local_port(i) for i in range(self.vehicles)}
        if self.gcs_port in used:
            raise ConfigError(
                "gcs_port", self.gcs_port, "collides with a vehicle port", "pick another"
            )
        _positive("speed", self.speed, upper=1000.0)
        if not (math.isfinite(self.home_lat_deg) and -90.0 < self.home_lat_deg < 90.0):
            raise ConfigError("home", self.home_lat_deg, "latitude must be in (-90, 90)")
        if not (math.isfinite(self.home_lon_deg) and -180.0 <= self.home_lon_deg <= 180.0):
            raise ConfigError("home", self.home_lon_deg, "longitude must be in [-180, 180]")
        if not math.isfinite(self.home_alt_m):
            raise ConfigError("home", self.home_alt_m, "altitude must be finite")
        if not (math.isfinite(self.spacing_m) and self.spacing_m >= 0.0):
            raise ConfigError("spacing_m", self.spacing_m, "must be >= 0")
        if self.layout not in ("line", "grid"):
            raise ConfigError("layout", self.layout, "unknown", "use line or grid")
        if not 1 <= self.sysid_base <= 256 - self.vehicles:
            raise ConfigError("sysid_base", self.sysid_base, "sysid_base + N - 1 must be <= 255")
        preset(self.dynamics)
        if self.tau_s is not None and not (math.isfinite(self.tau_s) and self.tau_s >= 0.0):
            raise ConfigError("tau_s", self.tau_s, "must be >= 0 (0 = single integrator)")
        if not all(math.isfinite(w) for w in self.wind_ne_m_s):
            raise ConfigError("wind", self.wind_ne_m_s, "must be finite N,E in m/s")
        if self.pos_noise_m is not None and not (
            math.isfinite(self.pos_noise_m) and self.pos_noise_m >= 0.0
        ):
            raise ConfigError("pos_noise_m", self.pos_noise_m, "must be >= 0")
        if self.ekf_init_s is not None and not (
            math.isfinite(self.ekf_init_s) and self.ekf_init_s >= 0.0
        ):
            raise ConfigError("ekf_init_s", self.ekf_init_s, "must be >= 0")
        if self.failsafe not in ("position", "hold", "land"):
            raise ConfigError("failsafe", self.failsafe, "unknown", "use position, hold or land")
        if self.telemetry_hz is not None:
            _positive("telemetry_hz", self.telemetry_hz, upper=1000.0)
        if self.duration_s is not None:
            _positive("duration_s", self.duration_s, upper=math.inf)
        known = {p.name for p in PERSONALITIES[self.personality].params}
        for name, value in self.param_overrides:
            if name not in known:
                raise ConfigError(
                    "param", name, f"not a {self.personality} parameter here",
                    f"known: {', '.join(sorted(known))}",
                )  # fmt: skip
            if not math.isfinite(value):
                raise ConfigError("param", f"{name}={value}", "value must be finite")

        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError("signing_key", len(self.signing_key), "must be 32 bytes")
        self._check_target()

    def _check_target(self) -> None:
        if self.target_lat_lon_deg is not None:
            lat, lon = self.target_lat_lon_deg
            fix = "give --target LAT,LON in degrees"
            if not (math.isfinite(lat) and -90.0 < lat < 90.0):
                raise ConfigError("target", lat, "latitude must be in (-90, 90)", fix)
            if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
                raise ConfigError("target", lon, "longitude must be in [-180, 180]", fix)
        if not all(math.isfinite(v) for v in self.target_velocity_ne_m_s):
            raise ConfigError(
                "target_velocity", self.target_velocity_ne_m_s, "must be finite",
                "give --target-velocity VN,VE in m/s, e.g. 1.5,0",
            )  # fmt: skip
        if not math.isfinite(self.target_turn_rate_deg_s):
            raise ConfigError(
                "target_turn_rate", self.target_turn_rate_deg_s, "must be finite",
                "give --target-turn-rate in deg/s, positive = clockwise seen from above",
            )  # fmt: skip
        if not (math.isfinite(self.range_rate_hz) and 0.0 < self.range_rate_hz <= MAX_RANGE_HZ):
            raise ConfigError(
                "range_rate", self.range_rate_hz, f"must be > 0 and <= {MAX_RANGE_HZ:g}",
                "give --range-rate in measurements per simulated second",
            )  # fmt: skip
        b2, b1, sigma0 = self.range_model
        fix = "give --range-model B2,B1,SIGMA0, e.g. 50,0.1,1.0"
        if not all(math.isfinite(x) for x in self.range_model):
            raise ConfigError("range_model", self.range_model, "must be finite numbers", fix)
        if b2 <= 0.0:
            raise ConfigError("range_model", self.range_model, "b2 (m) must be > 0", fix)
        if b1 < 0.0 or sigma0 < 0.0:
            raise ConfigError(
                "range_model", self.range_model, "b1 and sigma0 (m^2) must be >= 0", fix
            )
        if isinstance(self.range_seed, bool) or not (
            isinstance(self.range_seed, int) and self.range_seed >= 0
        ):
            raise ConfigError(
                "range_seed", self.range_seed, "must be an integer >= 0", "e.g. --range-seed 7"
            )

    def sim_target(self) -> SimTarget | None:
        """The simulated target, on the ground at instance 0's home altitude (or None)."""
        if self.target_lat_lon_deg is None:
            return None
        lat, lon = self.target_lat_lon_deg
        motion = TargetMotion(
            self.target_velocity_ne_m_s, math.radians(self.target_turn_rate_deg_s)
        )
        return SimTarget(lat, lon, self.home_alt_m, motion)

    def offboard_port(self, instance: int) -> int:
        return self.base_port + instance

    def local_port(self, instance: int) -> int:
        return self.base_port + local_port_offset(self.vehicles) + instance

    def home_offset_ne_m(self, instance: int) -> tuple[float, float]:
        """North/east offset (m) of instance ``instance``'s home from instance 0's."""
        if self.layout == "grid":
            cols = max(1, math.ceil(math.sqrt(self.vehicles)))
            return ((instance // cols) * self.spacing_m, (instance % cols) * self.spacing_m)
        b = math.radians(self.line_bearing_deg)
        d = instance * self.spacing_m
        return (d * math.cos(b), d * math.sin(b))

    def vehicle_config(self, instance: int, unix_start_us: int = 0) -> VehicleConfig:
        n, e = self.home_offset_ne_m(instance)
        lat, lon, alt = pymap3d.ned2geodetic(
            n, e, 0.0, self.home_lat_deg, self.home_lon_deg, self.home_alt_m
        )
        target = self.sim_target()
        ranges = None
        if target is not None:
            ranges = RangeSensorConfig(
                target=target,
                home_ned_m=geodetic_to_ned(
                    float(lat), float(lon), float(alt),
                    target.lat_deg, target.lon_deg, target.alt_m,
                ),
                rate_hz=self.range_rate_hz,
                model=RangeModel(*self.range_model),
                seed=self.range_seed,
            )  # fmt: skip
        return VehicleConfig(
            personality=PERSONALITIES[self.personality],
            sysid=self.sysid_base + instance,
            instance=instance,
            home_lat_deg=float(lat),
            home_lon_deg=float(lon),
            home_alt_m=float(alt),
            dynamics=preset(self.dynamics),
            tau_s=self.tau_s,
            wind_ne_m_s=self.wind_ne_m_s,
            pos_noise_m=self.pos_noise_m,
            ekf_init_s=self.ekf_init_s,
            failsafe=self.failsafe,
            telemetry_hz=self.telemetry_hz,
            seed=self.seed,
            unix_start_us=unix_start_us,
            param_overrides=self.param_overrides,
            ranges=ranges,
        )


def _positive(field: str, value: float, upper: float) -> None:
    if not (math.isfinite(value) or value == math.inf) or not 0.0 < value <= upper:
        raise ConfigError(field, value, f"must be > 0 and <= {upper}")
