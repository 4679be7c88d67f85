"""``nf-sitl``: batch sweeps, whole-pipeline flights and the demo."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from bridge.errors import BridgeError
from sitl import sweep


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
