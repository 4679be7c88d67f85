"""Benchmark: the cost of one guidance step against team size N.

    .venv/bin/python benchmarks/bench_guidance_step.py [--sizes 2,4,8,16,32,64] [--repeat 2000]
        [--chunk-runs 1,10,50,100]

Two figures per N:

- the bridge's per-step path: ``nf_step`` (one vehicle, N - 1 neighbours) followed by the
  shaped law's ``CommandShaper.step``, in microseconds per call, best of five rounds of
  ``--repeat`` calls (the minimum is the least disturbed by other work on the machine);
- the batch simulator (``sitl.batch.simulate``, 100 runs, 60 s at dt 0.05), in
  microseconds per vehicle-step, wall time over runs x N x steps.

Then, for N = 8 (``--chunk-runs``): the CPU time of one batch step against the number of
runs it carries (best of two 60 s batches each), the fixed cost per step and the cost per
run that a line through the smallest and the largest gives, and what a chunk of half the
runs costs against the whole: the ceiling of a 2-worker split of one batch.

The radius grows with N so that every team fits (slot chord >= 3 delta_1): 50 m up to
N = 10, 2.4 N m above. Starts are the sweep's seeded starts. An empty Python loop of the
same length is timed in the same run as a baseline for the machine's speed.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import numpy as np

from bridge.guidance import MissionConfig, nf_step
from bridge.guidance.shaping import CommandShaper
from sitl.batch import seeded_start, simulate


def mission_for(n: int) -> MissionConfig:
    """The default mission, with the radius widened until N slots are 3 delta_1 apart."""
    base = MissionConfig()
    need = 3.0 * base.collision_radius_m / (2.0 * math.sin(math.pi / n))
    return MissionConfig(radius_m=max(base.radius_m, round(need, 1)))


def per_call_us(n: int, repeat: int) -> float:
    """Best-of-five microseconds per nf_step + CommandShaper.step for vehicle 0."""
    cfg = mission_for(n)
    q = seeded_start(0, n, cfg)
    own, nbrs, target = q[0], q[1:], np.zeros(2)
    shaper = CommandShaper(cfg)
    valid = np.ones(n - 1, dtype=bool)
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat):
            step = nf_step(own, nbrs, target, cfg)
            shaper.step(step.vel_ne_m_s, own, nbrs, valid, 0.1)
        best = min(best, (time.perf_counter() - t0) / repeat)
    return best * 1e6


def batch_us_per_vehicle_step(n: int, runs: int, duration_s: float, dt_s: float) -> float:
    cfg = mission_for(n)
    t0 = time.perf_counter()
    simulate("nf", n, range(runs), cfg, duration_s, dt_s)
    wall = time.perf_counter() - t0
    return wall / (runs * n * round(duration_s / dt_s)) * 1e6


def batch_step_us(n: int, runs: int, duration_s: float, dt_s: float) -> float:
    """CPU microseconds per step of one ``runs``-run batch, best of two."""
    cfg = mission_for(n)
    best = math.inf
    for _ in range(2):
        t0 = time.process_time()
        simulate("nf", n, range(runs), cfg, duration_s, dt_s)
        best = min(best, time.process_time() - t0)
    return best / round(duration_s / dt_s) * 1e6


def empty_loop_us(repeat: int) -> float:
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeat):
            pass
        best = min(best, (time.perf_counter() - t0) / repeat)
    return best * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="2,4,8,16,32,64", help="comma list of team sizes N")
    p.add_argument("--repeat", type=int, default=2000, help="calls per timing round")
    p.add_argument("--runs", type=int, default=100, help="batch runs per N")
    p.add_argument("--duration", type=float, default=60.0, help="batch simulated seconds")
    p.add_argument("--dt", type=float, default=0.05, help="batch step, s")
    p.add_argument("--chunk-runs", default="1,10,50,100",
                   help="runs per batch for the per-step cost at N = 8; '' skips it")  # fmt: skip
    args = p.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    if any(n < 2 for n in sizes):
        p.error(f"--sizes {args.sizes}: every N must be >= 2")

    load0 = os.getloadavg()
    print(
        f"setup: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
        f"numpy {np.__version__}; load avg at start "
        f"{load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f}"
    )
    print(f"baseline: empty Python loop {empty_loop_us(args.repeat) * 1e3:.1f} ns per iteration")
    print(
        f"batch: {args.runs} runs x {args.duration:g} s at dt {args.dt:g}; "
        f"per call: best of 5 x {args.repeat}"
    )
    print(
        f"{'N':>4} {'radius m':>9} {'nf_step+shaper us':>18} {'per neighbour us':>17} "
        f"{'batch us/vehicle-step':>22}"
    )
    for n in sizes:
        call = per_call_us(n, args.repeat)
        batch = batch_us_per_vehicle_step(n, args.runs, args.duration, args.dt)
        print(
            f"{n:>4} {mission_for(n).radius_m:>9.1f} {call:>18.1f} {call / (n - 1):>17.2f} "
            f"{batch:>22.3f}"
        )
    if args.chunk_runs:
        counts = sorted(int(r) for r in args.chunk_runs.split(","))
        per = {r: batch_step_us(8, r, args.duration, args.dt) for r in counts}
        print(
            "N = 8, CPU per batch step: "
            + ", ".join(f"{r} runs {us:.0f} us" for r, us in per.items())
        )
        lo, hi = counts[0], counts[-1]
        if hi > lo:
            c = (per[hi] - per[lo]) / (hi - lo)
            print(f"  fixed per step {per[lo] - c * lo:.0f} us, per run {c:.1f} us")
        if hi // 2 in per:
            half, whole = per[hi // 2], per[hi]
            print(f"  {hi // 2} runs cost {half / whole:.2f} of {hi}: a 2-worker split of "
                  f"one batch gives at most {whole / half:.2f}x")  # fmt: skip
    load1 = os.getloadavg()
    print(f"load avg at end {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}")


if __name__ == "__main__":
    main()
