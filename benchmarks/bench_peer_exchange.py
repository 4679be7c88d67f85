"""Benchmark: what the peer exchange costs one bridge, against team size N.

    .venv/bin/python benchmarks/bench_peer_exchange.py [--sizes 8,32,64] [--window 10]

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
import socket, sys, time
from bridge.mavlink.codec import MavlinkCodec
port, peers, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
codecs = [MavlinkCodec(10 + i, 191) for i in range(peers)]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
period = 0.1 / peers  # N - 1 reports evenly over each 100 ms
t0 = time.monotonic(); k = 0
while time.monotonic() - t0 < seconds:
    i = k % peers
    tb = int((time.monotonic() - t0) * 1000) + 1
    m = codecs[i].mav.global_position_int_encode(
        tb, int(47.397742e7) + 100 * i, int(8.545594e7), 520000, 20000, 100, 50, 0, 0)
    sock.sendto(codecs[i].encode(m), ("127.0.0.1", port))
    k += 1
    delay = t0 + k * period - time.monotonic()
    if delay > 0:
        time.sleep(delay)
"""


def _daemon() -> Daemon:
    args = build_parser().parse_args(
        ["--connect", "udpin:127.0.0.1:0", "--target", f"{LAT},{LON}",
         "--peer-listen", "127.0.0.1:0"]
    )  # fmt: skip
    d = Daemon(config_from_args(args))
    c = MavlinkCodec(1, 1)
    d.path.on_link_data(c.encode(c.mav.heartbeat_encode(2, 12, 157, 393216, 4)), ("x", 1))
    lat, lon = int(LAT * 1e7), int(LON * 1e7)
    fix = c.mav.global_position_int_encode(1, lat, lon, 520_000, 20_000, 0, 0, 0, 0)
    d.path.on_link_data(c.encode(fix), ("x", 1))
    assert d.path.frame is not None
    return d


async def _measure(peers: int, mode: str, window_s: float) -> dict[str, Any]:
    d = _daemon()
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
            [sys.executable, "-c", SENDER, str(port), str(peers), str(window_s + 3.0)]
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
                nxt += 1.0 / STEP_HZ
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))

        await steps(time.monotonic() + 1.5)  # every peer heard, the socket in use
        received0 = path.exchange.received
        cpu0, ctx0, w0 = time.process_time(), me.num_ctx_switches().voluntary, time.monotonic()
        await steps(w0 + window_s)
        cpu1, ctx1, w1 = time.process_time(), me.num_ctx_switches().voluntary, time.monotonic()
        received = path.exchange.received - received0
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
        "reports_per_s": received / wall,
        "pct_core": 100.0 * cpu / wall,
        "wakeups_per_s": (ctx1 - ctx0) / wall,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--sizes", default="8,32,64", help="team sizes N (default 8,32,64)")
    p.add_argument("--window", type=float, default=10.0, help="wall s measured per case")
    args = p.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",")]
    print(
        f"setup: one bridge's peer path, steps at {STEP_HZ:g} Hz, N - 1 peers at 10 Hz each "
        f"spread evenly, {args.window:g} s a case; python {platform.python_version()}, "
        f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}"
    )
    rows = []
    for mode in ("step", "arrival"):
        base = asyncio.run(_measure(0, mode, args.window))
        rows.append(base)
        print(
            f"{mode:8s} N=  1 baseline: {base['pct_core']:.2f} % of a core, "
            f"{base['wakeups_per_s']:.0f} wake-ups/s"
        )
        for n in sizes:
            r = asyncio.run(_measure(n - 1, mode, args.window))
            extra = r["pct_core"] - base["pct_core"]
            r["n"] = n
            r["cost_pct_core"] = extra
            r["us_per_report"] = 1e4 * extra / r["reports_per_s"] if r["reports_per_s"] else None
            rows.append(r)
            print(
                f"{mode:8s} N={n:3d}: {r['reports_per_s']:6.0f} reports/s "
                f"(team heard {r['team_heard'] + 1}), "
                f"{r['pct_core']:.2f} % of a core, peer exchange {extra:.2f} % = "
                f"{r['us_per_report']:.1f} us a report, {r['wakeups_per_s']:.0f} wake-ups/s"
            )
    print(f"load at end {os.getloadavg()[0]:.2f}")
    print(json.dumps({"sizes": sizes, "window_s": args.window, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
