"""Daemon configuration: one frozen dataclass, built once at the edge, validated there.

Sources, in increasing priority: the built-in defaults of :class:`BridgeConfig`, a scenario
TOML file (``--scenario FILE --vehicle I``), then command-line flags. The scenario schema is
documented in ``docs/bridge.md``; :func:`config_from_scenario` is its reference reader.

All durations and rates are in *simulation* seconds (the autopilot's clock). The daemon
reads wall time and multiplies it by ``time_scale`` (set it to the simulator's speed
factor), so timeouts and re-send rates hold in the autopilot's time at any speed.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

from bridge import drift
from bridge.drift import DRIFT_SOURCES
from bridge.errors import ConfigError
from bridge.fieldtypes import check_field_types
from bridge.guidance import MissionConfig
from bridge.mavlink.link import parse_url
from bridge.mavlink.signing import read_signing_key_file

EndAction = Literal["hold", "land", "rtl"]
END_ACTIONS: tuple[str, ...] = ("hold", "land", "rtl")


@dataclass(frozen=True)
class HostPort:
    """A UDP endpoint, ``HOST:PORT``."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.host}:{self.port}"

    def as_tuple(self) -> tuple[str, int]:
        return (self.host, self.port)


def parse_host_port(field_name: str, text: str) -> HostPort:
    """Parse ``HOST:PORT`` (port 0 allowed: the OS picks one)."""
    host, sep, port_text = str(text).rpartition(":")
    if not sep or not host:
        raise ConfigError(field_name, text, "expected HOST:PORT", "e.g. 127.0.0.1:15540")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(
            field_name, text, "port is not a number", "e.g. 127.0.0.1:15540"
        ) from None
    if not 0 <= port <= 65535:
        raise ConfigError(field_name, text, "port must be in 0..65535")
    return HostPort(host.strip("[]"), port)


def parse_floats(
    field_name: str, text: str | list[Any] | tuple[Any, ...], count: int
) -> tuple[float, ...]:
    """Parse ``A,B[,C]`` (or a TOML array) into exactly ``count`` finite floats."""
    parts: list[Any] = list(text) if isinstance(text, (list, tuple)) else str(text).split(",")
    if len(parts) != count:
        names = "LAT,LON" if count == 2 else "LAT,LON,ALT"
        raise ConfigError(field_name, text, f"expected {count} numbers", f"write {names}")
    try:
        values = tuple(float(p) for p in parts)
    except (TypeError, ValueError):
        raise ConfigError(field_name, text, "not a list of numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(field_name, text, "numbers must be finite")
    return values


TARGET_MODELS = ("static", "cv", "ct")

#: The lowest re-send rate: when no position comes, PX4 (COM_OF_LOSS_T, 1 s) still sees
#: several setpoints a second, room for lost datagrams.
RESEND_MIN_HZ = 4.0


@dataclass(frozen=True)
class BridgeConfig:
    """Everything one ``nf-bridge`` process needs. Units are in the names."""

    connect: str
    target_lat_deg: float
    target_lon_deg: float
    mission: MissionConfig = field(default_factory=MissionConfig)
    altitude_m: float = 20.0
    origin_lla: tuple[float, float, float] | None = None
    vehicle_index: int | None = None
    peer_listen: HostPort | None = None
    peers: tuple[HostPort, ...] = ()
    peer_broadcast_port: int | None = None
    peer_broadcast_addr: str = "255.255.255.255"
    peer_rate_hz: float = 10.0
    peer_timeout_s: float = 2.0
    # A peer that fell silent is avoided at its last position for this long after it
    # left the team (inf: for the rest of the flight; 0: forgotten at once).
    obstacle_memory_s: float = math.inf
    log_path: Path | None = None
    end_action: EndAction = "hold"
    time_scale: float = 1.0
    heartbeat_wait_s: float = 30.0
    link_timeout_s: float = 3.0
    # 10 samples at 10 Hz: a 40 % lossy link loses 10 in a row about every 3 minutes per
    # vehicle, 5 (the 0.5 s before) every 10 s; PX4 gives its setpoint stream the same 1 s.
    position_timeout_s: float = 1.0
    position_rate_hz: float = 10.0
    # A setpoint goes out with every own position; the last one is re-sent only when none
    # went out for 1/resend_rate_hz, i.e. when samples stop or come late. Re-sending
    # between samples carried nothing new and cost a wake-up each. None: ``resend_hz``.
    resend_rate_hz: float | None = None
    resume_after_link_loss: bool = False
    geofence_radius_m: float = 1000.0
    climb_speed_m_s: float = 2.0
    altitude_gain_1_s: float = 0.5
    altitude_tolerance_m: float = 1.0
    startup_timeout_s: float = 180.0
    # Cancel a steady velocity-tracking error (bridge/drift.py); off unless asked for.
    drift_compensation: bool = False
    drift_tau_s: float | None = None  # None: bridge.drift.DEFAULT_TAU_S[drift_source]
    drift_max_m_s: float | None = None  # None: bridge.drift.DEFAULT_MAX_M_S[drift_source]
    # What the drift is measured from: the autopilot's reported velocity, or the velocity of
    # its reported position (PX4 SIH's velocity estimate misses most of its motion).
    drift_source: str = "velocity"
    # Range-only tracking (bridge/tracking.py): the target is estimated from ranges, the
    # target above is then the prior's mean and target_prior_sigma_m its spread.
    estimate: bool = False
    target_prior_sigma_m: float = 30.0
    target_model: str = "static"  # static | cv | ct: fixed, constant velocity, turning
    range_source: str = "autopilot"  # or udpin:HOST:PORT where a ranging driver sends
    # How long ranges wait for the peers' (team clock) before they are fused; None: 0.1 s
    # of wall time (time_scale x 0.1 s), at least 0.3 s (``fusion_lag_s``).
    range_lag_s: float | None = None
    # MAVLink 2 signing (docs/bridge.md, "Signing"): the key file, and the 32-byte key
    # read from it here, at the edge (never shown: repr=False).
    signing_key_file: Path | None = None
    signing_key: bytes | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_field_types(self)
        if self.signing_key_file is not None and self.signing_key is None:
            key = read_signing_key_file(Path(self.signing_key_file))
            object.__setattr__(self, "signing_key", key)
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError("signing_key", f"{len(self.signing_key)} bytes", "must be 32 bytes")
        if not isinstance(self.connect, str) or not self.connect:
            raise ConfigError("connect", self.connect, "is required", "e.g. udpin:0.0.0.0:14540")
        parse_url(self.connect)  # a bad URL is a configuration error, found here
        if not -90.0 <= self.target_lat_deg <= 90.0:
            raise ConfigError("target", self.target_lat_deg, "latitude must be in -90..90")
        if not -180.0 <= self.target_lon_deg <= 180.0:
            raise ConfigError("target", self.target_lon_deg, "longitude must be in -180..180")
        if self.end_action not in END_ACTIONS:
            raise ConfigError("end_action", self.end_action, "unknown", "use hold, land or rtl")
        positive = (
            "altitude_m",
            "peer_rate_hz",
            "peer_timeout_s",
            "time_scale",
            "heartbeat_wait_s",
            "link_timeout_s",
            "position_timeout_s",
            "position_rate_hz",
            "climb_speed_m_s",
            "altitude_gain_1_s",
            "altitude_tolerance_m",
            "startup_timeout_s",
            "target_prior_sigma_m",
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(name, value, "must be a number")
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, value, "must be a finite number > 0")
        for name in ("drift_tau_s", "drift_max_m_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(name, value, "must be a finite number > 0")
        if self.drift_source not in DRIFT_SOURCES:
            raise ConfigError(
                "drift_source", self.drift_source, "unknown", f"use {' or '.join(DRIFT_SOURCES)}"
            )
        if self.resend_rate_hz is not None and not self.resend_rate_hz >= RESEND_MIN_HZ:
            raise ConfigError(
                "resend_rate_hz",
                self.resend_rate_hz,
                f"must be >= {RESEND_MIN_HZ:g} Hz",
                "PX4 leaves OFFBOARD after 1 s without a setpoint (COM_OF_LOSS_T); "
                "4 a second, when no position comes, leave room for lost datagrams",
            )
        # A report carries one own fix, so reports come at most as fast as the fixes.
        report_hz = min(self.peer_rate_hz, self.position_rate_hz)
        if self.peer_timeout_s <= 1.0 / report_hz:
            raise ConfigError(
                "peer_timeout_s",
                self.peer_timeout_s,
                f"must exceed one peer period (1/{report_hz:g} Hz: the lower of the peer "
                "and position rates)",
                "use at least 3 periods",
            )
        memory = self.obstacle_memory_s
        if isinstance(memory, bool) or not isinstance(memory, (int, float)) or not memory >= 0:
            raise ConfigError(
                "obstacle_memory_s", memory, "must be a number >= 0 (inf: keep for good)"
            )
        if self.geofence_radius_m <= self.mission.radius_m:
            raise ConfigError(
                "geofence_radius_m",
                self.geofence_radius_m,
                f"must exceed the sweet-spot radius {self.mission.radius_m:g} m",
            )
        if self.peer_broadcast_port is not None and not 1 <= self.peer_broadcast_port <= 65535:
            raise ConfigError("peer_broadcast_port", self.peer_broadcast_port, "must be 1..65535")
        if self.vehicle_index is not None and self.vehicle_index < 0:
            raise ConfigError("vehicle", self.vehicle_index, "must be >= 0")
        lag = self.range_lag_s
        if lag is not None and (isinstance(lag, bool) or not isinstance(lag, (int, float))
                                or not (math.isfinite(lag) and lag > 0)):  # fmt: skip
            raise ConfigError("range_lag_s", lag, "must be a finite number > 0 (seconds)")
        if self.target_model not in TARGET_MODELS:
            raise ConfigError(
                "target_model", self.target_model, "unknown", f"use {', '.join(TARGET_MODELS)}"
            )
        if self.range_source != "autopilot":
            try:
                kind = parse_url(self.range_source).kind
            except ConfigError as exc:
                raise ConfigError(
                    "range_source", self.range_source, exc.problem, "e.g. udpin:127.0.0.1:15600"
                ) from None
            if kind != "udpin":
                raise ConfigError(
                    "range_source",
                    self.range_source,
                    "must be autopilot or a UDP address to listen on",
                    "e.g. udpin:127.0.0.1:15600",
                )

    @property
    def fusion_lag_s(self) -> float:
        """The exchange's lag: as given, else 0.1 s of wall time, at least 0.3 s. A
        moving target's estimate is carried that far forward on its velocity before
        guidance flies on it (a turning one at 4x: 0 of 3 flights met the criteria with
        1 s, 2 of 2 with 0.4 s), and a report later than it is dropped (a fixed target's
        is fused on arrival)."""
        if self.range_lag_s is not None:
            return float(self.range_lag_s)
        return max(0.3, 0.1 * self.time_scale)

    @property
    def drift_time_constant_s(self) -> float:
        """The drift estimate's low pass: as given, else the source's default (5 s for the
        reported velocity, 1 s for the reported position: ``bridge.drift.DEFAULT_TAU_S``)."""
        return drift.settings(self.drift_source, self.drift_tau_s, self.drift_max_m_s)[0]

    @property
    def resend_hz(self) -> float:
        """The re-send rate in force: ``resend_rate_hz``, by default a gap of two positions
        (5 Hz at the default 10 Hz), never below ``RESEND_MIN_HZ``."""
        if self.resend_rate_hz is not None:
            return self.resend_rate_hz
        return max(RESEND_MIN_HZ, self.position_rate_hz / 2.0)

    @property
    def drift_limit_m_s(self) -> float:
        """The largest drift cancelled: as given, else the source's default (2 m/s for the
        reported velocity, 0.5 m/s for the reported position: ``DEFAULT_MAX_M_S``)."""
        return drift.settings(self.drift_source, self.drift_tau_s, self.drift_max_m_s)[1]

    @property
    def log_name(self) -> str:
        """Short vehicle label for text logs before the system id is known."""
        return f"v{self.vehicle_index}" if self.vehicle_index is not None else "v?"


# Keys a scenario's [mission] table may hold, mapped to BridgeConfig / MissionConfig fields.
_MISSION_TO_GUIDANCE = {
    "radius_m": "radius_m",
    "collision_radius_m": "collision_radius_m",
    "max_speed_m_s": "max_speed_m_s",
}
_BRIDGE_FIELDS = {f.name for f in fields(BridgeConfig)}
# What [bridge] may set: every field but those with a place of their own ([mission]
# target and origin, [[vehicles]] connect and peer_listen, [peers], [security]) or no
# TOML form.
_BRIDGE_TABLE_KEYS = _BRIDGE_FIELDS - {
    "connect", "mission", "peers", "peer_listen", "target_lat_deg", "target_lon_deg",
    "origin_lla", "vehicle_index", "signing_key", "signing_key_file",
}  # fmt: skip
_GUIDANCE_FIELDS = {f.name for f in fields(MissionConfig)}
_VEHICLE_KEYS = {"connect", "peer_listen", "log", "altitude_m", "range_source"}
_PEER_KEYS = {
    "rate_hz", "timeout_s", "obstacle_memory_s", "broadcast_port", "broadcast_addr", "unicast"
}  # fmt: skip
_MISSION_KEYS = {
    "target",
    "origin",
    "altitude_m",
    "end_action",
    "geofence_radius_m",
    *_MISSION_TO_GUIDANCE,
}


def _check_keys(table_name: str, table: dict[str, Any], allowed: set[str]) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(
                f"{table_name}.{key}", table[key], "unknown key", f"allowed: {sorted(allowed)}"
            )


def _path(name: str, value: Any) -> Path:
    if not isinstance(value, str) or not value:
        raise ConfigError(name, value, "must be a file path (a string)")
    return Path(value)


def config_from_scenario(path: Path, vehicle_index: int, **overrides: Any) -> BridgeConfig:
    """Build the configuration of vehicle ``vehicle_index`` from a scenario TOML file.

    ``overrides`` are BridgeConfig fields (flags given on the command line) and win over
    the file. Unknown keys inside the tables read here are errors (they are typos);
    other top-level tables (for the mock or the harness) are ignored.
    """
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError("scenario", str(path), f"cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("scenario", str(path), f"not valid TOML: {exc}") from None
    mission = data.get("mission", {})
    security_t = data.get("security", {})
    _check_keys("security", security_t, {"signing_key_file"})
    peers_t = data.get("peers", {})
    bridge_t = data.get("bridge", {})
    guidance_t = data.get("guidance", {})
    vehicles = data.get("vehicles", [])
    _check_keys("mission", mission, _MISSION_KEYS)
    _check_keys("peers", peers_t, _PEER_KEYS)
    _check_keys("bridge", bridge_t, _BRIDGE_TABLE_KEYS)
    _check_keys("guidance", guidance_t, _GUIDANCE_FIELDS)
    if not isinstance(vehicles, list) or not vehicles:
        raise ConfigError("vehicles", vehicles, "the scenario lists no [[vehicles]]")
    if not 0 <= vehicle_index < len(vehicles):
        raise ConfigError(
            "vehicle", vehicle_index, f"the scenario has vehicles 0..{len(vehicles) - 1}"
        )
    for i, v in enumerate(vehicles):
        _check_keys(f"vehicles[{i}]", v, _VEHICLE_KEYS)
    me = vehicles[vehicle_index]

    kw: dict[str, Any] = {}
    if "signing_key_file" in security_t:
        kw["signing_key_file"] = _path("security.signing_key_file", security_t["signing_key_file"])
    for key, value in bridge_t.items():
        kw[key] = _path("bridge.log_path", value) if key == "log_path" else value
    guidance_kw: dict[str, Any] = dict(guidance_t)
    for key, gkey in _MISSION_TO_GUIDANCE.items():
        if key in mission:
            guidance_kw[gkey] = mission[key]
    if "target" in mission:
        kw["target_lat_deg"], kw["target_lon_deg"] = parse_floats("target", mission["target"], 2)
    if "origin" in mission:
        kw["origin_lla"] = parse_floats("origin", mission["origin"], 3)
    for key in ("altitude_m", "end_action", "geofence_radius_m"):
        if key in mission:
            kw[key] = mission[key]
    if "rate_hz" in peers_t:
        kw["peer_rate_hz"] = peers_t["rate_hz"]
    if "timeout_s" in peers_t:
        kw["peer_timeout_s"] = peers_t["timeout_s"]
    if "obstacle_memory_s" in peers_t:
        kw["obstacle_memory_s"] = peers_t["obstacle_memory_s"]
    if "broadcast_port" in peers_t:
        kw["peer_broadcast_port"] = peers_t["broadcast_port"]
    if "broadcast_addr" in peers_t:
        kw["peer_broadcast_addr"] = peers_t["broadcast_addr"]
    if "connect" not in me:
        raise ConfigError(f"vehicles[{vehicle_index}].connect", None, "is required")
    kw["connect"] = me["connect"]
    if "altitude_m" in me:
        kw["altitude_m"] = me["altitude_m"]
    if "log" in me:
        kw["log_path"] = _path(f"vehicles[{vehicle_index}].log", me["log"])
    if "range_source" in me:
        kw["range_source"] = me["range_source"]
    if "peer_listen" in me:
        kw["peer_listen"] = parse_host_port(
            f"vehicles[{vehicle_index}].peer_listen", me["peer_listen"]
        )
    # Unicast to every other vehicle's listen address unless the file says otherwise.
    if peers_t.get("unicast", True):
        kw["peers"] = tuple(
            parse_host_port(f"vehicles[{i}].peer_listen", v["peer_listen"])
            for i, v in enumerate(vehicles)
            if i != vehicle_index and "peer_listen" in v
        )
    kw["vehicle_index"] = vehicle_index
    guidance_over = overrides.pop("guidance", {})
    guidance_kw.update(guidance_over)
    kw["mission"] = MissionConfig(**guidance_kw)
    kw.update(overrides)
    if "target_lat_deg" not in kw:
        raise ConfigError("mission.target", None, "is required", "target = [LAT, LON]")
    return BridgeConfig(**kw)


def with_overrides(cfg: BridgeConfig, **overrides: Any) -> BridgeConfig:
    """A copy of ``cfg`` with some fields replaced (validated again)."""
    return replace(cfg, **overrides)
