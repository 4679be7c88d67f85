"""Benchmark: flight-log cost per bridge step, file size, and the post-flight pipeline.

    .venv/bin/python benchmarks/bench_flightlog.py [--n 8] [--duration 400] [--rate 10]

One "step" is what nf-bridge logs per GLOBAL_POSITION_INT it receives: the raw datagram
in, the vehicle state (+ pose, LocationFix), one guidance step (n-1 neighbours), one setpoint and
the raw setpoint datagram out. Each vehicle writes its own file (as with
``nf-bridge --log``); then the files are merged, read back and analysed as
``nf-sitl fly`` / ``nf-log analyze`` do. Real nf_step calls produce the guidance records.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from bridge.flightlog import FlightLogWriter
from bridge.flightlog.analysis import analyze_log
from bridge.flightlog.merge import merge
from bridge.flightlog.reader import read_log
from bridge.flightlog.rerun import rerun
from bridge.guidance import MissionConfig, nf_step


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=8, help="vehicles")
    p.add_argument("--duration", type=float, default=400.0, help="simulated seconds")
    p.add_argument("--rate", type=float, default=10.0, help="position samples per second")
    args = p.parse_args()
    cfg = MissionConfig()
    mission = {"n": args.n, "radius_m": cfg.radius_m, "collision_radius_m": 5.0,
               "max_speed_m_s": cfg.max_speed_m_s}  # fmt: skip
    rng = np.random.default_rng(0)
    q = rng.uniform(-150, 150, size=(args.n, 2))
    target = np.zeros(2)
    steps = int(args.duration * args.rate)
    dt = 1.0 / args.rate
    codecs = [mavlink2.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(args.n)]
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    start_ns = time.time_ns()
    with tempfile.TemporaryDirectory() as tmp:
        paths = [Path(tmp) / f"v{i + 1}.mcap" for i in range(args.n)]
        logs = [FlightLogWriter(pth, mission, start_ns) for pth in paths]
        log_s = 0.0
        for k in range(steps):
            t = k * dt
            vel = np.zeros_like(q)
            for i in range(args.n):
                nbrs = np.delete(q, i, axis=0)
                step = nf_step(q[i], nbrs, target, cfg)
                vel[i] = step.vel_ne_m_s
                gpi = (
                    codecs[i]
                    .global_position_int_encode(
                        int(t * 1000), 473977420, 85455940, 508000, 20000, 100, 100, 0, 0
                    )
                    .pack(codecs[i])
                )
                sp = gcs.set_position_target_local_ned_encode(
                    int(t * 1000), i + 1, 1, 1, 2503, 0, 0, 0, *vel[i], 0, 0, 0, 0, 0, 0
                ).pack(gcs)
                t0 = time.perf_counter()
                lg = logs[i]
                lg.mavlink(i + 1, t, "in", gpi)
                lg.vehicle_state(
                    i + 1, t, north_m=q[i, 0], east_m=q[i, 1], down_m=-20.0,
                    vn_m_s=vel[i, 0], ve_m_s=vel[i, 1], lat_deg=47.39, lon_deg=8.54, alt_m=508.0,
                    mode="OFFBOARD", armed=True, phase="track",
                )  # fmt: skip
                lg.guidance(
                    i + 1,
                    t,
                    own_ne_m=q[i],
                    neighbours_ne_m=nbrs,
                    target_ne_m=target,
                    step=step,
                    neighbour_ids=[j + 1 for j in range(args.n) if j != i],
                )
                lg.setpoint(i + 1, t, vn_m_s=vel[i, 0], ve_m_s=vel[i, 1], type_mask=2503)
                lg.mavlink(i + 1, t, "out", sp)
                if i == 0:
                    lg.target(t, 0.0, 0.0, cfg.radius_m)
                log_s += time.perf_counter() - t0
            q = q + dt * vel
        for lg in logs:
            lg.close()
        per_vehicle = [pth.stat().st_size for pth in paths]
        out = Path(tmp) / "flight.mcap"
        t0 = time.perf_counter()
        merge(paths, out)
        merge_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        flight = read_log(out)
        read_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        a = analyze_log(flight)
        analyze_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        report = rerun(flight)
        rerun_s = time.perf_counter() - t0
        merged_size = out.stat().st_size

    n_steps = steps * args.n
    print(f"setup: {args.n} vehicles x {args.duration:g} s at {args.rate:g} Hz = {n_steps} steps, "
          f"python {platform.python_version()}, {os.cpu_count()} cpus")  # fmt: skip
    print(
        f"writer: {1e6 * log_s / n_steps:.0f} us per bridge step "
        "(raw in, state, pose, LocationFix, guidance, setpoint, raw out), "
        f"{1e2 * log_s / n_steps * args.rate:.2f} % of one core per vehicle at {args.rate:g} Hz"
    )
    print(
        f"file: {np.mean(per_vehicle) / args.duration / 1024:.1f} KiB per vehicle-second "
        f"(zstd, 1 s chunks); merged {merged_size / 2**20:.1f} MiB, "
        f"{len(flight.messages)} messages"
    )
    print(
        f"post-flight: merge {merge_s:.2f} s, read {read_s:.2f} s, analyze {analyze_s:.2f} s, "
        f"rerun {rerun_s:.2f} s ({report.steps} steps, max |dv| {report.max_vel_diff_m_s:g})"
    )
    print(
        f"final eta_d {a.metrics['eta_d']:.4f}, spacing error "
        f"{a.metrics['spacing_error_deg']:.2f} deg"
    )


if __name__ == "__main__":
    main()
