"""Benchmark: `nf-sitl sweep --workers K` against the serial sweep.

    .venv/bin/python benchmarks/bench_sweep_parallel.py [--runs 100] [--big-runs 1000]
        [--sweeps 10] [--n 8] [--duration 600] [--table 2,3,4,5,6,8,12,16] [--estimate]

Issue targets: 2 workers give at least 1.8x the throughput of 1 (all on the process
pool: the same ``--runs``-run sweep of one team size, ``--runs`` runs per worker, and a
sweep over the ``--table`` team sizes, planned as ``nf-sitl sweep`` plans it); and a
``--big-runs``-run sweep on 2 workers takes at most 0.6x the time of ``--sweeps``
sequential serial sweeps of ``--big-runs / --sweeps`` runs.
Every timing includes the pool's start-up and the merge, as the command does.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

from bridge.guidance import MissionConfig
from sitl import parallel
from sitl.tracking import EstimateSpec


def sweep_s(executor: parallel.Executor, seeds: range, n: int, chunks: int, p: object) -> float:
    assert isinstance(p, parallel.SweepParams)
    tasks = parallel.plan(["nf"], [n], list(seeds), chunks)
    t0 = time.perf_counter()
    parallel.merge([res for _, res in sorted(executor(tasks, p), key=lambda d: d[0].part)])
    return time.perf_counter() - t0


def table_s(
    executor: parallel.Executor,
    sizes: list[int],
    runs: int,
    slots: int,
    p: object,
    cut: int | None = None,
) -> float:
    """A sweep over several team sizes, planned as ``nf-sitl sweep`` plans it."""
    assert isinstance(p, parallel.SweepParams)
    chunks = parallel.chunks_per_batch(slots, len(sizes)) if cut is None else cut
    tasks = parallel.largest_first(parallel.plan(["nf"], sizes, list(range(runs)), chunks))
    t0 = time.perf_counter()
    for _ in executor(tasks, p):
        pass
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--big-runs", type=int, default=1000)
    ap.add_argument("--sweeps", type=int, default=10)
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--dt", type=float, default=0.05)
    ap.add_argument(
        "--estimate",
        action="store_true",
        help="fly on the target estimate from ranges (nf-sitl sweep --estimate's defaults); "
        "such batches split since each run's filter is its own",
    )
    ap.add_argument(
        "--table",
        default="2,3,4,5,6,8,12,16",
        help="team sizes of the table sweep (docs/results.md's), --runs runs each; '' skips it",
    )
    args = ap.parse_args()
    tracking = EstimateSpec() if args.estimate else None
    params = parallel.SweepParams(MissionConfig(), args.duration, args.dt, tracking=tracking)
    steps = round(args.duration / args.dt)
    print(
        f"setup: N={args.n} x {args.duration:g} s at dt={args.dt:g} ({steps} steps), nf, "
        f"integrator{', --estimate' if args.estimate else ''}; "
        f"{platform.machine()}, {os.cpu_count()} cores, "
        f"load avg (1/5/15 min) at start {' / '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )

    one = sweep_s(parallel.local(1), range(args.runs), args.n, 1, params)
    two = sweep_s(parallel.local(2), range(args.runs), args.n, 2, params)
    print(
        f"same sweep, {args.runs} runs: 1 worker {one:.1f} s, 2 workers {two:.1f} s: "
        f"{one / two:.2f}x the throughput (target >= 1.8x)"
    )
    # The same work per worker (a chunk of --runs runs each): a smaller chunk pays the
    # fixed per-step cost of a vectorised step over fewer runs, which the line above
    # includes and this one does not.
    twice = sweep_s(parallel.local(2), range(2 * args.runs), args.n, 2, params)
    print(
        f"same chunk, {args.runs} runs per worker: 2 workers {twice:.1f} s for "
        f"{2 * args.runs} runs: {2 * one / twice:.2f}x the throughput of 1 (target >= 1.8x)"
    )

    if args.table:
        sizes = [int(x) for x in args.table.split(",")]
        one = table_s(parallel.local(1), sizes, args.runs, 1, params)
        two = table_s(parallel.local(2), sizes, args.runs, 2, params)
        print(
            f"table sweep, N = {args.table}, {args.runs} runs each (every batch whole): "
            f"1 worker {one:.1f} s, 2 workers {two:.1f} s: {one / two:.2f}x the throughput "
            "(target >= 1.8x)"
        )
        halves = table_s(parallel.local(2), sizes, args.runs, 2, params, cut=2)
        print(
            f"the same on 2 workers with every batch cut in two: {halves:.1f} s "
            f"({one / halves:.2f}x the throughput of 1 worker)"
        )

    each = args.big_runs // args.sweeps
    seq = 0.0
    for i in range(args.sweeps):
        seeds = range(i * each, (i + 1) * each)
        seq += sweep_s(parallel.serial(), seeds, args.n, 1, params)
    big = sweep_s(parallel.local(2), range(args.big_runs), args.n, 2, params)
    print(
        f"{args.big_runs} runs on 2 workers {big:.1f} s; {args.sweeps} sequential serial "
        f"sweeps of {each} runs {seq:.1f} s: {big / seq:.2f}x the time (target <= 0.6x)"
    )
    print(f"load avg (1/5/15 min) at end {' / '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
