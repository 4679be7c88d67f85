"""``nf-sitl``: batch sweeps, whole-pipeline flights and the demo."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from bridge.errors import BridgeError
from sitl import calibrate, fly, sweep, vanish
from sitl.impair import cli as impair_cli


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nf-sitl",
        description="Simulate navigation-function target tracking: vectorised batch sweeps "
        "(no MAVLink) and whole-pipeline flights (mock autopilot + one nf-bridge per vehicle).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p_sweep = sub.add_parser(
        "sweep",
        help="in-process batch simulation over team sizes and seeds",
        description="Vectorised simulation of many seeded starts; one JSON record per run "
        "with --json (metrics of docs/guidance.md), else a summary table.",
    )
    sweep.add_arguments(p_sweep)
    p_sweep.set_defaults(func=sweep.run)
    p_vanish = sub.add_parser(
        "vanish",
        help="batch experiment: one vehicle falls silent; is it avoided?",
        description="Vehicle 0 falls silent and holds its position at the given times; the "
        "others re-space for N - 1 and either forget it or keep avoiding it at its last "
        "position (the bridge's behaviour). Prints collisions and convergence of the rest.",
    )
    vanish.add_arguments(p_vanish)
    p_vanish.set_defaults(func=vanish.run)
    p_fly = sub.add_parser(
        "fly",
        help="fly the whole pipeline: one mock autopilot, one nf-bridge per vehicle",
        description="Start one mock-autopilot and N nf-bridge processes, watch the mock's GCS "
        "stream until the mission criteria hold for the settle time (or --duration), stop "
        "everything, merge the per-vehicle MCAP logs into one flight log and print the metrics "
        "computed from it. Exit status 0 only if the mission succeeded.",
    )
    fly.add_arguments(p_fly)
    p_fly.set_defaults(func=fly.run)
    p_cal = sub.add_parser(
        "calibrate",
        help="record one vehicle's velocity-step responses (firmware or mock) to a JSON trace",
        description=calibrate.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    calibrate.add_arguments(p_cal)
    p_cal.set_defaults(func=calibrate.run)
    p_impair = sub.add_parser(
        "impair",
        help="impairing UDP proxy for a vehicle or peer link (loss, delay, dup, reorder, corrupt)",
        description=impair_cli.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    impair_cli.add_arguments(p_impair)
    p_impair.set_defaults(func=impair_cli.run)
    p_demo = sub.add_parser(
        "demo", help="fly the default scenario (make demo)", description=fly.demo.__doc__
    )
    p_demo.add_argument("--speed", type=float, default=None, help="simulation speed factor")
    p_demo.set_defaults(func=fly.demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
    except BridgeError as exc:
        print(f"nf-sitl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"nf-sitl {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
