"""Benchmark: does real PX4 SIH survive arming while it is starved of CPU? No bridge.

    .venv/bin/python benchmarks/bench_px4_starved_arming.py [--rounds 20] [--vehicles 2]
        [--quota 0.6] [--speed 2] [--param NAME=VALUE ...] [--px4-sitl DIR]

Set-up: each round starts ``--vehicles`` PX4 SIH instances (as the harness does:
``sitl.firmware.plan_px4``) at ``--speed``, waits until every one reports a position
fix and a ready-to-arm state, then sends each, over its onboard link, a take-off command
(MAV_CMD_NAV_TAKEOFF: AUTO.TAKEOFF to 10 m) and an arm command, and watches them for
``--watch`` wall seconds. A vehicle is *faulted* when, after it armed, it says "No valid
data from Baro" or "No valid data from Compass" (STATUSTEXT) or leaves AUTO.TAKEOFF /
AUTO.LOITER for a mode nobody asked for. ``--param`` passes PX4 parameters to every
instance (``PX4_PARAM_*``), ``--skip-module NAME`` leaves out a module rcS would start,
and ``--nice N`` runs the instances at another nice value: ways round, to try.

``--quota F`` runs the instances inside a cgroup v1 ``cpu`` group limited to F cores
(``cpu.cfs_quota_us``, 100 ms periods; needs root and /sys/fs/cgroup/cpu): the way a
throttled CI container starves them. ``--quota 0`` runs them unconstrained, as the
baseline in the same run. ``--realtime`` gives that group a real-time budget of the same
size, so that PX4's threads keep the SCHED_FIFO priorities they ask for (as root); without
it, or as any other user, they run SCHED_OTHER. Prints one line a round and one JSON
record last: rounds, faulted rounds, and how often each instance index faulted.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink import mavutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.firmware import locate, plan_px4, prepare_px4
from sitl.ports import find_instances, find_ports, px4_ports

HOME = (47.397742, 8.545594, 488.0)
CGROUP = Path("/sys/fs/cgroup/cpu")
PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
            7: "STABILIZED"}  # fmt: skip
PX4_AUTO = {2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
FAULT_TEXTS = ("No valid data from Baro", "No valid data from Compass")


def px4_mode(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = PX4_MAIN.get(main, str(main))
    return f"AUTO.{PX4_AUTO.get(sub, sub)}" if name == "AUTO" else name


def cgroup(quota: float, realtime: bool) -> Path | None:
    if quota <= 0:
        return None
    group = CGROUP / f"nf-bench-{os.getpid()}"
    group.mkdir(exist_ok=True)
    (group / "cpu.cfs_period_us").write_text("100000")
    (group / "cpu.cfs_quota_us").write_text(str(int(quota * 100000)))
    if realtime:  # PX4 run as root gives its threads SCHED_FIFO: let the group have them
        (group / "cpu.rt_period_us").write_text("100000")
        (group / "cpu.rt_runtime_us").write_text(str(int(quota * 100000)))
    return group


def one_round(build: Path, args: argparse.Namespace, group: Path | None, k: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="nf-starved-"))
    n = args.vehicles
    instances = find_instances("px4", n)
    ports = find_ports(n, 0, autopilot_ports=px4_ports)
    rc = prepare_px4(build, tmp)
    for name in args.skip_module:  # rcS's "NAME start" then does nothing
        link = tmp / "px4-bin" / f"px4-{name}"
        link.unlink()
        link.write_text("#!/bin/sh\nexit 0\n")
        link.chmod(0o755)
    offboard = [ports.base + 3 * i for i in range(n)]
    gcs = ports.base + 3 * n  # a port nobody reads: this benchmark talks on the onboard link
    params = dict(p.split("=", 1) for p in args.param)
    vehicles = plan_px4(build, tmp, rc, instances, offboard, gcs, HOME, 10.0, args.speed,
                        params=params)  # fmt: skip
    links = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}", source_system=250)
             for p in offboard]  # fmt: skip
    procs = []
    procs_file = None if group is None else str(group / "cgroup.procs")

    def pre() -> None:
        if procs_file is not None:
            Path(procs_file).write_text(str(os.getpid()))
        if args.nice:
            os.nice(args.nice)

    try:
        for v in vehicles:
            assert v.spec.cwd is not None
            v.spec.cwd.mkdir(parents=True, exist_ok=True)
            with open(tmp / f"{v.spec.name}.log", "wb") as log:
                procs.append(subprocess.Popen(
                    v.spec.argv, env={**os.environ, **v.spec.env}, cwd=v.spec.cwd, stdout=log,
                    stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=pre,
                ))  # fmt: skip
        state = [{"fix": False, "ready": False, "armed_at": None, "mode": "", "fault": ""}
                 for _ in range(n)]  # fmt: skip
        deadline = time.monotonic() + 60.0
        sent = [False] * n
        while time.monotonic() < deadline:
            for i, link in enumerate(links):
                msg = link.recv_match(blocking=False)
                while msg is not None:
                    read(msg, state[i])
                    msg = link.recv_match(blocking=False)
                s = state[i]
                if not sent[i] and s["fix"] and s["ready"] and link.target_system:
                    link.mav.command_long_send(link.target_system, 1, 22, 0,
                                               0, 0, 0, float("nan"), float("nan"), float("nan"),
                                               HOME[2] + 10.0)  # fmt: skip
                    link.mav.command_long_send(link.target_system, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                    sent[i] = True
                    deadline = max(deadline, time.monotonic() + args.watch)
                elif sent[i] and s["armed_at"] is None and time.monotonic() > deadline - 5:
                    link.mav.command_long_send(link.target_system, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            if all(s["armed_at"] and time.monotonic() - s["armed_at"] > args.watch for s in state):
                break
            time.sleep(0.01)
        return {
            "round": k,
            "armed": [s["armed_at"] is not None for s in state],
            "fault": [s["fault"] for s in state],
            "mode": [s["mode"] for s in state],
        }
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, 9)
            p.wait()
        for link in links:
            link.close()
        shutil.rmtree(tmp, ignore_errors=True)


def read(msg, s: dict) -> None:
    kind = msg.get_type()
    if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
        armed = bool(msg.base_mode & 128)
        s["mode"] = px4_mode(msg.custom_mode)
        if armed and s["armed_at"] is None:
            s["armed_at"] = time.monotonic()
        if s["armed_at"] and not s["fault"] and s["mode"] not in ("AUTO.TAKEOFF", "AUTO.LOITER"):
            s["fault"] = f"mode {s['mode']}"
    elif kind == "GPS_RAW_INT" and msg.fix_type >= 3:
        s["fix"] = True
    elif kind == "SYS_STATUS" and msg.onboard_control_sensors_health & (1 << 28):
        s["ready"] = True  # MAV_SYS_STATUS_PREARM_CHECK
    elif (
        kind == "STATUSTEXT"
        and s["armed_at"]
        and not s["fault"]
        and any(t in msg.text for t in FAULT_TEXTS)
    ):
        s["fault"] = msg.text.strip()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--vehicles", type=int, default=2)
    ap.add_argument("--quota", type=float, default=0.6, help="cores for the instances (0: none)")
    ap.add_argument("--speed", type=float, default=2.0)
    ap.add_argument("--watch", type=float, default=8.0, help="wall seconds watched after arming")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument(
        "--realtime",
        action="store_true",
        help="let the group run real-time threads (PX4's own, as root) in the quota",
    )
    ap.add_argument(
        "--skip-module",
        action="append",
        default=[],
        metavar="NAME",
        help="a PX4 module rcS starts that is not started (e.g. tone_alarm)",
    )
    ap.add_argument("--nice", type=int, default=0, help="nice increment for the instances")
    ap.add_argument("--px4-sitl", default=None)
    args = ap.parse_args(argv)
    build = locate("px4", args.px4_sitl)
    group = cgroup(args.quota, args.realtime)
    rows = []
    try:
        for k in range(args.rounds):
            row = one_round(build, args, group, k)
            rows.append(row)
            print(json.dumps(row), flush=True)
    finally:
        if group is not None:
            group.rmdir()
    faulted = [r for r in rows if any(r["fault"])]
    by_index = [sum(1 for r in rows if r["fault"][i]) for i in range(args.vehicles)]
    print(json.dumps({
        "setup": {"vehicles": args.vehicles, "speed": args.speed, "quota_cores": args.quota,
                  "params": args.param, "watch_s": args.watch, "nice": args.nice,
                  "skipped": args.skip_module, "realtime": args.realtime},
        "rounds": len(rows), "armed_rounds": sum(all(r["armed"]) for r in rows),
        "faulted_rounds": len(faulted), "faulted_by_index": by_index,
        "load_1min": os.getloadavg()[0],
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
