"""``nf-sitl fly``: the whole pipeline as separate OS processes, judged and logged.

One mock autopilot and one nf-bridge per vehicle are started from a plan
(``sitl.plan``); the harness listens to the mock's GCS stream, shows progress, stops
when the mission criteria have held for the settle time (or at the duration), stops
every process, merges the bridges' MCAP logs into one flight file, and reports the
metrics that ``nf-log analyze`` computes from that file (the same code as the sweep).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import secrets
import signal
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from rich.console import Console
from rich.live import Live
from rich.table import Table

from bridge.config import config_from_scenario
from bridge.errors import BridgeError, ConfigError
from bridge.estimation.target import TargetMotion
from bridge.flightlog.analysis import analyze_log, json_safe
from bridge.flightlog.latency import KEPT_UP_P99_S, latency_summary
from bridge.flightlog.merge import merge
from bridge.flightlog.plot import plot_analysis
from bridge.flightlog.reader import read_log
from bridge.flightlog.writer import FlightLogWriter
from bridge.frames import MissionFrame
from bridge.mavlink.link import parse_url
from bridge.mavlink.signing import parse_summary_line
from bridge.teamview import FlightTracker, Status
from mock_autopilot.dynamics import PRESETS
from sitl.firmware import (
    FirmwareVehicle,
    locate,
    plan_ardupilot,
    plan_px4,
    prepare_px4,
    px4_faults,
)
from sitl.fly_estimate import RangeSimulator, Tee, estimate_from_args, with_estimate
from sitl.fly_impair import (
    LinkImpairment,
    LinkPlan,
    ModeWatch,
    Proxies,
    impairment_from_args,
    plan_links,
)
from sitl.gcs import GcsProtocol, tcp_feed
from sitl.plan import (
    FlightPlan,
    Ports,
    Signing,
    autopilot_connects,
    peer_listens,
    peers_broadcast_by_default,
    plan_flight,
)
from sitl.ports import (
    find_instances,
    find_ports,
    free_udp_ports,
    px4_offboard_ports,
    px4_ports,
)
from sitl.scenario import SIMULATORS, Scenario, load_scenario
from sitl.supervisor import Supervisor, describe_exit, stderr_echo


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", help="scenario TOML (schema in docs/sitl.md); default built-in")
    p.add_argument("--vehicles", type=int, help="team size (overrides the scenario)")
    p.add_argument(
        "--sim",
        choices=SIMULATORS,
        help="the autopilots: the bundled mock (default), or one real PX4 SIH / ArduCopter "
        "SITL instance per vehicle (scenario [sim] simulator; docs/sitl.md)",
    )
    p.add_argument(
        "--px4-sitl",
        metavar="DIR",
        help="PX4 SITL build, a folder with bin/px4 and etc/ (default: env NF_PX4_SITL)",
    )
    p.add_argument(
        "--ardupilot-sitl",
        metavar="DIR",
        help="ArduCopter SITL build, a folder with run_instance.sh (default: env "
        "NF_ARDUPILOT_SITL)",
    )
    p.add_argument("--personality", choices=("px4", "ardupilot"), help="mock autopilot kind")
    p.add_argument(
        "--dynamics",
        choices=tuple(PRESETS),
        help="the mock's vehicle model (scenario [sim] dynamics; default integrator, the "
        "paper's q' = u; the others are fitted to the real firmware, docs/mock_autopilot.md)",
    )
    p.add_argument("--speed", type=float, help="simulation speed factor (overrides)")
    p.add_argument("--duration", type=float, help="give up after this many simulated seconds")
    p.add_argument("--out", help="flight log path (default logs/<name>-<time>.mcap)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    p.add_argument("--verbose", action="store_true", help="echo every process's output")
    p.add_argument(
        "--signing",
        action="store_true",
        help="MAVLink 2 signing: a fresh random key per run (RUN.d/signing.key, mode 600) "
        "for every bridge and the mock; real ArduPilot gets it from its bridge "
        "(SETUP_SIGNING); PX4 v1.16 has no signing (docs/bridge.md, 'Signing')",
    )
    e = p.add_argument_group("range-only tracking (docs/sitl.md, 'Flying on the estimate')")
    e.add_argument(
        "--estimate",
        action="store_true",
        help="the bridges estimate the target from simulated ranges and fly on the "
        "estimate; they get only a prior drawn about the true target",
    )
    e.add_argument(
        "--target-prior-sigma", type=float, default=30.0, metavar="M",
        help="the prior's spread, m (default 30): its mean is the truth plus N(0, M^2)",
    )  # fmt: skip
    e.add_argument(
        "--target-velocity", default="0,0", metavar="VN,VE",
        help="the true target's velocity, m/s (mock only; default 0,0)",
    )  # fmt: skip
    e.add_argument(
        "--target-turn-rate", type=float, default=0.0, metavar="DEG_S",
        help="the true target's turn rate, deg/s, clockwise seen from above (mock only)",
    )  # fmt: skip
    i = p.add_argument_group("link impairment (docs/sitl.md, 'Flying through impaired links')")
    i.add_argument(
        "--impair-autopilot", metavar="SPEC",
        help="put an impairing proxy on every autopilot link, both ways: the spec grammar "
        "of nf-sitl impair (e.g. loss=20%%,delay=100ms,jitter=50ms), durations in "
        "simulated time (divided by --speed for the proxy's wall clock)",
    )  # fmt: skip
    i.add_argument(
        "--impair-peers", metavar="SPEC",
        help="the same on the peer network: one proxy in front of every bridge's peer socket",
    )  # fmt: skip
    i.add_argument(
        "--impair-seed", type=int, metavar="N",
        help="the proxies' random seed (default: the scenario's [sim] seed)",
    )  # fmt: skip
    p.add_argument(
        "--strict-timeouts",
        action="store_true",
        help="above real time, keep the watchdogs' simulated values (COM_OF_LOSS_T, "
        "GUID_TIMEOUT, bridge link/peer/position timeouts) instead of scaling them by "
        "--speed; see docs/sitl.md",
    )


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def status_table(status: Status, n: int) -> Table:
    t = Table(title=f"nf-sitl fly: sim {status.sim_time_s:6.1f} s", min_width=60)
    t.add_column("vehicles seen / airborne")
    t.add_column("eta_D")
    t.add_column("radial err %")
    t.add_column("spacing err deg")
    t.add_column("min dist m")
    t.add_column("criteria held s")
    t.add_row(
        f"{status.seen}/{n} / {status.airborne}",
        _fmt(status.eta_d, ".4f"),
        _fmt(None if status.radial_error is None else 100 * status.radial_error, ".2f"),
        _fmt(status.spacing_error_deg, ".2f"),
        _fmt(status.min_distance_m, ".1f"),
        f"{status.held_s:.1f}",
    )
    t.caption = "modes: " + " ".join(f"{k}:{v or '?'}" for k, v in status.modes.items())
    return t


def status_line(status: Status, n: int) -> str:
    modes = ",".join(f"{k}:{v or '?'}" for k, v in status.modes.items())
    return (
        f"sim {status.sim_time_s:6.1f} s  seen {status.seen}/{n} airborne {status.airborne}  "
        f"eta_D {_fmt(status.eta_d, '.4f')}  radial "
        f"{_fmt(None if status.radial_error is None else 100 * status.radial_error, '.2f')} %  "
        f"spacing {_fmt(status.spacing_error_deg, '.2f')} deg  "
        f"min {_fmt(status.min_distance_m, '.1f')} m  held {status.held_s:.1f} s  [{modes}]"
    )


@dataclass(frozen=True)
class FlightOutcome:
    criteria_held: bool
    sim_time_s: float
    wall_time_s: float
    reason: str


async def _watch(
    sup: Supervisor,
    tracker: FlightTracker,
    scenario: Scenario,
    show: TextIO,
    live: bool,
    stop_requested: asyncio.Event,
    on_tick: Any = None,
    feeds: Sequence[asyncio.Task[None]] = (),
) -> FlightOutcome:
    started = time.monotonic()
    # Wall-clock guard in case the simulation clock stalls (no telemetry at all).
    wall_limit = scenario.duration_s / scenario.sim.speed * 1.5 + 60.0
    last_line = 0.0
    console = Console(file=show)
    with contextlib.ExitStack() as stack:
        view = stack.enter_context(Live(console=console, auto_refresh=False)) if live else None
        while True:
            await asyncio.sleep(0.1)
            status = tracker.evaluate()
            wall = time.monotonic() - started
            if on_tick is not None:
                on_tick(status.sim_time_s)
            if view is not None:
                view.update(status_table(status, scenario.n), refresh=True)
            elif wall - last_line >= 5.0:
                print(status_line(status, scenario.n), file=show, flush=True)
                last_line = wall
            dead = sup.exited()
            if dead is not None:
                # The flight is over, but not the run: the others are stopped, the logs
                # merged and the summary printed, with the cause as its reason.
                text = describe_exit(dead)
                print(f"nf-sitl fly: {dead.spec.name} {text}", file=show, flush=True)
                why = f"{dead.spec.name} {text.splitlines()[0].rstrip(':')}"
                return FlightOutcome(False, status.sim_time_s, wall, why)
            for feed in feeds:
                # A judge link's reader runs until cancelled; one that ended raised, and
                # the flight is no longer judged (nor ranged) for that vehicle.
                if feed.done() and not feed.cancelled() and (exc := feed.exception()):
                    why = f"{feed.get_name()} failed: {exc!r}"
                    print(f"nf-sitl fly: {why}", file=show, flush=True)
                    return FlightOutcome(False, status.sim_time_s, wall, why)
            if tracker.done(status):
                return FlightOutcome(True, status.sim_time_s, wall, "criteria held")
            if status.sim_time_s >= scenario.duration_s:
                return FlightOutcome(False, status.sim_time_s, wall, "duration reached")
            if wall >= wall_limit:
                return FlightOutcome(False, status.sim_time_s, wall, "wall-clock limit reached")
            if stop_requested.is_set():
                return FlightOutcome(False, status.sim_time_s, wall, "interrupted")


def _journal_truth(
    journal: FlightLogWriter, truth: tuple[Any, TargetMotion, float, MissionFrame], t: float
) -> None:
    """The true target on ``/target/state`` (the harness alone knows it)."""
    x0, motion, radius, frame = truth
    pos, vel = motion.at(x0, t)
    lat, lon, _ = frame.to_geodetic(float(pos[0]), float(pos[1]), 0.0)
    journal.target(
        t, float(pos[0]), float(pos[1]), radius, lat_deg=lat, lon_deg=lon,
        vn_m_s=float(vel[0]), ve_m_s=float(vel[1]),
    )  # fmt: skip


async def fly(
    scenario: Scenario,
    plan: FlightPlan,
    gcs_sock: socket.socket,
    tracker: FlightTracker,
    run_dir: Path,
    verbose: bool,
    show: TextIO,
    journal: FlightLogWriter,
    judges: Sequence[str] = (),
    feed: Any = None,
    truth: tuple[Any, TargetMotion, float, MissionFrame] | None = None,
    proxies: Proxies | None = None,
    watch: ModeWatch | None = None,
) -> FlightOutcome:
    """Run the plan's processes and judge the flight; ``judges``: TCP GCS links (ArduPilot
    SERIAL1) to read besides the UDP GCS socket. ``proxies`` (impaired links) are bound
    before the first process starts and closed after the last has stopped; ``watch`` is
    frozen when the flight is judged, before the bridges' end action."""
    loop = asyncio.get_running_loop()
    stop_requested = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop_requested.set)
    feed = tracker if feed is None else feed
    transport, _ = await loop.create_datagram_endpoint(lambda: GcsProtocol(feed), sock=gcs_sock)
    sup = Supervisor(run_dir, stderr_echo(verbose))
    judge_links = [parse_url(url) for url in judges]
    feeds = [
        asyncio.create_task(tcp_feed(link.host, link.port, feed), name=f"judge {link}")
        for link in judge_links
    ]
    proxies_open = False
    try:
        if proxies is not None:
            await proxies.__aenter__()
            proxies_open = True
        for spec in plan.autopilots:
            await sup.start(spec)
        for spec in plan.bridges:
            await sup.start(spec)
        what = "the mock" if scenario.sim.simulator == "mock" else f"{len(plan.autopilots)} "
        what += "" if scenario.sim.simulator == "mock" else f"{scenario.sim.simulator} SITL"
        journal.event(0.0, "info", None, f"harness: started {what} and {len(plan.bridges)} bridges")
        journal_truth = None if truth is None else (lambda t: _journal_truth(journal, truth, t))
        outcome = await _watch(
            sup, tracker, scenario, show, show.isatty() and not verbose, stop_requested,
            journal_truth, feeds,
        )  # fmt: skip
        if watch is not None:
            watch.freeze()
        journal.event(
            outcome.sim_time_s,
            "info" if outcome.criteria_held else "warning",
            None,
            f"harness: {outcome.reason} at {outcome.sim_time_s:.1f} s; stopping",
        )
    finally:
        # Bridges first (they run their end action), then the autopilots.
        await sup.stop([b.name for b in plan.bridges], grace_s=5.0)
        await sup.stop([a.name for a in plan.autopilots], grace_s=3.0)
        if proxies is not None and proxies_open:
            await proxies.__aexit__(None, None, None)
        for feed in feeds:
            feed.cancel()
        await asyncio.gather(*feeds, return_exceptions=True)
        transport.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    return outcome


def flight_mission(scenario: Scenario) -> dict[str, Any]:
    """The harness's mission record: the whole scenario, merged into the flight log
    beside the bridges' own (which know only their vehicle)."""
    cfg = scenario.mission_config()
    return {
        "scenario": scenario.name,
        "n": scenario.n,
        "sim": scenario.sim.simulator,
        "personality": scenario.sim.personality,
        "dynamics": scenario.sim.dynamics,
        "speed": scenario.sim.speed,
        "radius_m": cfg.radius_m,
        "collision_radius_m": cfg.collision_radius_m,
        "max_speed_m_s": cfg.max_speed_m_s,
        "target_lat_lon_deg": list(scenario.mission["target"]),
        "altitude_m": scenario.mission.get("altitude_m"),
        "home_lla": list(scenario.sim.home),
        "settle_s": scenario.settle_s,
        "duration_s": scenario.duration_s,
    }


def summarize_flight(
    scenario: Scenario,
    outcome: FlightOutcome,
    log_path: Path,
    png_path: Path,
    plan_scaled: bool = False,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary: metrics computed from the merged log by nf-log's analysis, then
    ``extra`` (the link impairment's counters and failsafes)."""
    flight_log = read_log(log_path)
    analysis = analyze_log(flight_log)
    plot_analysis(analysis, png_path, title=f"{scenario.name}: {scenario.n} vehicles")
    metrics = json_safe(analysis.metrics)
    latency = latency_summary(flight_log)
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "n": scenario.n,
        "sim": scenario.sim.simulator,
        "personality": scenario.sim.personality,
        "dynamics": scenario.sim.dynamics if scenario.sim.simulator == "mock" else None,
        "speed": scenario.sim.speed,
        **metrics,
        "success": bool(metrics["success"]) and outcome.criteria_held,
        "criteria_held": outcome.criteria_held,
        "watchdogs": "scaled" if plan_scaled else "real",
        **latency,
        "reason": outcome.reason,
        "log": str(log_path),
        "plot": str(png_path),
        "sim_time_s": round(outcome.sim_time_s, 3),
        "wall_time_s": round(outcome.wall_time_s, 3),
        # What the autopilots achieved: real firmware does not always reach --speed.
        "achieved_speed": round(outcome.sim_time_s / outcome.wall_time_s, 3)
        if outcome.wall_time_s > 0
        else None,
        "bridge_safety_events": bridge_safety_events(flight_log),
    }
    rejected = signing_rejections(flight_log)
    if rejected is not None:
        summary["signing_rejected"] = rejected
    summary.update(extra or {})
    return summary


def signing_rejections(flight_log: Any) -> dict[str, dict[str, int]] | None:
    """The bridges' end-of-flight signing lines summed over the team: rejected input per
    link (``autopilot``, ``peers``) and kind; None when the flight was not signed."""
    total: dict[str, dict[str, int]] | None = None
    for msg in flight_log.topic("/events"):
        counts = parse_summary_line(str(msg.data.get("message", "")))
        if counts is None:
            continue
        if total is None:
            total = {link: dict.fromkeys(kinds, 0) for link, kinds in counts.items()}
        for link, kinds in counts.items():
            for kind, n in kinds.items():
                total[link][kind] += n
    return total


def bridge_safety_events(flight_log: Any) -> list[str]:
    """The bridges' failsafe verdicts (``safety: ...`` events: link lost, taken over,
    stale position ...), each as ``vehicle/N: text``."""
    out = []
    for m in flight_log.topic("/events"):
        d = m.data
        text = str(d.get("message", ""))
        if text.startswith("safety: "):
            out.append(f"{d.get('name', '?')}: {text[len('safety: ') :]}")
    return out


def print_summary(summary: dict[str, Any], out: TextIO) -> None:
    def f(key: str, spec: str) -> str:
        v = summary.get(key)
        return "n/a" if v is None else format(v, spec)

    lines = [
        f"{'SUCCESS' if summary['success'] else 'FAILED'} ({summary['reason']}): "
        f"{summary['n']} vehicles, {_autopilot_name(summary)}, speed {summary['speed']:g}"
        f" (achieved {f('achieved_speed', '.2f')})",
        f"  eta_D {f('eta_d', '.5f')}   info ratio {f('info_ratio', '.5f')}",
        f"  radial error {100 * summary['radial_error']:.3f} %   "
        f"spacing error {f('spacing_error_deg', '.3f')} deg",
        f"  min distance {f('min_distance_m', '.2f')} m   collisions {summary['collisions']}",
        f"  T_conv {f('t_conv_s', '.1f')} s   T_lb {f('t_lb_s', '.1f')} s   "
        f"sim {summary['sim_time_s']:.1f} s in {summary['wall_time_s']:.1f} s wall",
        f"  reversals {summary.get('reversals')}   path ratio {f('path_ratio', '.2f')}   "
        f"held speed {f('held_speed_m_s', '.3f')} m/s   "
        f"settled {'yes' if summary.get('settled') else 'no'}",
        f"  log:  {summary['log']}",
        f"  plot: {summary['plot']}",
    ]
    if "failsafes" in summary:
        lines.insert(-2, f"  failsafes {len(summary['failsafes'])}   bridge safety events "
                     f"{len(summary['bridge_safety_events'])}")  # fmt: skip
    for fault in summary.get("firmware_faults", []):
        lines.insert(-2, f"  {fault} (docs/sitl.md)")
    for network, c in summary.get("link_impairment", {}).items():
        if isinstance(c, dict):
            ways = "   ".join(
                f"{w} {c[w]['dropped']}/{c[w]['received']} lost"
                for w in ("up", "down") if c.get(w, {}).get("received")
            )  # fmt: skip
            lines.insert(-2, f"  {network} link {c['spec']}: {ways}")
    lat = summary.get("command_latency")
    if lat is not None:
        lines.insert(
            -2,
            f"  command latency p50 {lat['p50_s']:.2f} s, p99 {lat['p99_s']:.2f} s, "
            f"max {lat['max_s']:.2f} s (simulated)",
        )
    rejected = summary.get("signing_rejected")
    if rejected is not None:
        lines.insert(
            -2,
            "  signing: rejected (unsigned / bad signature / replayed) on the autopilot "
            "links {} / {} / {}, on the peer network {} / {} / {}".format(
                *rejected["autopilot"].values(), *rejected["peers"].values()
            ),
        )
    if summary.get("kept_up") is False:
        lines.append(
            f"WARNING: setpoints reached the autopilots late (p99 above {KEPT_UP_P99_S:g} s "
            "simulated): this machine could not keep up with this --speed and number of "
            "vehicles, so the flight does not show what the guidance does. Lower --speed."
        )
    print("\n".join(lines), file=out)


def _autopilot_name(summary: dict[str, Any]) -> str:
    sim = summary.get("sim", "mock")
    return f"mock {summary['personality']}" if sim == "mock" else f"{sim} SITL"


def plan_impaired_links(
    imp: LinkImpairment, scenario: Scenario, ports: Ports, firmware: Sequence[FirmwareVehicle]
) -> LinkPlan | None:
    """Proxies for ``--impair-autopilot`` / ``--impair-peers`` (None: neither given)."""
    if not imp.any:
        return None
    n = scenario.n
    return plan_links(
        imp,
        autopilot_connects(scenario, ports, firmware),
        peer_listens(n, ports),
        scenario.sim.speed,
        free_udp_ports(2 * n),
    )


def plan_autopilots(
    scenario: Scenario, args: argparse.Namespace, run_dir: Path, gcs_port: int
) -> tuple[Ports, tuple[FirmwareVehicle, ...]]:
    """Free ports and, for real firmware, one planned SITL instance per vehicle."""
    sim = scenario.sim
    if sim.simulator == "mock":
        return find_ports(scenario.n, gcs_port), ()
    build = locate(sim.simulator, getattr(args, f"{sim.simulator}_sitl", None))
    instances = find_instances(sim.simulator, scenario.n)
    if sim.simulator == "px4":
        ports = find_ports(scenario.n, gcs_port, autopilot_ports=px4_ports)
        rc_dir = prepare_px4(build, run_dir)
        firmware = plan_px4(
            build, run_dir, rc_dir, instances, px4_offboard_ports(ports.base, scenario.n),
            gcs_port, sim.home, sim.spacing_m, sim.speed,
        )  # fmt: skip
    else:
        ports = find_ports(scenario.n, gcs_port, autopilot_ports=lambda base, n: [])
        firmware = plan_ardupilot(build, run_dir, instances, sim.home, sim.spacing_m, sim.speed)
    return ports, firmware


def make_signing_key(run_dir: Path) -> Signing:
    """A new random 32-byte key in ``run_dir/signing.key``, created with mode 600."""
    path = run_dir / "signing.key"
    path.unlink(missing_ok=True)
    key_hex = secrets.token_hex(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key_hex + "\n")
    return Signing(path, key_hex)


def run(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    scenario = load_scenario(args.scenario).with_overrides(
        vehicles=args.vehicles,
        speed=args.speed,
        duration_s=args.duration,
        personality=args.personality,
        simulator=getattr(args, "sim", None),
        dynamics=getattr(args, "dynamics", None),
    )
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    log_path = Path(args.out) if args.out else Path("logs") / f"{scenario.name}-{stamp}.mcap"
    if log_path.suffix != ".mcap":
        raise ConfigError("--out", str(log_path), "must end in .mcap")
    run_dir = log_path.with_suffix("")
    run_dir = run_dir.parent / f"{run_dir.name}.d"
    start_unix_ns = time.time_ns()

    est = estimate_from_args(args)
    truth_lat_lon = tuple(float(v) for v in scenario.mission["target"])
    cfg = scenario.mission_config()
    rangesim: RangeSimulator | None = None
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        gcs_sock.bind(("127.0.0.1", 0))
        run_dir.mkdir(parents=True, exist_ok=True)
        ports, firmware = plan_autopilots(
            scenario, args, run_dir.resolve(), gcs_sock.getsockname()[1]
        )
        range_ports: list[int] = []
        if est is not None:
            scenario, range_ports = with_estimate(scenario, est, cfg, bool(firmware))
        signing = make_signing_key(run_dir.resolve()) if getattr(args, "signing", False) else None
        imp = impairment_from_args(args, scenario.sim.seed)
        links = plan_impaired_links(imp, scenario, ports, firmware)
        plan = plan_flight(
            scenario, ports, run_dir.resolve(), start_unix_ns, args.strict_timeouts, firmware,
            range_ports=range_ports, signing=signing,
            connects=links.connects if links is not None else None,
            bridge_args=links.peer_args if links is not None else (),
            peer_broadcast=peers_broadcast_by_default(scenario, imp.peers is not None),
        )  # fmt: skip
        plan.scenario_path.write_text(plan.scenario_toml)
        # The bridges' own reader validates the mission tables: fail here, with the key
        # named, rather than in N processes after the mock has started.
        config_from_scenario(plan.scenario_path, 0)
        if args.dry_run:
            print(f"# the bridges read {plan.scenario_path} (written); run each line:", file=out)
            for spec in plan.processes:
                line = spec.shell()
                if signing is not None:  # the key stays in its file, out of the terminal
                    line = line.replace(signing.key_hex, f'"$(cat {signing.key_file})"')
                print(line, file=out)
            for px in links.proxies if links is not None else ():
                print(
                    f"# {px.name}: the harness proxies {px.listen[0]}:{px.listen[1]} -> "
                    f"{px.to[0]}:{px.to[1]}, up {px.up.spec()}, down {px.down.spec()} "
                    "(wall seconds; nf-sitl impair does the same)",
                    file=out,
                )
            return 0
        lat0, lon0 = (float(v) for v in truth_lat_lon)
        origin = scenario.mission.get("origin")
        frame = (
            MissionFrame(*(float(v) for v in origin))
            if origin
            else MissionFrame(lat0, lon0, scenario.sim.home[2])
        )
        target = np.asarray(frame.to_ne_m(lat0, lon0))
        target_at = None if est is None else (lambda t: est.motion.at(target, t)[0])
        tracker = FlightTracker(
            n=scenario.n,
            frame=frame,
            target_ne_m=target,
            cfg=cfg,
            altitude_m=float(scenario.mission.get("altitude_m", 20.0)),
            settle_s=scenario.settle_s,
            target_at=target_at,
        )
        rangesim = None
        if est is not None and firmware:
            assert target_at is not None
            rangesim = RangeSimulator(
                est, frame, cfg,
                {fw.sysid: ("127.0.0.1", range_ports[i]) for i, fw in enumerate(firmware)},
                scenario.sim.seed, target_at,
            )  # fmt: skip
        truth = None if est is None else (target, est.motion, cfg.radius_m, frame)
        show = sys.stderr
        journal_path = run_dir / "harness.mcap"
        with FlightLogWriter(
            journal_path, mission=flight_mission(scenario), start_unix_ns=start_unix_ns
        ) as journal:
            judges = [fw.judge for fw in firmware if fw.judge is not None]
            watch = ModeWatch()
            feed = Tee(tracker, watch) if rangesim is None else Tee(tracker, watch, rangesim)
            proxies = Proxies(links.proxies) if links is not None else None
            outcome = asyncio.run(
                fly(
                    scenario, plan, gcs_sock, tracker, run_dir, args.verbose, show, journal,
                    judges, feed=feed, truth=truth, proxies=proxies, watch=watch,
                )
            )  # fmt: skip
    finally:
        gcs_sock.close()
        if rangesim is not None:
            rangesim.close()

    missing = [p for p in plan.vehicle_logs if not p.exists()]
    if missing:
        raise BridgeError(f"no flight log from {', '.join(map(str, missing))} (see {run_dir})")
    merge([*plan.vehicle_logs, journal_path], log_path)
    scaled = scenario.sim.speed > 1.0 and not args.strict_timeouts
    extra: dict[str, Any] = {"failsafes": list(watch.events)}
    if proxies is not None:
        extra["link_impairment"] = proxies.summary(imp)
    if rangesim is not None:
        extra["range_simulator"] = rangesim.summary()
    if firmware:
        extra["firmware_faults"] = px4_faults(run_dir, firmware)
    summary = summarize_flight(
        scenario, outcome, log_path, log_path.with_suffix(".png"), plan_scaled=scaled,
        extra=extra,
    )  # fmt: skip
    if args.json:
        print(json.dumps(summary), file=out)
    else:
        print_summary(summary, out)
    return 0 if summary["success"] else 1


def demo(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """``make demo``: fly the default scenario and show where the results are."""
    ns = argparse.Namespace(
        scenario=None,
        vehicles=None,
        personality=None,
        sim=None,
        speed=args.speed,
        duration=None,
        out=None,
        json=False,
        dry_run=False,
        verbose=False,
        strict_timeouts=False,
    )
    return run(ns, out)
