"""Benchmark: how often a frozen bridge's first act on thawing is a setpoint from before.

    .venv/bin/python benchmarks/bench_stall_window.py [--cycles 100] [--resend-rate 200]
        [--bin DIR] [--seed 0]

Set-up: one ``mock-autopilot`` PX4 vehicle at ``--speed 5`` with the hold failsafe
(COM_OBL_RC_ACT = 5) and COM_OF_LOSS_T = 1 s (0.2 s of wall time), and one ``nf-bridge``
without ``--resume`` re-sending setpoints at ``--resend-rate`` (simulated Hz: 200 is
1000 a wall second), so that the daemon is inside its send path as often as possible.
Each cycle starts a bridge, which takes the vehicle (off the ground the first time, out
of the hold afterwards), waits for 1 s of wall time in OFFBOARD, then a random 0 to
50 ms and a random part of a millisecond (spun, not slept), SIGSTOPs the bridge for
0.6 s of wall time (3 s simulated: the failsafe takes the vehicle), SIGCONTs it and
watches 0.4 s more. A bridge that acts on what it knew before
its stall sends a setpoint, and PX4's mode fallback, which the mock models, clears at
the first setpoint: "offboard signal back" in the mock's log. The correct bridge reads
the hold in its backlog and sends nothing. The cycle ends with SIGTERM.

``--bin`` names the directory of the ``mock-autopilot`` and ``nf-bridge`` to run (default:
this interpreter's), so that two versions of the code can be measured in one sitting.
Prints one JSON record: cycles, how many let a pre-stall setpoint through (the mock's
count), and the bridge's own counts of setpoints dropped (decided before a stall) and
sent across one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "bridge"))

from bridge_fleet import BIN, GcsListener, default_mission, free_base_port

SPEED = 5.0
STALL_WALL_S = 0.6


def wait_for(cond, timeout_s: float, what: str):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.01)
    raise TimeoutError(f"no {what} within {timeout_s} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=100, help="stalls to try (default 100)")
    ap.add_argument("--resend-rate", type=float, default=200.0,
                    help="the bridge's --resend-rate, simulated Hz (default 200)")  # fmt: skip
    ap.add_argument(
        "--bin",
        type=Path,
        default=BIN,
        help="directory of mock-autopilot and nf-bridge (default: this venv's)",
    )
    ap.add_argument("--seed", type=int, default=0, help="for the random delays (default 0)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="bench-stall-"))
    gcs = GcsListener()
    base = free_base_port(1)
    mission = default_mission(1)
    mock_log = tmp / "mock.log"
    with open(mock_log, "wb") as out:
        mock = subprocess.Popen(
            [str(args.bin / "mock-autopilot"), "--vehicles", "1", "--personality", "px4",
             "--base-port", str(base), "--gcs-port", str(gcs.port), "--speed", str(SPEED),
             "--failsafe", "hold", "--param", "COM_OF_LOSS_T=1"],
            stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    bridge_argv = [
        str(args.bin / "nf-bridge"), "--connect", f"udpin:127.0.0.1:{base}",
        "--target", f"{mission.target_lat_deg},{mission.target_lon_deg}",
        "--time-scale", str(SPEED), "--resend-rate", str(args.resend_rate),
        "--link-timeout", "20", "--position-timeout", "3", "--vehicle", "0",
    ]  # fmt: skip
    record: dict[str, object] = {
        "bin": str(args.bin), "cycles": 0, "setpoint_after_stall": 0, "no_failsafe": 0,
        "bridge_dropped_stale": 0, "bridge_sent_across_stall": 0, "stalls_reported": 0,
        "resend_rate_sim_hz": args.resend_rate, "speed": SPEED, "stall_wall_s": STALL_WALL_S,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        "load_at_start": os.getloadavg()[0],
    }  # fmt: skip
    started = time.monotonic()
    try:
        for k in range(args.cycles):
            blog = tmp / f"bridge{k}.log"
            with open(blog, "wb") as out:
                bridge = subprocess.Popen(bridge_argv, stdout=out, stderr=subprocess.STDOUT)
            try:
                wait_for(lambda: gcs.mode(1, "px4") == "OFFBOARD", 30, "OFFBOARD")
                time.sleep(1.0 + rng.uniform(0.0, 0.05))
                mark = mock_log.stat().st_size
                # The kernel fires timers that fall within 50 us together, so a stop sent
                # on waking from a sleep lands a fixed time into the bridge's own wake-up
                # (at --resend-rate 200, one every wall millisecond): spin a random part
                # of a millisecond first, so that the stop falls anywhere in it.
                spin_until = time.perf_counter() + rng.uniform(0.0, 1e-3)
                while time.perf_counter() < spin_until:
                    pass
                bridge.send_signal(signal.SIGSTOP)
                time.sleep(STALL_WALL_S)
                failsafe = gcs.mode(1, "px4") == "AUTO.LOITER"
                bridge.send_signal(signal.SIGCONT)
                time.sleep(0.4)
                after = mock_log.read_bytes()[mark:].decode(errors="replace")
                record["cycles"] = k + 1
                record["no_failsafe"] += int(not failsafe)  # type: ignore[operator]
                record["setpoint_after_stall"] += int(  # type: ignore[operator]
                    failsafe and "vehicle 1: offboard signal back" in after
                )
            finally:
                bridge.send_signal(signal.SIGCONT)
                bridge.terminate()
                bridge.wait(10)
            text = blog.read_text(errors="replace")
            record["stalls_reported"] += len(re.findall("event loop stalled", text))  # type: ignore[operator]
            record["bridge_dropped_stale"] += text.count("decided before a stall was not sent")  # type: ignore[operator]
            record["bridge_sent_across_stall"] += text.count("a setpoint was sent across a stall")  # type: ignore[operator]
            # The vehicle, in the hold (or back in OFFBOARD, then in the hold again within
            # COM_OF_LOSS_T), is the next bridge's to take.
            wait_for(lambda: gcs.mode(1, "px4") == "AUTO.LOITER", 10, "the hold")
    finally:
        mock.terminate()
        mock.wait(10)
        gcs.close()
    record["wall_s"] = round(time.monotonic() - started, 1)
    record["logs"] = str(tmp)
    print(json.dumps(record))


if __name__ == "__main__":
    main()
