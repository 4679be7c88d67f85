"""Configuration of a mock-autopilot run: one frozen dataclass, validated once at the edge.

Ports (contract, PX4 SITL's convention without its cap): instance ``i`` has system id
``sysid_base + i``, sends to ``target_host:(base_port + i)`` from local port
``base_port + 40 + i`` and optionally streams to ``target_host:gcs_port``.

Homes: instance 0 at ``home``; the others at ``spacing_m`` apart, on a line towards
``line_bearing_deg`` (default 90 = east) or on a square grid (rows north, columns east),
converted with pymap3d so the geodesy matches the bridge's mission frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

from bridge.errors import ConfigError
from mock_autopilot.dynamics import preset
from mock_autopilot.personality import PERSONALITIES
from mock_autopilot.vehicle import VehicleConfig

__all__ = ["MockConfig"]

MAX_VEHICLES = 40  # base_port + i must stay below base_port + 40 (the send-from ports)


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

    def __post_init__(self) -> None:
        if not 1 <= self.vehicles <= MAX_VEHICLES:
            raise ConfigError("vehicles", self.vehicles, f"must be 1..{MAX_VEHICLES}")
        if self.personality not in PERSONALITIES:
            raise ConfigError(
                "personality", self.personality, "unknown", f"use one of {sorted(PERSONALITIES)}"
            )
        if not 1 <= self.base_port <= 65535 - 40 - self.vehicles:
            raise ConfigError("base_port", self.base_port, "ports base..base+40+N must fit")
        if not 0 <= self.gcs_port <= 65535:
            raise ConfigError("gcs_port", self.gcs_port, "must be 0 (off) or a UDP port")
        used = set(range(self.base_port, self.base_port + self.vehicles))
        used |= set(range(self.base_port + 40, self.base_port + 40 + self.vehicles))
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

    def offboard_port(self, instance: int) -> int:
        return self.base_port + instance

    def local_port(self, instance: int) -> int:
        return self.base_port + 40 + instance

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
        )


def _positive(field: str, value: float, upper: float) -> None:
    if not (math.isfinite(value) or value == math.inf) or not 0.0 < value <= upper:
        raise ConfigError(field, value, f"must be > 0 and <= {upper}")
