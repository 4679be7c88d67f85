"""``nf-bridge``: one offboard controller daemon per vehicle (entry point ``main``).

Turns flags or a scenario file into a :class:`bridge.config.BridgeConfig`, runs the
:class:`bridge.daemon.Daemon` until SIGINT/SIGTERM, and turns errors into one line and an
exit code: 0 stopped by a signal (end action done), 1 start-up failed, 2 bad
configuration, 3 geofence breached (end action done).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from bridge.config import (
    END_ACTIONS,
    BridgeConfig,
    config_from_scenario,
    parse_floats,
    parse_host_port,
)
from bridge.drift import DRIFT_SOURCES
from bridge.errors import BridgeError, ConfigError
from bridge.guidance import MissionConfig
from bridge.guidance.config import LAWS, SPACING_PUSHES

EXIT_CONFIG = 2

DESCRIPTION = """\
Fly one vehicle of a target-tracking team over MAVLink: wait for the autopilot, take off
(PX4: OFFBOARD; ArduPilot Copter: GUIDED), then fly the navigation-function guidance that
puts the team evenly spaced on a circle of --radius metres around --target, sharing
positions with the other bridges (--peer / --peer-broadcast). SIGINT or SIGTERM runs the
--end-action and exits 0 within 2 s.

The mission comes from flags, or from --scenario FILE --vehicle I (flags given as well
override the file). Durations and rates are in simulation seconds: pass --time-scale F when
the simulator runs at --speed F.
"""

EPILOG = """\
example (vehicle 0 of the mock, five bridges on one machine):
  mock-autopilot --vehicles 5
  nf-bridge --connect udpin:0.0.0.0:14540 --target 47.3980,8.5460 --radius 50 \\
      --altitude 20 --peer-listen 127.0.0.1:15600 --peer 127.0.0.1:15600 \\
      --peer 127.0.0.1:15601 --peer 127.0.0.1:15602 --peer 127.0.0.1:15603 \\
      --peer 127.0.0.1:15604
  (vehicle i: --connect udpin:0.0.0.0:1454<i> --peer-listen 127.0.0.1:1560<i>, same --peer list;
  a bridge ignores its own reports)

exit codes: 0 stopped by signal, 1 start-up failed, 2 bad configuration, 3 geofence breach
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nf-bridge",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    m = p.add_argument_group("mission")
    m.add_argument(
        "--connect",
        metavar="URL",
        help="autopilot link: udpin:HOST:PORT (listen; e.g. udpin:0.0.0.0:14540), "
        "udpout:HOST:PORT, tcp:HOST:PORT (ArduPilot SITL: tcp:127.0.0.1:5760) or a serial "
        "port /dev/ttyACM0[,BAUD] (default 57600 baud)",
    )
    m.add_argument("--target", metavar="LAT,LON", help="target position, degrees")
    m.add_argument("--radius", type=float, metavar="M", help="sweet-spot radius b2 (default 50)")
    m.add_argument(
        "--altitude", type=float, metavar="M", help="flight altitude above home (default 20)"
    )
    m.add_argument(
        "--collision-radius",
        type=float,
        metavar="M",
        help="no two vehicles closer than this, delta_1 (default 5)",
    )
    m.add_argument(
        "--max-speed", type=float, metavar="M_S", help="horizontal speed limit (default 5)"
    )
    m.add_argument(
        "--law",
        choices=LAWS,
        help="control law: shaped (default: NF direction in metres, acceleration- and "
        "closing-speed-limited, docs/guidance.md) or unit (the first law, for comparison; "
        "scenario [guidance] law)",
    )
    m.add_argument(
        "--spacing-push",
        choices=SPACING_PUSHES,
        help="shaped law: the spacing term pushes along the circle only (tangential), "
        "along the chords (chord: the law before), or auto (default: tangential unless "
        "the slots are closer than sensing + collision radius; scenario [guidance] "
        "spacing_push)",
    )
    m.add_argument(
        "--accel",
        type=float,
        metavar="M_S2",
        help="shaped law: the command's acceleration limit (default 1.5; below the "
        "vehicle's own, and below 1.73 so that no command reverses)",
    )
    m.add_argument(
        "--origin",
        metavar="LAT,LON,ALT",
        help="mission-frame origin, ALT metres above mean sea level "
        "(default: the target at home altitude)",
    )
    m.add_argument(
        "--end-action",
        choices=END_ACTIONS,
        help="on SIGINT/SIGTERM or geofence breach: hold (loiter), land or rtl (default hold)",
    )
    m.add_argument(
        "--geofence",
        type=float,
        metavar="M",
        help="max horizontal distance from the target (default 1000)",
    )
    m.add_argument(
        "--scenario",
        type=Path,
        metavar="FILE",
        help="scenario TOML (schema in docs/bridge.md); needs --vehicle",
    )
    m.add_argument("--vehicle", type=int, metavar="I", help="index into the scenario's vehicles")
    q = p.add_argument_group("peers")
    q.add_argument(
        "--peer-listen",
        metavar="HOST:PORT",
        help="receive peer reports here (e.g. 127.0.0.1:15600, 0.0.0.0:15600)",
    )
    q.add_argument(
        "--peer",
        action="append",
        metavar="HOST:PORT",
        default=None,
        help="send own reports to this peer (repeatable; own address is harmless)",
    )
    q.add_argument(
        "--peer-broadcast",
        type=int,
        metavar="PORT",
        help="also send to and receive from broadcast UDP PORT",
    )
    q.add_argument(
        "--peer-broadcast-addr", metavar="ADDR", help="broadcast address (default 255.255.255.255)"
    )
    q.add_argument("--peer-rate", type=float, metavar="HZ", help="report rate (default 10)")
    q.add_argument(
        "--peer-timeout",
        type=float,
        metavar="S",
        help="drop a peer not heard for this long (default 2)",
    )
    q.add_argument(
        "--obstacle-memory",
        type=float,
        metavar="S",
        help="keep avoiding a peer that fell silent, at its last position, for this long "
        "after it left the team (default inf: for the rest of the flight; 0: forget at once)",
    )
    t = p.add_argument_group("timing and failsafes")
    t.add_argument(
        "--time-scale",
        type=float,
        metavar="F",
        help="simulation speed factor asked of the autopilot (default 1): every timeout "
        "and rate of this daemon is in simulation seconds, counted at the rate the "
        "autopilot's time_boot_ms is measured to run, F until that is known",
    )
    t.add_argument(
        "--position-rate",
        type=float,
        metavar="HZ",
        help="GLOBAL_POSITION_INT rate asked of the autopilot = guidance rate (default 10)",
    )
    t.add_argument(
        "--resend-rate",
        type=float,
        metavar="HZ",
        help="re-send the last setpoint when none went out for 1/HZ s: positions stopped or "
        "came late (>= 4; default half the position rate, at least 4: 5 at 10 Hz; each "
        "position sends one anyway)",
    )
    t.add_argument(
        "--heartbeat-wait",
        type=float,
        metavar="S",
        help="give up if no autopilot HEARTBEAT within this (default 30)",
    )
    t.add_argument(
        "--link-timeout",
        type=float,
        metavar="S",
        help="autopilot silence (no valid message of any kind) that counts as link loss "
        "(default 3)",
    )
    t.add_argument(
        "--position-timeout",
        type=float,
        metavar="S",
        help="own position older than this -> zero velocity (default 1)",
    )
    t.add_argument(
        "--resume",
        action="store_true",
        default=None,
        help="after a link loss, resume when the link is back (default: stay idle)",
    )
    d = p.add_argument_group("drift compensation (bridge/drift.py; off by default)")
    d.add_argument(
        "--drift-compensation",
        action="store_true",
        default=None,
        help="estimate a steady error between the vehicle's measured and commanded velocity "
        "(wind its autopilot does not reject) and subtract it from the command",
    )
    d.add_argument(
        "--drift-tau",
        type=float,
        metavar="S",
        help="time constant of the estimate's low pass (default 5, or 1 with "
        "--drift-source position)",
    )
    d.add_argument(
        "--drift-max",
        type=float,
        metavar="M_S",
        help="largest drift it will cancel, m/s (default 2, or 0.5 with --drift-source position)",
    )
    d.add_argument(
        "--drift-source",
        choices=DRIFT_SOURCES,
        help="measure the drift from the velocity the autopilot reports (default) or from "
        "the velocity of its reported position (PX4 SIH: its velocity estimate misses most "
        "of the vehicle's motion, its position does not)",
    )
    e = p.add_argument_group(
        "range-only tracking (off by default: the target is then known exactly)"
    )
    e.add_argument(
        "--estimate",
        action="store_true",
        default=None,
        help="estimate the target from range measurements (own and peers') and fly on the "
        "estimate: --target becomes the prior's mean",
    )
    e.add_argument(
        "--target-prior-sigma",
        type=float,
        metavar="M",
        help="the prior's spread about --target, m (default 30)",
    )
    e.add_argument(
        "--target-model",
        choices=["static", "cv", "ct"],
        help="the filter's motion model: static (default), cv constant velocity, ct turning",
    )
    e.add_argument(
        "--range-source",
        metavar="URL",
        help="where ranges come from: autopilot (default: DISTANCE_SENSOR on the autopilot "
        "link) or udpin:HOST:PORT, where a ranging driver sends DISTANCE_SENSOR "
        "(docs/bridge.md, 'Range-only tracking')",
    )
    e.add_argument(
        "--range-lag",
        type=float,
        metavar="S",
        help="how long a range waits for the peers' before it is fused, simulated s "
        "(default: 0.1 s of wall time, --time-scale x 0.1, at least 0.3)",
    )
    s = p.add_argument_group("security")
    s.add_argument(
        "--signing-key",
        type=Path,
        metavar="FILE",
        help="MAVLink 2 signing (docs/bridge.md, 'Signing'): FILE holds 64 hex digits (the "
        "32-byte key) or a passphrase (key = its SHA-256, as MAVProxy does) and must not be "
        "readable by group/others (chmod 600). Everything sent is signed; unsigned, badly "
        "signed and replayed input is dropped and counted (scenario [security] "
        "signing_key_file)",
    )
    o = p.add_argument_group("output")
    o.add_argument("--log", type=Path, metavar="FILE.mcap", help="write a flight log (MCAP)")
    o.add_argument(
        "--log-start-ns",
        type=int,
        metavar="NS",
        help="Unix ns of simulation time 0 (shared by all logs of one flight)",
    )
    o.add_argument("-v", "--verbose", action="count", default=0, help="more text logging")
    return p


_SIMPLE = {
    "altitude": "altitude_m",
    "end_action": "end_action",
    "geofence": "geofence_radius_m",
    "peer_broadcast": "peer_broadcast_port",
    "peer_broadcast_addr": "peer_broadcast_addr",
    "peer_rate": "peer_rate_hz",
    "peer_timeout": "peer_timeout_s",
    "obstacle_memory": "obstacle_memory_s",
    "time_scale": "time_scale",
    "position_rate": "position_rate_hz",
    "resend_rate": "resend_rate_hz",
    "heartbeat_wait": "heartbeat_wait_s",
    "link_timeout": "link_timeout_s",
    "position_timeout": "position_timeout_s",
    "resume": "resume_after_link_loss",
    "drift_compensation": "drift_compensation",
    "drift_tau": "drift_tau_s",
    "drift_max": "drift_max_m_s",
    "drift_source": "drift_source",
    "log": "log_path",
    "connect": "connect",
    "estimate": "estimate",
    "target_prior_sigma": "target_prior_sigma_m",
    "target_model": "target_model",
    "range_source": "range_source",
    "range_lag": "range_lag_s",
    "signing_key": "signing_key_file",
}
_GUIDANCE = {"radius": "radius_m", "collision_radius": "collision_radius_m",
             "max_speed": "max_speed_m_s", "law": "law", "accel": "accel_m_s2",
             "spacing_push": "spacing_push"}  # fmt: skip


def config_from_args(args: argparse.Namespace) -> BridgeConfig:
    """Flags (and the scenario they may name) -> a validated configuration."""
    kw: dict[str, Any] = {}
    for flag, name in _SIMPLE.items():
        value = getattr(args, flag)
        if value is not None:
            kw[name] = value
    guidance = {name: getattr(args, flag) for flag, name in _GUIDANCE.items()
                if getattr(args, flag) is not None}  # fmt: skip
    if args.target is not None:
        kw["target_lat_deg"], kw["target_lon_deg"] = parse_floats("--target", args.target, 2)
    if args.origin is not None:
        kw["origin_lla"] = parse_floats("--origin", args.origin, 3)
    if args.peer_listen is not None:
        kw["peer_listen"] = parse_host_port("--peer-listen", args.peer_listen)
    if args.peer is not None:
        kw["peers"] = tuple(parse_host_port("--peer", p) for p in args.peer)
    if args.scenario is not None:
        if args.vehicle is None:
            raise ConfigError("--vehicle", None, "--scenario needs --vehicle I")
        return config_from_scenario(args.scenario, args.vehicle, guidance=guidance, **kw)
    if args.vehicle is not None:
        kw["vehicle_index"] = args.vehicle
    for needed, flag in (("connect", "--connect"), ("target_lat_deg", "--target")):
        if needed not in kw:
            raise ConfigError(flag, None, "is required (or give --scenario FILE --vehicle I)")
    return BridgeConfig(mission=MissionConfig(**guidance), **kw)


async def _amain(cfg: BridgeConfig, log_start_ns: int | None) -> int:
    from bridge.daemon import EXIT_GEOFENCE, Daemon, Outcome

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    daemon = Daemon(cfg)
    outcome = await daemon.run(stop, log_start_unix_ns=log_start_ns)
    return EXIT_GEOFENCE if outcome is Outcome.GEOFENCE else 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose + 1, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"nf-bridge: configuration: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        return asyncio.run(_amain(cfg, args.log_start_ns))
    except ConfigError as exc:  # found only on opening it (the log file)
        print(f"nf-bridge: configuration: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except BridgeError as exc:
        print(f"nf-bridge [{cfg.log_name}]: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
