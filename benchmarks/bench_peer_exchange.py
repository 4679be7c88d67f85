"""Benchmark: what the peer exchange costs one bridge, against team size N.

    .venv/bin/python benchmarks/bench_peer_exchange.py [--sizes 8,32,64] [--window 10] [--arrival]

Set-up, per N: this process is one bridge's peer path, the real one: a
:class:`bridge.daemon.Daemon` whose mission frame is set from one own fix, its
``PeerExchange`` bound to a loopback port, and an asyncio loop that runs the guidance
step's peer work 10 times a second (drain the socket, carry the table forward to now,
expire, as ``ControlPath.control`` and the tick loop do). A second process sends the
reports of N - 1 peers at 10 Hz each (GLOBAL_POSITION_INT as a bridge encodes them),
spread evenly over each 100 ms, as peers that are not in step (real PX4 instances)
send them. The CPU time of this process over ``--window`` wall seconds, less that of the
same loop with no peer sending (measured in the same run), is the peer exchange's cost
(CPU time: ``time.process_time``, user + system).

Two ways of reading, each measured:

- ``step``: the bridge's way: the socket is not watched, the step drains it;
- ``arrival``: the socket watched by the event loop and read as each report comes (the
  bridge's earlier way), the step unchanged.

Printed per N: reports a second, % of a core, microseconds per report, and the wake-ups
a second of this process (voluntary context switches); then one JSON record.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import time
from typing import Any

import psutil

from bridge.cli import build_parser, config_from_args
from bridge.daemon import Daemon
from bridge.mavlink.codec import MavlinkCodec

LAT, LON = 47.397742, 8.545594
STEP_HZ = 10.0

SENDER = r"""
import math, socket, sys, time
import pymap3d
from bridge.mavlink.codec import MavlinkCodec
port, peers = int(sys.argv[1]), int(sys.argv[2])
seconds, radius = float(sys.argv[3]), float(sys.argv[4])
codecs = [MavlinkCodec(10 + i, 191) for i in range(peers)]
# The team in its slots on the circle about the target; the measuring bridge is slot 0.
fixes = []
for i in range(peers):
    b = 2.0 * math.pi * (i + 1) / (peers + 1)
    lat, lon, _ = pymap3d.ned2geodetic(radius * math.cos(b), radius * math.sin(b), 0.0,
                                       47.397742, 8.545594, 0.0)
    fixes.append((int(lat * 1e7), int(lon * 1e7)))
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
period = 0.1 / peers  # N - 1 reports evenly over each 100 ms
t0 = time.monotonic(); k = 0
while time.monotonic() - t0 < seconds:
    i = k % peers
    tb = int((time.monotonic() - t0) * 1000) + 1
    m = codecs[i].mav.global_position_int_encode(
        tb, fixes[i][0], fixes[i][1], 520000, 20000, 10, 5, 0, 0)
    sock.sendto(codecs[i].encode(m), ("127.0.0.1", port))
    k += 1
    delay = t0 + k * period - time.monotonic()
    if delay > 0:
        time.sleep(delay)
"""


def radius_for(n: int) -> float:
    """The mission radius of a team of n: 50 m, or 2.4 n m once the slots need more
    (3 delta_1 between neighbours, as benchmarks/bench_guidance_step.py)."""
    return max(50.0, 2.4 * n)


def _daemon(n: int) -> Daemon:
    radius = radius_for(n)
    args = build_parser().parse_args(
        ["--connect", "udpin:127.0.0.1:0", "--target", f"{LAT},{LON}",
         "--peer-listen", "127.0.0.1:0", "--radius", str(radius)]
    )  # fmt: skip
    d = Daemon(config_from_args(args))
    c = MavlinkCodec(1, 1)
    d.path.on_link_data(c.encode(c.mav.heartbeat_encode(2, 12, 157, 393216, 4)), ("x", 1))
    # The own vehicle at slot 0 on the circle, radius north of the target.
    lat, lon = int((LAT + radius / 111_132.0) * 1e7), int(LON * 1e7)
    fix = c.mav.global_position_int_encode(1, lat, lon, 520_000, 20_000, 0, 0, 0, 0)
    d.path.on_link_data(c.encode(fix), ("x", 1))
    assert d.path.frame is not None
    return d


async def _measure(
    peers: int, mode: str, window_s: float, far: bool = True, n: int = 8
) -> dict[str, Any]:
    d = _daemon(n)
    path = d.path
    await path.exchange.start()
    port = path.exchange.listen_port
    assert port is not None
    sock = path.exchange._unicast
    assert sock is not None
    loop = asyncio.get_running_loop()
    if mode == "arrival":
        loop.add_reader(sock.fileno(), path.exchange.drain)
    sender = None
    if peers:
        sender = subprocess.Popen(
            [
                sys.executable,
                "-c",
                SENDER,
                str(port),
                str(peers),
                str(window_s + 3.0),
                str(radius_for(n)),
            ]
        )
    me = psutil.Process()
    try:

        async def steps(until: float) -> None:
            nxt = time.monotonic()
            while time.monotonic() < until:
                now = path.now()
                path.exchange.drain()
                path.peers.expire(now)
                path.peers.positions_ne_m(now)
                if far:
                    path._read_far_peers(now)
                nxt += 1.0 / STEP_HZ
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))

        await steps(time.monotonic() + 1.5)  # every peer heard, the socket in use
        received0, skipped0 = path.exchange.received, path.exchange.skipped
        cpu0, ctx0, w0 = time.process_time(), me.num_ctx_switches().voluntary, time.monotonic()
        await steps(w0 + window_s)
        cpu1, ctx1, w1 = time.process_time(), me.num_ctx_switches().voluntary, time.monotonic()
        received = path.exchange.received - received0
        skipped = path.exchange.skipped - skipped0
    finally:
        if mode == "arrival":
            loop.remove_reader(sock.fileno())
        await path.exchange.close()
        if sender is not None:
            sender.kill()
            sender.wait(timeout=10)
    wall = w1 - w0
    cpu = cpu1 - cpu0
    return {
        "peers": peers,
        "mode": mode,
        "team_heard": len(path.peers),
        "far": far,
        "reports_per_s": (received + skipped) / wall,
        "decoded_per_s": received / wall,
        "pct_core": 100.0 * cpu / wall,
        "wakeups_per_s": (ctx1 - ctx0) / wall,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--sizes", default="8,32,64", help="team sizes N (default 8,32,64)")
    p.add_argument("--window", type=float, default=10.0, help="wall s measured per case")
    p.add_argument("--arrival", action="store_true",
                   help="also the earlier way of reading, each report as it comes")  # fmt: skip
    args = p.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",")]
    print(
        f"setup: one bridge's peer path, steps at {STEP_HZ:g} Hz, N - 1 peers at 10 Hz each "
        f"spread evenly, {args.window:g} s a case; python {platform.python_version()}, "
        f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}"
    )
    rows = []
    cases = [("step", True), ("step", False)] + ([("arrival", False)] if args.arrival else [])
    for mode, far in cases:
        base = asyncio.run(_measure(0, mode, args.window, far))
        rows.append(base)
        label = f"{mode}{', far peers read at 2 Hz' if far else ', every report read'}"
        print(
            f"{label}: N=  1 baseline: {base['pct_core']:.2f} % of a core, "
            f"{base['wakeups_per_s']:.0f} wake-ups/s"
        )
        for n in sizes:
            r = asyncio.run(_measure(n - 1, mode, args.window, far, n))
            extra = r["pct_core"] - base["pct_core"]
            r["n"] = n
            r["cost_pct_core"] = extra
            r["us_per_report"] = 1e4 * extra / r["reports_per_s"] if r["reports_per_s"] else None
            rows.append(r)
            print(
                f"  N={n:3d} (radius {radius_for(n):g} m): {r['reports_per_s']:6.0f} reports/s, "
                f"{r['decoded_per_s']:6.0f} decoded (team heard {r['team_heard'] + 1}), "
                f"{r['pct_core']:.2f} % of a core, peer exchange {extra:.2f} % = "
                f"{r['us_per_report']:.1f} us a report, {r['wakeups_per_s']:.0f} wake-ups/s"
            )
    print(f"load at end {os.getloadavg()[0]:.2f}")
    print(json.dumps({"sizes": sizes, "window_s": args.window, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
