"""``mock-autopilot``: simulated PX4 / ArduPilot vehicles speaking MAVLink 2 over UDP."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from collections.abc import Sequence
from typing import Any

from bridge.errors import BridgeError, ConfigError
from bridge.mavlink.signing import parse_signing_key
from mock_autopilot.config import MAX_VEHICLES, MockConfig, local_port_offset
from mock_autopilot.dynamics import PRESETS
from mock_autopilot.errors import PortInUseError
from mock_autopilot.server import MockServer, run

__all__ = ["build_parser", "config_from_args", "main"]

log = logging.getLogger("mock_autopilot")

EXIT_CONFIG = 2
DEFAULT_GCS_PORT = 14550
EXIT_PORT = 3


def _floats(text: str, n: int, name: str, fix: str = "") -> tuple[float, ...]:
    parts = text.split(",")
    if len(parts) != n:
        raise ConfigError(name, text, f"expected {n} comma-separated numbers", fix)
    try:
        return tuple(float(p) for p in parts)
    except ValueError:
        raise ConfigError(name, text, "not a number", fix) from None


def _float(text: str, name: str, fix: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ConfigError(name, text, "not a number", fix) from None


def _int(text: str, name: str, fix: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfigError(name, text, "not an integer", fix) from None


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise ConfigError("param", text, "expected NAME=VALUE", "e.g. --param COM_OF_LOSS_T=2")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise ConfigError("param", text, "value is not a number") from None


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show defaults, except where the help already explains them or there is none."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default in (None, [], False, argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mock-autopilot",
        description=(
            "Simulate N multirotors that speak MAVLink 2 over UDP like PX4 SITL or "
            "ArduPilot Copter SITL. Instance i has system id SYSID_BASE+i, sends to "
            "127.0.0.1:(BASE_PORT+i) from local port BASE_PORT+40+i (BASE_PORT+250+i "
            "above 40 vehicles), and answers "
            "whoever talks to it there. All times (time_boot_ms, timeouts, telemetry "
            "rates) are simulated time, which runs SPEED times faster than the wall clock."
        ),
        formatter_class=_HelpFormatter,
    )
    g = p.add_argument_group("vehicles and ports")
    g.add_argument(
        "--vehicles", type=int, default=1, help=f"number of vehicles (1..{MAX_VEHICLES})"
    )
    g.add_argument(
        "--personality",
        choices=["px4", "ardupilot"],
        default="px4",
        help="autopilot behaviour: PX4 v1.16 multicopter or ArduPilot Copter 4.x",
    )
    g.add_argument(
        "--base-port",
        type=int,
        default=14540,
        help="offboard port of instance 0 (instance i: BASE_PORT+i)",
    )
    g.add_argument(
        "--gcs-port",
        type=int,
        default=None,
        help="also stream every vehicle to 127.0.0.1:GCS_PORT (0 = off; default 14550, "
        "turned off with a warning when 14550 is a vehicle port, i.e. more than 10 "
        "vehicles at the default base port)",
    )
    g.add_argument(
        "--target-host",
        default="127.0.0.1",
        help="host the vehicles stream to before a peer has spoken",
    )
    g.add_argument("--bind-host", default="0.0.0.0", help="local address the sockets bind to")
    g.add_argument("--sysid-base", type=int, default=1, help="system id of instance 0")
    g = p.add_argument_group("simulation")
    g.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="simulation speed factor (simulated seconds per wall second)",
    )
    g.add_argument(
        "--duration",
        type=float,
        default=None,
        help="exit after this many simulated seconds (default: run until signalled)",
    )
    g.add_argument(
        "--home",
        default="47.397742,8.545594,488.0",
        help="LAT,LON,ALT (deg, deg, m AMSL) of instance 0's home",
    )
    g.add_argument(
        "--spacing-m", type=float, default=10.0, help="distance between neighbouring homes (m)"
    )
    g.add_argument(
        "--layout",
        choices=["line", "grid"],
        default="line",
        help="homes on a line (towards --line-bearing) or a square grid (N rows, E cols)",
    )
    g.add_argument(
        "--line-bearing",
        type=float,
        default=90.0,
        help="bearing of the line of homes, degrees from north (90 = east)",
    )
    g.add_argument("--seed", type=int, default=0, help="seed of the noise generators")
    g.add_argument(
        "--telemetry-hz",
        type=float,
        default=None,
        help="rate of LOCAL_POSITION_NED and GLOBAL_POSITION_INT (simulated Hz; "
        "default: the personality's, PX4 50, ArduPilot 2 until asked)",
    )
    g = p.add_argument_group("dynamics and faults")
    g.add_argument(
        "--dynamics",
        choices=list(PRESETS),
        default="integrator",
        help="vehicle model: integrator (default, the paper's q' = u), px4-sih or "
        "arducopter-sitl (fitted to the real firmware: docs/mock_autopilot.md, Calibration)",
    )
    g.add_argument(
        "--tau-s",
        type=float,
        default=None,
        help="first-order velocity time constant (s); default: the model's (integrator: 0 = v = u)",
    )
    g.add_argument("--wind", default="0,0", help="constant wind drift N,E (m/s) while airborne")
    g.add_argument(
        "--pos-noise-m",
        type=float,
        default=None,
        help="std. dev. of white Gaussian noise on reported positions (m, per axis); "
        "default: the model's (integrator: 0)",
    )
    g.add_argument(
        "--ekf-init-s",
        type=float,
        default=None,
        help="estimator initialisation time after boot (simulated s; default PX4 1, ArduPilot 5)",
    )
    g.add_argument(
        "--failsafe",
        choices=["position", "hold", "land"],
        default="position",
        help="PX4 action when offboard setpoints stop for COM_OF_LOSS_T (COM_OBL_RC_ACT): "
        "position (PX4 v1.16's default; with no RC it shows POSCTL and descends to a "
        "landing, as the real SITL does), hold (AUTO.LOITER) or land (AUTO.LAND)",
    )
    g.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a personality parameter at boot (repeatable)",
    )
    g = p.add_argument_group(
        "target and range sensor",
        "A simulated ground target, and on every vehicle a sensor of its slant range to "
        "it, sent as DISTANCE_SENSOR (bridge/mavlink/ranges.py) wherever the vehicle's "
        "telemetry goes (docs/mock_autopilot.md, 'Target and range sensor'). Times are "
        "simulated time; without --target there is neither. A value starting with a minus "
        "needs the = form, e.g. --target=-33.86,151.21 or --target-velocity=-1,0 (else it "
        "is read as a flag).",
    )
    g.add_argument(
        "--target",
        default=None,
        metavar="LAT,LON",
        help="start of the target (deg); it is on the ground at instance 0's home altitude",
    )
    g.add_argument(
        "--target-velocity",
        default=None,
        metavar="VN,VE",
        help="target velocity north, east at t = 0 (m/s; default 0,0: it stands still)",
    )
    g.add_argument(
        "--target-turn-rate",
        default=None,
        metavar="DEG_S",
        help="constant turn rate of the target's velocity (deg/s, positive = clockwise "
        "seen from above; default 0)",
    )
    g.add_argument(
        "--range-rate",
        default=None,
        metavar="HZ",
        help="range measurements per simulated second, per vehicle, on the ground too (default 10)",
    )
    g.add_argument(
        "--range-model",
        default=None,
        metavar="B2,B1,SIGMA0",
        help="range noise: z = s + sqrt(b1 (b2 - s)^2 + sigma0) n at slant range s, with "
        "b2 in m and sigma0 in m^2 (default 50,0.1,1.0: the mission's radius_m, b1, "
        "sigma0_m2)",
    )
    g.add_argument(
        "--range-seed",
        default=None,
        metavar="S",
        help="seed of the range noise; vehicle i draws from numpy's Generator seeded with "
        "(S, i) (default 0)",
    )
    g = p.add_argument_group("signing")
    g.add_argument(
        "--signing-key",
        default=None,
        metavar="KEY",
        help="enable MAVLink 2 signing: 64 hex digits (the 32-byte key) or a passphrase "
        "(key = SHA-256 of it, as MAVProxy's 'signing setup' does); outgoing frames are "
        "signed, unsigned or badly signed input is dropped",
    )
    g.add_argument(
        "--allow-unsigned",
        action="store_true",
        help="with --signing-key, still accept unsigned input (outgoing stays signed)",
    )
    p.add_argument(
        "--log-level",
        default="WARNING",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log verbosity (stderr)",
    )
    return p


def config_from_args(args: argparse.Namespace) -> MockConfig:
    lat, lon, alt = _floats(args.home, 3, "home")
    wind_n, wind_e = _floats(args.wind, 2, "wind")
    gcs_port = args.gcs_port
    if gcs_port is None:
        gcs_port = DEFAULT_GCS_PORT
        vehicle_ports = set(range(args.base_port, args.base_port + args.vehicles))
        vehicle_ports |= {p + local_port_offset(args.vehicles) for p in vehicle_ports}
        if gcs_port in vehicle_ports:
            log.warning(
                "GCS stream off: port %d is a vehicle port with %d vehicles from %d "
                "(pass --gcs-port to choose another)",
                gcs_port, args.vehicles, args.base_port,
            )  # fmt: skip
            gcs_port = 0
    return MockConfig(
        vehicles=args.vehicles,
        personality=args.personality,
        base_port=args.base_port,
        gcs_port=gcs_port,
        target_host=args.target_host,
        bind_host=args.bind_host,
        speed=args.speed,
        home_lat_deg=lat,
        home_lon_deg=lon,
        home_alt_m=alt,
        spacing_m=args.spacing_m,
        layout=args.layout,
        line_bearing_deg=args.line_bearing,
        seed=args.seed,
        sysid_base=args.sysid_base,
        dynamics=args.dynamics,
        tau_s=args.tau_s,
        wind_ne_m_s=(wind_n, wind_e),
        pos_noise_m=args.pos_noise_m,
        ekf_init_s=args.ekf_init_s,
        failsafe=args.failsafe,
        telemetry_hz=args.telemetry_hz,
        duration_s=args.duration,
        param_overrides=tuple(_param(t) for t in args.param),
        signing_key=_signing_key(args.signing_key),
        allow_unsigned=args.allow_unsigned,
        **_target_fields(args),
    )


def _target_fields(args: argparse.Namespace) -> dict[str, Any]:
    """MockConfig's target and range-sensor fields from their flags (checked there)."""
    given = {
        "target_velocity": args.target_velocity,
        "target_turn_rate": args.target_turn_rate,
        "range_rate": args.range_rate,
        "range_model": args.range_model,
        "range_seed": args.range_seed,
    }
    if args.target is None:
        for name, text in given.items():
            if text is not None:
                flag = "--" + name.replace("_", "-")
                raise ConfigError(
                    name, text, "has no effect without --target",
                    f"give --target LAT,LON too, or drop {flag}",
                )  # fmt: skip
        return {}
    lat, lon = _floats(args.target, 2, "target", "give --target LAT,LON in degrees")
    out: dict[str, Any] = {"target_lat_lon_deg": (lat, lon)}
    if args.target_velocity is not None:
        out["target_velocity_ne_m_s"] = _floats(
            args.target_velocity, 2, "target_velocity", "give --target-velocity VN,VE in m/s"
        )
    if args.target_turn_rate is not None:
        out["target_turn_rate_deg_s"] = _float(
            args.target_turn_rate, "target_turn_rate", "give --target-turn-rate in deg/s"
        )
    if args.range_rate is not None:
        out["range_rate_hz"] = _float(args.range_rate, "range_rate", "give --range-rate in Hz")
    if args.range_model is not None:
        out["range_model"] = _floats(
            args.range_model, 3, "range_model",
            "give --range-model B2,B1,SIGMA0, e.g. 50,0.1,1.0",
        )  # fmt: skip
    if args.range_seed is not None:
        out["range_seed"] = _int(
            args.range_seed, "range_seed", "give --range-seed S, an integer >= 0"
        )
    return out


def _signing_key(text: str | None) -> bytes | None:
    return None if text is None else parse_signing_key(text)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"mock-autopilot: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG

    def ready(server: MockServer) -> None:
        log.info(
            "%d %s vehicle(s) up: sysid %d.., sending to %s:%d.., from port %d.., speed %g",
            cfg.vehicles,
            cfg.personality,
            cfg.sysid_base,
            cfg.target_host,
            cfg.base_port,
            cfg.local_port(0),
            cfg.speed,
        )
        if cfg.target_lat_lon_deg is not None:
            log.info(
                "target from %.7f,%.7f at %.1f m, velocity %s m/s, turning %g deg/s; "
                "ranges at %g Hz, model %s, seed %d",
                *cfg.target_lat_lon_deg, cfg.home_alt_m, cfg.target_velocity_ne_m_s,
                cfg.target_turn_rate_deg_s, cfg.range_rate_hz, cfg.range_model, cfg.range_seed,
            )  # fmt: skip

    try:
        asyncio.run(run(cfg, ready))
    except PortInUseError as exc:
        print(f"mock-autopilot: error: {exc}", file=sys.stderr)
        return EXIT_PORT
    except BridgeError as exc:
        print(f"mock-autopilot: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
