"""Benchmark: merge and analyse a long flight log (default 1 hour, 8 vehicles) in bounded memory.

    nice -n 19 .venv/bin/python benchmarks/bench_longlog.py [--minutes 60] [--n 8]
        [--before REF] [--keep DIR | --reuse DIR]

1. Generates the per-vehicle files as a flight writes them: one real ``FlightLogWriter``
   per vehicle (as ``nf-bridge --log``) plus the harness's journal, on the topics a bridge
   flying with ``--estimate`` writes, at a bridge's rates, with the raw MAVLink kept. Per
   vehicle and simulated second: 10 GLOBAL_POSITION_INT in, each giving a state (+ pose,
   fix), a target estimate (+ fix) stamped at the filter's time 0.15 s back, one real
   ``nf_step`` (guidance record), a setpoint and its datagram out; 10 POSITION_TARGET_LOCAL_NED
   in (the autopilot's report of the last setpoint); 10 DISTANCE_SENSOR in, each a range
   stamped at its reading time; 10 setpoint resends (20 Hz to the autopilot); 1 HEARTBEAT,
   SYS_STATUS and SYSTEM_TIME in, 2 EXTENDED_SYS_STATE, 0.5 HOME_POSITION, 1 HEARTBEAT
   out. The journal holds the fixed ground truth at 1 Hz. Bridges' clocks are offset
   from each other by a fraction of a step (they sample at their own instants).
2. Runs ``nf-log merge`` and ``nf-log analyze --json`` each in a fresh interpreter and
   reports wall time, CPU time (user + system, ``os.wait4``) and peak RSS (the child's
   VmHWM) of that child, and the same of an interpreter that only imports what each
   command imports.
3. With ``--before REF``, runs the same two commands on the code of git revision REF
   (``git archive``) too, and checks that both merges wrote the same bytes and both
   analyses printed the same JSON.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from bridge.flightlog import FlightLogWriter
from bridge.guidance import MissionConfig, nf_step
from bridge.mavlink.ranges import encode_range

REPO = Path(__file__).resolve().parents[1]
START_NS = 1_765_000_000_000_000_000
ORIGIN = (47.397742, 8.545594, 488.0)
TARGET_NE = np.array([40.0, -30.0])
STEP_S = 0.1  # GLOBAL_POSITION_INT period the bridge asks for (10 Hz)
ESTIMATE_LAG_S = 0.15
PRIOR_SIGMA_M = 30.0
M_PER_DEG_LAT = 111_320.0


@dataclass
class Vehicle:
    sysid: int
    log: FlightLogWriter
    ap: Any  # the autopilot's pymavlink encoder
    gcs: Any  # the bridge's encoder
    q: np.ndarray
    vel: np.ndarray
    offset_s: float


def _mission(n: int, index: int) -> dict[str, Any]:
    """What nf-bridge --estimate stores: the config and its flags (connect differs)."""
    m: dict[str, Any] = asdict(MissionConfig())
    m.update(
        n=n, vehicle_index=index, connect=f"udpin:127.0.0.1:{14540 + index}",
        target_lat_deg=ORIGIN[0] + TARGET_NE[0] / M_PER_DEG_LAT, target_lon_deg=ORIGIN[1],
        altitude_m=20.0, end_action="land", time_scale=1.0, estimate=True,
        target_prior_sigma_m=PRIOR_SIGMA_M, target_velocity_prior_sigma_m_s=1.0,
        target_model="fixed", range_lag_s=0.2, origin_lat_deg=ORIGIN[0],
        origin_lon_deg=ORIGIN[1], origin_alt_m=ORIGIN[2],
    )  # fmt: skip
    return m


def _lat_lon(q: np.ndarray) -> tuple[float, float]:
    lat = ORIGIN[0] + float(q[0]) / M_PER_DEG_LAT
    lon = ORIGIN[1] + float(q[1]) / (M_PER_DEG_LAT * math.cos(math.radians(ORIGIN[0])))
    return lat, lon


def _in(v: Vehicle, t: float, msg: Any) -> None:
    v.log.mavlink(v.sysid, t, "in", msg.pack(v.ap))


def _out(v: Vehicle, t: float, msg: Any) -> None:
    v.log.mavlink(v.sysid, t, "out", msg.pack(v.gcs))


def _setpoint(v: Vehicle, t: float) -> None:
    vn, ve = float(v.vel[0]), float(v.vel[1])
    _out(v, t, v.gcs.set_position_target_local_ned_encode(
        int(t * 1000), v.sysid, 1, 1, 2503, 0, 0, 0, vn, ve, 0.0, 0, 0, 0, 0.0, 0))  # fmt: skip
    v.log.setpoint(v.sysid, t, vn_m_s=vn, ve_m_s=ve, vd_m_s=0.0, yaw_rad=0.0, type_mask=2503)


def _step(v: Vehicle, k: int, team: np.ndarray, cfg: MissionConfig) -> None:
    """What one bridge logs in one 0.1 s step, in the order it happens."""
    t = k * STEP_S + v.offset_s
    ms = int(t * 1000)
    lat, lon = _lat_lon(v.q)
    _in(v, t, v.ap.global_position_int_encode(
        ms, int(lat * 1e7), int(lon * 1e7), 508000, 20000,
        int(v.vel[0] * 100), int(v.vel[1] * 100), 0, 0))  # fmt: skip
    t_est = max(t - ESTIMATE_LAG_S, 0.0)
    sigma = max(0.5, PRIOR_SIGMA_M * math.exp(-t_est / 120.0))
    err = sigma * np.array([math.cos(0.01 * k), math.sin(0.01 * k)]) * 0.5
    v.log.target_estimate(
        t_est, v.sysid, north_m=float(TARGET_NE[0] + err[0]), east_m=float(TARGET_NE[1] + err[1]),
        vn_m_s=0.0, ve_m_s=0.0, cov_ne_m2=[sigma**2, 0.1 * sigma, 0.1 * sigma, sigma**2],
    )  # fmt: skip
    v.log.vehicle_state(
        v.sysid, t, north_m=float(v.q[0]), east_m=float(v.q[1]), down_m=-20.0,
        vn_m_s=float(v.vel[0]), ve_m_s=float(v.vel[1]), vd_m_s=0.0, lat_deg=lat, lon_deg=lon,
        alt_m=508.0, mode="OFFBOARD", armed=True, phase="track",
    )  # fmt: skip
    others = [j for j in range(team.shape[0]) if j != v.sysid - 1]
    nbrs = team[others]
    step = nf_step(v.q, nbrs, TARGET_NE, cfg)
    v.log.guidance(
        v.sysid, t, own_ne_m=v.q, neighbours_ne_m=nbrs, target_ne_m=TARGET_NE, step=step,
        neighbour_ids=[j + 1 for j in others],
    )  # fmt: skip
    v.vel = np.asarray(step.vel_ne_m_s, dtype=np.float64)
    _setpoint(v, t)
    t_rep = t + 0.03  # the autopilot reports the setpoint it now tracks
    _in(v, t_rep, v.ap.position_target_local_ned_encode(
        int(t_rep * 1000), 1, 2503, 0, 0, 0, float(v.vel[0]), float(v.vel[1]), 0.0,
        0, 0, 0, 0, 0))  # fmt: skip
    t_rng = t + 0.05
    r = float(math.hypot(*(v.q - TARGET_NE), 20.0))
    _in(v, t_rng, encode_range(v.ap, int(t_rng * 1000) - 4, r))
    v.log.range(
        (int(t_rng * 1000) - 4) / 1000.0, v.sysid, range_m=r, variance_m2=1.0 + 0.01 * r,
        north_m=float(v.q[0]), east_m=float(v.q[1]), down_m=-20.0,
    )  # fmt: skip
    _setpoint(v, t + 0.05)  # resent between steps: 20 Hz to the autopilot
    t_slow = t + 0.07
    if k % 10 == 0:
        _in(v, t_slow, v.ap.heartbeat_encode(2, 12, 157, 393216, 4))
        _in(v, t_slow, v.ap.sys_status_encode(0, 0, 0, 500, 12000, -1, 80, 0, 0, 0, 0, 0, 0))
        _in(v, t_slow, v.ap.system_time_encode(START_NS // 1000 + int(t_slow * 1e6), ms))
        _out(v, t_slow, v.gcs.heartbeat_encode(6, 8, 0, 0, 4))
    if k % 5 == 0:
        _in(v, t_slow, v.ap.extended_sys_state_encode(0, 2))
    if k % 20 == 0:
        lat0, lon0 = int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7)
        home = v.ap.home_position_encode(lat0, lon0, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
        _in(v, t_slow, home)


def write_flight(out_dir: Path, n: int, minutes: float) -> list[Path]:
    """The n bridges' files and the journal of a ``minutes``-long flight (see the module
    docstring); returns their paths, vehicles first."""
    cfg = MissionConfig()
    steps = round(minutes * 60.0 / STEP_S)
    rng = np.random.default_rng(0)
    vehicles = []
    for i in range(n):
        log = FlightLogWriter(out_dir / f"v{i + 1}.mcap", _mission(n, i), START_NS)
        q = np.array([-150.0, 10.0 * i]) + rng.uniform(-1.0, 1.0, 2)
        vehicles.append(
            Vehicle(
                sysid=i + 1,
                log=log,
                q=q,
                vel=np.zeros(2),
                offset_s=STEP_S * i / (n + 1),
                ap=mavlink2.MAVLink(None, srcSystem=i + 1, srcComponent=1),
                gcs=mavlink2.MAVLink(None, srcSystem=255, srcComponent=190),
            )
        )
    journal_path = out_dir / "harness.mcap"
    mission = {"n": n, "radius_m": cfg.radius_m, "collision_radius_m": cfg.collision_radius_m,
               "max_speed_m_s": cfg.max_speed_m_s, "duration_s": minutes * 60.0}  # fmt: skip
    with FlightLogWriter(journal_path, mission, START_NS) as journal:
        journal.event(0.0, "info", None, f"harness: started the mock and {n} bridges")
        for v in vehicles:
            v.log.event(0.0, "info", v.sysid, "mission frame origin set")
            for j in range(n):
                if j + 1 != v.sysid:
                    v.log.event(0.01, "info", v.sysid, f"peer {j + 1} joined")
        for k in range(steps):
            team = np.array([v.q for v in vehicles])
            for v in vehicles:
                _step(v, k, team, cfg)
            for v in vehicles:
                v.q = v.q + STEP_S * v.vel
            if k % 10 == 0:
                lat, lon = _lat_lon(TARGET_NE)
                journal.target(k * STEP_S, *TARGET_NE, cfg.radius_m, lat_deg=lat, lon_deg=lon)
        end_s = steps * STEP_S
        for v in vehicles:
            v.log.event(end_s, "info", v.sysid, "tracking: summary")
            v.log.close()
        journal.event(end_s, "info", None, "harness: flight over")
    return [v.log.path for v in vehicles if v.log.path is not None] + [journal_path]


@dataclass
class Run:
    wall_s: float
    cpu_s: float
    max_rss_mb: float
    stdout: str


# Each child runs through this launcher, which writes the peak RSS of its own process
# image (VmHWM) at exit: ru_maxrss of a child on Linux also counts what the benchmark
# itself held when it forked.
LAUNCHER = """
import atexit, os, runpy, sys
def _peak():
    with open("/proc/self/status") as fh:
        hwm = next(line.split()[1] for line in fh if line.startswith("VmHWM:"))
    with open(os.environ["BENCH_PEAK_FILE"], "w") as out:
        out.write(hwm)
atexit.register(_peak)
if sys.argv[1] == "-c":
    exec(sys.argv[2])
else:  # argv[0] becomes the module's path, the rest its arguments
    runpy.run_module("bridge.flightlog.cli", run_name="__main__", alter_sys=True)
"""


def run_child(argv: Sequence[str], pythonpath: Path, cwd: Path) -> Run:
    """Run ``argv`` (``-c CODE`` or nf-log's arguments) in a fresh interpreter with the
    code under ``pythonpath``; CPU time from its rusage (os.wait4), peak RSS its VmHWM.
    ``cwd`` must not hold a ``bridge`` package (it comes first on the path)."""
    peak_file = cwd / "peak_kib"
    env = dict(os.environ, PYTHONPATH=str(pythonpath), BENCH_PEAK_FILE=str(peak_file))
    with tempfile.TemporaryFile() as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-c", LAUNCHER, *argv], stdout=out, env=env, cwd=cwd
        )
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        text = out.read().decode()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)}: exit status {proc.returncode}")
    peak_kib = int(peak_file.read_text())
    return Run(wall, usage.ru_utime + usage.ru_stime, peak_kib / 1024.0, text)


# What each command imports before it reads anything: its RSS floor.
IMPORTS = {
    "merge": "import bridge.flightlog.cli, bridge.flightlog.merge",
    "analyze": "import bridge.flightlog.cli, bridge.flightlog.analysis, bridge.flightlog.latency",
}


def _report(label: str, r: Run) -> None:
    print(f"  {label:<24} wall {r.wall_s:7.1f} s  cpu {r.cpu_s:7.1f} s  "
          f"peak RSS {r.max_rss_mb:7.1f} MB")  # fmt: skip


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def _sources(before: str | None, tmp: Path) -> list[tuple[str, Path]]:
    out = [("streaming (this tree)", REPO)]
    if before is not None:
        old = tmp / "before"
        old.mkdir()
        archive = subprocess.run(
            ["git", "-C", str(REPO), "archive", before, "bridge"], check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
        out.append((f"before ({before})", old))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--minutes", type=float, default=60.0, help="simulated flight length")
    p.add_argument("--n", type=int, default=8, help="vehicles")
    p.add_argument("--before", metavar="REF", help="also run the code of this git revision")
    p.add_argument("--keep", type=Path, metavar="DIR", help="write the logs here and keep them")
    p.add_argument(
        "--reuse", type=Path, metavar="DIR", help="measure the logs a --keep run left in DIR"
    )
    args = p.parse_args()
    print(f"setup: {args.n} vehicles x {args.minutes:g} min simulated, python "
          f"{platform.python_version()}, {os.cpu_count()} cpus, nice {os.nice(0)}")  # fmt: skip
    print("load average at start: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        work = args.reuse or args.keep or tmp
        work.mkdir(parents=True, exist_ok=True)
        if args.reuse is not None:
            inputs = [work / f"v{i + 1}.mcap" for i in range(args.n)] + [work / "harness.mcap"]
            print(f"reusing the logs in {work}")
        else:
            t0, c0 = time.perf_counter(), time.process_time()
            inputs = write_flight(work, args.n, args.minutes)
            print(f"generate: {time.perf_counter() - t0:.0f} s wall, "
                  f"{time.process_time() - c0:.0f} s cpu")  # fmt: skip
        sizes = [pth.stat().st_size for pth in inputs]
        print(f"files: {len(inputs)} inputs, {sum(sizes) / 2**20:.1f} MiB "
              f"({sizes[0] / 2**20:.1f} MiB per vehicle, "
              f"{sizes[0] / (args.minutes * 60) / 1024:.1f} KiB per vehicle-second)")  # fmt: skip
        for command, code in IMPORTS.items():
            _report(f"{command} imports only", run_child(["-c", code], REPO, tmp))
        merged: dict[str, str] = {}
        analyses: dict[str, Any] = {}
        for label, root in _sources(args.before, tmp):
            out = work / f"flight_{len(merged)}.mcap"
            where = "import bridge.flightlog.merge as m; print(m.__file__)"
            print(f"{label}: {run_child(['-c', where], root, tmp).stdout.strip()}")
            r = run_child(["merge", *map(str, inputs), "--out", str(out)], root, tmp)
            _report("merge", r)
            print(f"    {r.stdout.strip()}, {out.stat().st_size / 2**20:.1f} MiB")
            merged[label] = _sha256(out)
            flight = work / "flight_0.mcap"  # both analyse the same file
            r = run_child(["analyze", str(flight), "--json"], root, tmp)
            _report("analyze --json", r)
            analyses[label] = json.loads(r.stdout)
        first = next(iter(analyses.values()))
        keys = ("eta_d", "spacing_error_deg", "target_error_m", "pcrlb_m", "command_latency",
                "samples")  # fmt: skip
        print("analysis: " + ", ".join(f"{k} {first.get(k)}" for k in keys))
        if args.before is not None:
            same_bytes = len(set(merged.values())) == 1
            same_json = all(a == first for a in analyses.values())
            print(f"before vs streaming: merged files identical {same_bytes}, "
                  f"analyze output identical {same_json}")  # fmt: skip
    print("load average at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
