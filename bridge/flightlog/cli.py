"""``nf-log``: inspect, analyse, replay, re-run, export, import and merge flight logs.

Exit status: 0 success; 1 an error (one line on stderr) or, for ``rerun``, a difference
above ``--tol``; 2 bad usage; 130 interrupted.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bridge.errors import BridgeError

PROG = "nf-log"


def _kv(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _origin(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected LAT,LON,ALT in degrees/metres"
        ) from None
    return lat, lon, alt


def _positive_or_zero(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not a number") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return v


def _file(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="MCAP flight log (a cut-short file reads too)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Flight logs (MCAP) of nf-tracking: every bridge writes one with "
        "`nf-bridge --log`, `nf-sitl fly` merges them into one flight file under logs/. "
        "Times are seconds since mission start.",
        epilog="Examples: nf-log info logs/flight.mcap | nf-log analyze logs/flight.mcap "
        "--plot fig.png | nf-log replay logs/flight.mcap --to udpout:127.0.0.1:14550. "
        "Exit status: 0 ok; 1 error (one line on stderr) or rerun difference above --tol; "
        "2 bad usage. Format and topics: docs/flight_logs.md.",
    )
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    s = sub.add_parser("info", help="topics, message counts, duration, mission")
    _file(s)
    s.add_argument("--json", action="store_true", help="print one JSON object")

    s = sub.add_parser(
        "analyze",
        help="mission metrics from the logged positions (same code as the sweep)",
        description="Resample /vehicle/<sysid>/state onto one time base and compute eta_d, "
        "info_ratio, radial_error, spacing_error_deg, min_distance_m, collisions, t_conv_s, "
        "t_lb_s, success (guidance.md Section 5) with the config in the mission metadata; "
        "with target estimates in the log also target_error_m, target_error_max_m, nees, "
        "estimate_spread_m and pcrlb_m (success about the true target).",
    )
    _file(s)
    s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    s.add_argument("--plot", type=Path, metavar="PNG", help="write the flight figure here")
    s.add_argument("--dt", type=float, metavar="S", help="resampling step (default: median)")
    s.add_argument(
        "--set",
        type=_kv,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override or add a mission value (e.g. radius_m=50)",
    )

    s = sub.add_parser(
        "replay",
        help="re-send the recorded raw MAVLink to a ground station",
        description="Send what the autopilots sent (direction 'in') at the recorded pace "
        "divided by --rate. URL: udpout:HOST:PORT sends there; udpin:HOST:PORT waits for a "
        "ground station's first datagram and answers it.",
    )
    _file(s)
    s.add_argument("--to", required=True, metavar="URL", help="e.g. udpout:127.0.0.1:14550")
    s.add_argument(
        "--rate", type=_positive_or_zero, default=1.0, help="speed factor (0 = no pacing)"
    )
    s.add_argument("--wait-peer", type=float, default=30.0, metavar="S", help="udpin wait")

    s = sub.add_parser(
        "rerun",
        help="recompute recorded guidance steps with today's nf_step (regression check)",
        description="Feed the inputs logged on /vehicle/<sysid>/guidance through today's "
        "bridge.guidance.nf_step; report max/mean difference of the velocity commands. "
        "Exit 1 if the max difference exceeds --tol.",
    )
    _file(s)
    s.add_argument("--json", action="store_true", help="print the report as one JSON object")
    s.add_argument(
        "--tol", type=float, default=1e-9, metavar="M_S", help="allowed max |dv| (default 1e-9)"
    )
    s.add_argument(
        "--set",
        type=_kv,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (e.g. kappa=0) to see its effect",
    )

    s = sub.add_parser("export", help="one CSV per topic")
    _file(s)
    s.add_argument("--csv", required=True, type=Path, metavar="DIR", help="output directory")

    s = sub.add_parser(
        "import-tlog",
        help="convert a MAVProxy/QGroundControl .tlog to an MCAP flight log",
        description="Raw MAVLink per vehicle, vehicle state from GLOBAL_POSITION_INT in NED "
        "about --origin (default: the first position fix).",
    )
    s.add_argument("file", type=Path, metavar="FILE.tlog")
    s.add_argument("--out", type=Path, metavar="FILE.mcap", help="default: FILE.mcap")
    s.add_argument("--origin", type=_origin, metavar="LAT,LON,ALT")
    s.add_argument(
        "--set",
        type=_kv,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="add a mission value (e.g. radius_m=50) so the result can be analysed",
    )

    s = sub.add_parser("merge", help="merge per-vehicle logs into one flight file")
    s.add_argument("inputs", type=Path, nargs="+", metavar="IN.mcap")
    s.add_argument("--out", type=Path, required=True, metavar="OUT.mcap")
    return p


def _fmt_value(v: Any) -> str:
    return json.dumps(v) if isinstance(v, (dict, list)) else str(v)


def cmd_info(args: argparse.Namespace) -> int:
    from bridge.flightlog.stream import LogReader

    # One streaming pass: counts and the time span, not the messages.
    reader = LogReader(args.file)
    seen: dict[str, int] = {}
    first: int | None = None
    last: int | None = None
    for m in reader.messages():
        seen[m.topic] = seen.get(m.topic, 0) + 1
        t_ns = m.log_time_ns
        first = t_ns if first is None or t_ns < first else first
        last = t_ns if last is None or t_ns > last else last
    log = reader.info
    counts = dict.fromkeys(log.channels, 0) | seen
    duration = (last - first) / 1e9 if first is not None and last is not None else 0.0
    start = log.start_unix_ns
    extra = {name: values for name, values in log.metadata if name != "mission"}
    info: dict[str, Any] = {
        "file": str(args.file),
        "truncated": log.truncated,
        "stop_reason": log.stop_reason,
        "start_utc": dt.datetime.fromtimestamp(start / 1e9, dt.UTC).isoformat(),
        "duration_s": duration,
        "messages": log.messages,
        "topics": {
            t: {"type": log.channels[t].schema_name, "count": c} for t, c in sorted(counts.items())
        },
        "mission": log.mission,
        "metadata": extra,
    }
    if args.json:
        print(json.dumps(info))
        return 0
    cut = f"  (TRUNCATED: {log.stop_reason})" if log.truncated else ""
    print(f"file       {args.file}{cut}")
    print(f"start      {info['start_utc']}")
    print(f"duration   {duration:.3f} s")
    print(f"messages   {log.messages}")
    print("mission")
    for k, v in sorted(log.mission.items()):
        print(f"  {k:<22} {_fmt_value(v)}")
    for name, values in extra.items():
        print(f"metadata   {name}: " + ", ".join(f"{k}={v}" for k, v in values.items()))
    print("topics")
    width = max((len(t) for t in counts), default=5)
    for t, c in sorted(counts.items()):
        rate = f"{c / duration:8.1f} Hz" if duration > 0 else ""
        print(f"  {t:<{width}}  {log.channels[t].schema_name:<22} {c:>8} {rate}")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from bridge.flightlog.analysis import analyze_file, json_safe
    from bridge.flightlog.latency import summary_from_series

    # One streaming pass: the numbers the metrics and the latency need, not the messages.
    a, series, _ = analyze_file(args.file, dt_s=args.dt, overrides=dict(args.set))
    metrics = json_safe(a.metrics)
    if args.plot is not None:
        from bridge.flightlog.plot import plot_analysis

        plot_analysis(a, args.plot, title=str(args.file))
    latency = summary_from_series(series)
    if args.json:
        out = dict(metrics)
        out.update(latency)
        out.update(
            log=str(args.file),
            vehicles=a.sysids,
            sim_time_s=float(a.t_s[-1]),
            samples=int(a.t_s.size),
        )
        if args.plot is not None:
            out["plot"] = str(args.plot)
        print(json.dumps(out))
        return 0
    print(
        f"log        {args.file}  ({len(a.sysids)} vehicles, {a.t_s.size} samples, "
        f"t = {a.t_s[0]:.1f} .. {a.t_s[-1]:.1f} s)"
    )
    for k, v in metrics.items():
        print(f"{k:<18} {v}")
    for k, v in latency.items():
        print(f"{k:<18} {v}")
    if args.plot is not None:
        print(f"plot       {args.plot}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from bridge.flightlog.reader import read_log
    from bridge.flightlog.replay import parse_url, recorded_frames, replay

    parse_url(args.to)  # fail on a bad URL before reading a large file
    frames = recorded_frames(read_log(args.file))
    if not frames:
        raise BridgeError(f"{args.file}: no recorded MAVLink (direction 'in') to replay")
    span = frames[-1].t_s - frames[0].t_s
    wall = span / args.rate if args.rate > 0 else 0.0
    print(
        f"replaying {len(frames)} frames ({span:.1f} s recorded, ~{wall:.1f} s) to {args.to}",
        file=sys.stderr,
    )
    sent = replay(frames, args.to, args.rate, wait_peer_s=args.wait_peer)
    print(f"sent {sent} frames", file=sys.stderr)
    return 0


def cmd_rerun(args: argparse.Namespace) -> int:
    from bridge.flightlog.reader import read_log
    from bridge.flightlog.rerun import rerun

    report = rerun(read_log(args.file), overrides=dict(args.set))
    ok = report.max_vel_diff_m_s <= args.tol
    if args.json:
        print(json.dumps({**report.as_dict(), "tol_m_s": args.tol, "ok": ok}))
    else:
        print(f"steps            {report.steps} (vehicles {report.vehicles})")
        print(
            f"max |dv|         {report.max_vel_diff_m_s:.3e} m/s"
            f"  (vehicle {report.worst_sysid} at t = {report.worst_t_s:.2f} s)"
        )
        print(f"mean |dv|        {report.mean_vel_diff_m_s:.3e} m/s")
        print(f"max |dphi|       {report.max_phi_diff:.3e}")
        print(f"result           {'same commands' if ok else 'DIFFERENT'} (tol {args.tol:g} m/s)")
    return 0 if ok else 1


def cmd_export(args: argparse.Namespace) -> int:
    from bridge.flightlog.export import export_csv
    from bridge.flightlog.reader import read_log

    written = export_csv(read_log(args.file), args.csv)
    for topic, path in written.items():
        print(f"{topic:<28} {path}")
    return 0


def cmd_import_tlog(args: argparse.Namespace) -> int:
    from bridge.flightlog.tlog import import_tlog

    out = args.out or args.file.with_suffix(".mcap")
    r = import_tlog(args.file, out, origin=args.origin, mission=dict(args.set))
    print(
        f"{out}: {r.packets} packets, vehicles {r.vehicles}, {r.states} states, "
        f"{r.duration_s:.1f} s, {r.skipped} skipped"
    )
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    from bridge.flightlog.merge import merge

    counts = merge(args.inputs, args.out)
    print(f"{args.out}: {sum(counts.values())} messages on {len(counts)} topics")
    return 0


COMMANDS = {
    "info": cmd_info,
    "analyze": cmd_analyze,
    "replay": cmd_replay,
    "rerun": cmd_rerun,
    "export": cmd_export,
    "import-tlog": cmd_import_tlog,
    "merge": cmd_merge,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.cmd](args)
    except BridgeError as exc:
        print(f"{PROG} {args.cmd}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"{PROG} {args.cmd}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG} {args.cmd}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
