"""Benchmark: the vectorised batch simulator against a per-vehicle Python loop.

    .venv/bin/python benchmarks/bench_sweep.py [--runs 100] [--n 8] [--duration 600]

Issue target: 100 runs x N = 8 x 600 s at dt = 0.05 in at most 30 s wall on 2 cores.
The "before" figure calls the per-vehicle law (nf_step) in a Python loop over runs and
vehicles for a short stretch and extrapolates linearly (same work per step).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from bridge.guidance import MissionConfig, nf_step
from sitl.batch import seeded_start, simulate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--dt", type=float, default=0.05)
    args = p.parse_args()
    cfg = MissionConfig()
    steps = round(args.duration / args.dt)
    load = os.getloadavg()[0]

    t0 = time.perf_counter()
    res = simulate("nf", args.n, range(args.runs), cfg, args.duration, args.dt)
    batch_s = time.perf_counter() - t0
    ok = sum(m.success for m in res.metrics)

    loop_steps = 20
    q = np.stack([seeded_start(s, args.n, cfg) for s in range(args.runs)])
    t0 = time.perf_counter()
    for _ in range(loop_steps):
        for r in range(args.runs):
            v = np.stack(
                [
                    nf_step(q[r, i], np.delete(q[r], i, 0), np.zeros(2), cfg).vel_ne_m_s
                    for i in range(args.n)
                ]
            )
            q[r] += args.dt * v
    loop_s = (time.perf_counter() - t0) * steps / loop_steps

    print(
        f"setup: {args.runs} runs x N={args.n} x {args.duration:g} s at dt={args.dt:g} "
        f"({steps} steps), {platform.machine()}, {os.cpu_count()} cores, "
        f"1-min load avg at start {load:.2f}"
    )
    print(
        f"vectorised batch (incl. per-step metrics and T_lb): {batch_s:.1f} s wall, "
        f"{args.runs * args.n * steps / batch_s / 1e6:.2f} M vehicle-steps/s, "
        f"{ok}/{args.runs} runs succeeded"
    )
    print(f"per-vehicle Python loop (extrapolated from {loop_steps} steps): {loop_s:.0f} s wall")
    print(f"speed-up: {loop_s / batch_s:.0f}x")


if __name__ == "__main__":
    main()
