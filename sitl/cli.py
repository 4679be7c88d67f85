"""``nf-sitl``: batch sweeps, whole-pipeline flights and the demo.

Each subcommand's module is imported only when that subcommand runs (or when a caller
asks for the whole parser): ``nf-sitl impair``, a UDP proxy, has no use for the harness's
numpy, scipy and matplotlib, whose import took over 10 s of wall time on a loaded machine
and made a test waiting for the proxy give up.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from bridge.errors import BridgeError


@dataclass(frozen=True)
class Subcommand:
    """Where a subcommand lives: ``module`` has ``add_arguments(parser)`` and ``run(args)``
    (the demo: ``demo(args)``, and its one flag is added here)."""

    module: str
    help: str
    description: str | None = None  # None: the docstring of the module (demo: of demo)


SUBCOMMANDS = {
    "sweep": Subcommand(
        "sitl.sweep",
        "in-process batch simulation over team sizes and seeds",
        "Vectorised simulation of many seeded starts; one JSON record per run "
        "with --json (metrics of docs/guidance.md), else a summary table.",
    ),
    "vanish": Subcommand(
        "sitl.vanish",
        "batch experiment: one vehicle falls silent; is it avoided?",
        "Vehicle 0 falls silent and holds its position at the given times; the others "
        "re-space for N - 1 and either forget it or keep avoiding it at its last position "
        "(the bridge's behaviour). Prints collisions and convergence of the rest.",
    ),
    "fly": Subcommand(
        "sitl.fly",
        "fly the whole pipeline: one mock autopilot, one nf-bridge per vehicle",
        "Start one mock-autopilot and N nf-bridge processes, watch the mock's GCS stream "
        "until the mission criteria hold for the settle time (or --duration), stop "
        "everything, merge the per-vehicle MCAP logs into one flight log and print the "
        "metrics computed from it. Exit status 0 only if the mission succeeded.",
    ),
    "calibrate": Subcommand(
        "sitl.calibrate",
        "record one vehicle's velocity-step responses (firmware or mock) to a JSON trace",
    ),
    "impair": Subcommand(
        "sitl.impair.cli",
        "impairing UDP proxy for a vehicle or peer link (loss, delay, dup, reorder, corrupt)",
    ),
    "demo": Subcommand("sitl.fly", "fly the default scenario (make demo)"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser, or (``only``) one whose other subcommands are names and help
    lines without their flags, so that their modules are not imported."""
    parser = argparse.ArgumentParser(
        prog="nf-sitl",
        description="Simulate navigation-function target tracking: vectorised batch sweeps "
        "(no MAVLink) and whole-pipeline flights (mock autopilot + one nf-bridge per vehicle).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name, spec in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=spec.help)
        if only is None or only == name:
            _fill(name, spec, p)
    return parser


def _fill(name: str, spec: Subcommand, p: argparse.ArgumentParser) -> None:
    module = importlib.import_module(spec.module)
    if spec.description is not None:
        p.description = spec.description
    elif name == "demo":
        p.description = module.demo.__doc__
    else:
        p.description = module.__doc__
        p.formatter_class = argparse.RawDescriptionHelpFormatter
    if name == "demo":
        p.add_argument("--speed", type=float, default=None, help="simulation speed factor")
        p.set_defaults(func=module.demo)
    else:
        module.add_arguments(p)
        p.set_defaults(func=module.run)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # The subcommand is the first word that is not an option (the top level has only -h).
    chosen = next((a for a in argv if not a.startswith("-")), "")
    parser = build_parser(only=chosen)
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
