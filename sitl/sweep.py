"""``nf-sitl sweep``: batch simulation over team sizes and seeds, JSON lines or a table."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from bridge.drift import DRIFT_SOURCES
from bridge.errors import ConfigError
from bridge.guidance import MissionConfig
from mock_autopilot.dynamics import PRESETS
from sitl import parallel, tracking
from sitl.batch import JUDGES, BatchResult, Drift, model_drift, parse_counts, parse_seeds


def add_batch_arguments(p: argparse.ArgumentParser, duration_s: float) -> None:
    """What every batch experiment takes: team sizes, seeds, duration, step, --json."""
    p.add_argument("--vehicles", default="3,5,8", help="comma list of team sizes (default 3,5,8)")
    p.add_argument("--seeds", default="0:100", help="START:STOP or a comma list (default 0:100)")
    p.add_argument(
        "--duration", type=float, default=duration_s, help=f"simulated seconds ({duration_s:g})"
    )
    p.add_argument("--dt", type=float, default=0.05, help="Euler step in seconds (0.05)")
    p.add_argument("--json", action="store_true", help="one JSON object per run on stdout")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_batch_arguments(p, duration_s=600.0)
    p.add_argument(
        "--method",
        default="nf",
        help="comma list of nf (this project), dnf (B0: no spacing term), "
        "fim (B1: ascent on log det FIM); default nf",
    )
    p.add_argument("--radius", type=float, default=50.0, help="sweet-spot radius b2, m (50)")
    p.add_argument(
        "--collision-radius", type=float, default=5.0, help="collision radius delta_1, m (5)"
    )
    p.add_argument("--max-speed", type=float, default=5.0, help="speed limit v_max, m/s (5)")
    p.add_argument(
        "--dynamics",
        choices=list(PRESETS),
        default="integrator",
        help="vehicle model, as mock-autopilot --dynamics: integrator (default, q' = u), "
        "px4-sih or arducopter-sitl (fitted to the real firmware)",
    )
    p.add_argument(
        "--judge",
        choices=list(JUDGES),
        default="reported",
        help="positions the metrics are computed from: reported (default; what the guidance "
        "sees and what nf-sitl fly judges real firmware by) or truth; they differ only "
        "with a model's position noise",
    )
    d = p.add_argument_group(
        "drift compensation, as nf-bridge's (by default the model's: position on px4-sih, "
        "as nf-sitl fly gives PX4 SIH's bridges; otherwise off)"
    )
    d.add_argument(
        "--drift-compensation",
        choices=(*DRIFT_SOURCES, "off"),
        default=None,
        metavar="SOURCE",
        help="cancel the drift measured from the reported positions (position) or from the "
        "velocity flown (velocity), as nf-bridge --drift-compensation --drift-source does; "
        "off: none, whatever the model",
    )
    d.add_argument("--drift-tau", type=float, default=None, metavar="S",
                   help="time constant of the drift estimate's low pass, s (nf-bridge's "
                   "default: 5 for velocity, 1 for position)")  # fmt: skip
    d.add_argument("--drift-max", type=float, default=None, metavar="M_S",
                   help="largest drift cancelled, m/s (nf-bridge's default: 2 for velocity, "
                   "0.5 for position)")  # fmt: skip
    g = p.add_argument_group("parallel runs (results identical to the serial run)")
    g.add_argument(
        "--workers",
        default=None,
        metavar="K",
        help="run the batches on K local processes (default: in this process)",
    )
    g.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run them on a Dask cluster, e.g. tcp://HOST:8786 (needs nf-tracking[cluster]; "
        "README: start `dask scheduler` and `dask worker tcp://HOST:8786`)",
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds to wait for the --scheduler to answer (10)",
    )
    g.add_argument(
        "--chunk",
        type=int,
        default=None,
        metavar="RUNS",
        help="seeds per task (default: batches whole when there are at least as many as "
        "workers, else each cut so that every worker has one part; a whole batch "
        "vectorises over more runs)",
    )
    tracking.add_arguments(p)


def summary_row(res: BatchResult) -> dict[str, Any]:
    """Aggregate of one (method, N) batch: success rate and T_conv/T_lb quantiles."""
    ms = res.metrics
    ratios = [m.t_conv_s / m.t_lb_s for m in ms if m.t_conv_s is not None and m.t_lb_s > 0]
    conv = [m.t_conv_s for m in ms if m.t_conv_s is not None]
    held = [sm.held_speed_m_s for sm in res.smoothness if sm.held_speed_m_s is not None]
    return {
        "method": res.method,
        "dynamics": res.dynamics,
        "judged_on": res.judge,
        "n": res.n,
        "runs": len(ms),
        "success": sum(m.success for m in ms),
        "eta_d_median": float(np.median([m.eta_d for m in ms])),
        "spacing_error_deg_median": float(np.median([m.spacing_error_deg for m in ms])),
        "spacing_error_deg_max": float(max(m.spacing_error_deg for m in ms)),
        "min_distance_m": float(min(m.min_distance_m for m in ms)),
        "collisions": sum(m.collisions for m in ms),
        "converged": len(conv),
        "t_conv_s_median": float(np.median(conv)) if conv else math.nan,
        "ratio_median": float(np.median(ratios)) if ratios else math.nan,
        "ratio_max": float(max(ratios)) if ratios else math.nan,
        # Smoothness (system.md): runs without a reversal, median path ratio, settled runs.
        "no_reversals": sum(sm.reversals == 0 for sm in res.smoothness),
        "path_ratio_median": float(np.median([sm.path_ratio for sm in res.smoothness]))
        if res.smoothness
        else math.nan,
        "settled": sum(sm.settled for sm in res.smoothness),
        "held_speed_median": float(np.median(held)) if held else math.nan,
    }


def render_table(rows: list[dict[str, Any]], console: Console) -> None:
    table = Table(title="nf-sitl sweep")
    for col in (
        "method",
        "dynamics",
        "N",
        "success",
        "eta_D med",
        "spacing err med/max deg",
        "min dist m",
        "collisions",
        "converged",
        "T_conv med s",
        "T_conv/T_lb med/max",
        "no reversal",
        "path ratio med",
        "settled",
    ):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["method"],
            r["dynamics"],
            str(r["n"]),
            f"{r['success']}/{r['runs']}",
            f"{r['eta_d_median']:.4f}",
            f"{r['spacing_error_deg_median']:.2f} / {r['spacing_error_deg_max']:.2f}",
            f"{r['min_distance_m']:.2f}",
            str(r["collisions"]),
            f"{r['converged']}/{r['runs']}",
            f"{r['t_conv_s_median']:.1f}",
            f"{r['ratio_median']:.2f} / {r['ratio_max']:.2f}",
            f"{r['no_reversals']}/{r['runs']}",
            f"{r['path_ratio_median']:.2f}",
            f"{r['settled']}/{r['runs']}",
        )
    console.print(table)


@contextmanager
def _progress(enabled: bool) -> Iterator[Any]:
    if not enabled:
        yield None
        return
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as bar:
        yield bar


def _executor(args: argparse.Namespace, bar: Any, bars: dict[int, Any]) -> tuple[Any, int, Any]:
    """(executor, chunks per batch, client to close or None) from --workers/--scheduler."""
    workers, address = args.workers, args.scheduler
    if workers is not None and address is not None:
        raise ConfigError(
            "--workers", workers, "cannot be combined with --scheduler", "give one of them"
        )
    if address is not None:
        if not (math.isfinite(args.connect_timeout) and args.connect_timeout > 0):
            raise ConfigError("--connect-timeout", args.connect_timeout, "must be > 0 seconds")
        client = parallel.connect(address, args.connect_timeout)
        return parallel.dask(client), parallel.cluster_threads(client), client
    if workers is not None:
        try:
            k = int(workers)
        except ValueError:
            raise ConfigError(
                "--workers", workers, "not a whole number of processes", "e.g. --workers 2"
            ) from None
        if k < 1:
            raise ConfigError("--workers", workers, "must be >= 1", "e.g. --workers 2")
        return parallel.local(k), k, None

    def tick(task: parallel.Task, fraction: float) -> None:
        if bar is not None:
            bar.update(bars[task.batch], completed=fraction)

    return parallel.serial(tick), 1, None


def run(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    counts = parse_counts(args.vehicles)
    seeds = parse_seeds(args.seeds)
    methods = [m.strip() for m in args.method.split(",") if m.strip()]
    cfg = MissionConfig(
        radius_m=args.radius,
        collision_radius_m=args.collision_radius,
        max_speed_m_s=args.max_speed,
        sensing_radius_m=3.0 * args.collision_radius,
    )
    for n in counts:
        cfg.check_team(n)
    spec = tracking.spec_from_args(args)
    if args.chunk is not None and args.chunk < 1:
        raise ConfigError("--chunk", args.chunk, "must be >= 1 seed per task")
    if args.drift_compensation is None:
        drift = model_drift(args.dynamics)
        if drift is not None and (args.drift_tau is not None or args.drift_max is not None):
            drift = Drift(drift.source, args.drift_tau, args.drift_max)
    elif args.drift_compensation == "off":
        drift = None
    else:
        drift = Drift(args.drift_compensation, args.drift_tau, args.drift_max)
    params = parallel.SweepParams(
        cfg, args.duration, args.dt, dynamics=args.dynamics, judge=args.judge, tracking=spec,
        drift=drift,
    )  # fmt: skip
    batches = [(m, n) for m in methods for n in counts]
    rows: list[dict[str, Any]] = []
    show = not args.json and sys.stderr.isatty()
    bars: dict[int, Any] = {}
    with _progress(show) as bar:
        execute, slots, client = _executor(args, bar, bars)
        try:
            chunks = (
                parallel.chunks_per_batch(slots, len(batches))
                if args.chunk is None
                else math.ceil(len(seeds) / args.chunk)
            )
            tasks = parallel.largest_first(parallel.plan(methods, counts, seeds, chunks))
            per_batch = {b: [t for t in tasks if t.batch == b] for b in range(len(batches))}
            if bar is not None:
                for b, (method, n) in enumerate(batches):
                    bars[b] = bar.add_task(f"{method} N={n}", total=1.0)
            done: dict[tuple[int, int], BatchResult] = {}
            ran = [0] * len(batches)
            emitted = 0
            for task, res in execute(tasks, params):
                done[task.batch, task.part] = res
                ran[task.batch] += len(task.seeds)
                if bar is not None:
                    bar.update(bars[task.batch], completed=ran[task.batch] / len(seeds))
                # Records and rows go out in the serial order, as each batch completes.
                while emitted < len(batches) and all(
                    (emitted, t.part) in done for t in per_batch[emitted]
                ):
                    keys = [(emitted, t.part) for t in per_batch[emitted]]
                    whole = parallel.merge([done.pop(key) for key in keys])
                    if args.json:
                        for rec in whole.records():
                            out.write(json.dumps(rec) + "\n")
                        out.flush()
                    row = summary_row(whole) | tracking.summary(whole)
                    if drift is not None:
                        row["drift"] = drift.label()
                    rows.append(row)
                    emitted += 1
        finally:
            if client is not None:
                client.close()
    if not args.json:
        render_table(rows, Console(file=out, width=160))
        if spec is not None:
            tracking.render_table(rows, Console(file=out, width=160))
    return 0
