"""Scale benchmark of ``mock-autopilot``: N vehicles at R Hz telemetry, for D seconds.

Starts ``mock-autopilot --vehicles N --telemetry-hz R`` on a free port range, listens on
every vehicle's offboard port (base + i) and records, per vehicle, the wall-clock arrival
time and ``time_boot_ms`` of every LOCAL_POSITION_NED. Frames are located by their
MAVLink 2 header only (no full decode) so the listener costs little CPU next to the mock.

Prints, with the setup (cores, load average, mock CPU time):

* sim/wall: simulated time advanced (time_boot_ms) over wall time, per vehicle (min).
  The mock's clock is wall-derived, so this is 1 unless the process stalls outright;
* delivered: LOCAL_POSITION_NED received / (R x simulated seconds), per vehicle (min);
  this is what drops when the event loop cannot keep up;
* interval p50/p99/max between consecutive LOCAL_POSITION_NED of a vehicle (wall ms,
  from the kernel's receive timestamps), pooled over vehicles, and the worst
  per-vehicle p99 (the target);
* the same intervals as the mock sent them (steps of time_boot_ms / speed), which leave
  out delays between the mock's sendto and the receiving socket.

Usage::

    .venv/bin/python benchmarks/bench_mock_scale.py --vehicles 32 --duration 60
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import os
import random
import selectors
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

LOCAL_POSITION_NED = 32
WARMUP_S = 2.0
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
ANC_SIZE = socket.CMSG_SPACE(16)


def free_base(n: int) -> int:
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 59000)
        ports = [base + i for i in range(n)] + [base + 40 + i for i in range(n)]
        socks = []
        try:
            for p in ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("0.0.0.0", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


def frames(data: bytes) -> list[tuple[int, int, bytes]]:
    """(sysid, msgid, payload) of every MAVLink 2 frame in a datagram (header walk only)."""
    out = []
    i = 0
    while i + 12 <= len(data):
        if data[i] != 0xFD:
            break
        plen, incompat = data[i + 1], data[i + 2]
        sysid = data[i + 5]
        msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        end = i + 10 + plen + 2 + (13 if incompat & 1 else 0)
        out.append((sysid, msgid, data[i + 10 : i + 10 + plen]))
        i = end
    return out


def kernel_time_s(ancdata: list[tuple[int, int, bytes]]) -> float:
    """Kernel receive time (SO_TIMESTAMPNS, realtime clock) of a datagram, in seconds.

    Using the kernel's stamp keeps the listener's own scheduling delays out of the
    measured intervals; falls back to the time of reading.
    """
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack("qq", data[:16])
            return sec + nsec * 1e-9
    return time.time()


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    if not xs:
        return float("nan")
    k = min(len(xs) - 1, max(0, round(q / 100.0 * (len(xs) - 1))))
    return xs[k]


def baseline_lateness_ms(duration_s: float) -> list[float]:
    """Wake-up lateness (ms) of an empty asyncio loop sleeping to 50 Hz deadlines."""

    async def run() -> list[float]:
        late = []
        nxt = time.monotonic()
        end = nxt + duration_s
        while time.monotonic() < end:
            nxt += 0.02
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            late.append((time.monotonic() - nxt) * 1e3)
        return late

    return asyncio.run(run())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=32)
    ap.add_argument("--duration", type=float, default=60.0, help="measured wall seconds")
    ap.add_argument("--telemetry-hz", type=float, default=50.0)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--personality", default="px4")
    ap.add_argument("--gcs-port", type=int, default=0, help="passed to the mock (0 = off)")
    ap.add_argument(
        "--baseline-s",
        type=float,
        default=10.0,
        help="first measure how late an empty asyncio loop wakes for 50 Hz deadlines on "
        "this machine, for this long (0 = skip)",
    )
    args = ap.parse_args()

    base_late = baseline_lateness_ms(args.baseline_s) if args.baseline_s > 0 else []
    n = args.vehicles
    base = free_base(n)
    socks = []
    sel = selectors.DefaultSelector()
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        s.bind(("127.0.0.1", base + i))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, i)
        socks.append(s)
    load_before = os.getloadavg()
    cmd = [
        sys.executable, "-m", "mock_autopilot.cli", "--vehicles", str(n),
        "--base-port", str(base), "--gcs-port", str(args.gcs_port),
        "--telemetry-hz", str(args.telemetry_hz), "--speed", str(args.speed),
        "--personality", args.personality,
    ]  # fmt: skip
    proc = subprocess.Popen(cmd)
    arrivals: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    try:
        t_start = time.monotonic()
        t_measure = t_start + WARMUP_S
        t_end = t_measure + args.duration
        cpu0 = None
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if cpu0 is None and now >= t_measure:
                cpu0 = cpu_seconds(proc.pid)
            for key, _ in sel.select(timeout=0.05):
                sock: socket.socket = key.fileobj  # type: ignore[assignment]
                while True:
                    try:
                        data, anc, _flags, _addr = sock.recvmsg(65535, ANC_SIZE)
                    except BlockingIOError:
                        break
                    if time.monotonic() < t_measure:
                        continue
                    t = kernel_time_s(anc)
                    for _sysid, msgid, payload in frames(data):
                        if msgid == LOCAL_POSITION_NED:
                            # MAVLink 2 trims trailing zero bytes: pad before unpacking.
                            boot_ms = struct.unpack_from("<I", payload.ljust(4, b"\0"))[0]
                            arrivals[key.data].append((t, boot_ms))
        cpu1 = cpu_seconds(proc.pid)
        load_after = os.getloadavg()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
        for s in socks:
            s.close()

    ratios, delivered, intervals, p99s, sent_iv = [], [], [], [], []
    for arr in arrivals:
        if len(arr) < 2:
            ratios.append(0.0)
            delivered.append(0.0)
            continue
        wall = arr[-1][0] - arr[0][0]
        sim = (arr[-1][1] - arr[0][1]) * 1e-3
        ratios.append(sim / wall)
        delivered.append((len(arr) - 1) / (args.telemetry_hz * sim))
        iv = [(b[0] - a[0]) * 1e3 for a, b in itertools.pairwise(arr)]
        intervals += iv
        p99s.append(percentile(iv, 99))
        # Send-side view: time_boot_ms is the mock's clock at the tick that built the
        # message, i.e. (wall - wall0) * speed, so its steps are the mock's send intervals.
        sent_iv += [(b[1] - a[1]) / args.speed for a, b in itertools.pairwise(arr)]
    cpu = (cpu1 - (cpu0 or 0.0)) / args.duration
    print(f"setup: {n} vehicles ({args.personality}), LOCAL_POSITION_NED+GLOBAL_POSITION_INT at "
          f"{args.telemetry_hz:g} Hz, speed {args.speed:g}, {args.duration:g} s measured after "
          f"{WARMUP_S:g} s warm-up, gcs-port {args.gcs_port}")  # fmt: skip
    print(f"machine: {os.cpu_count()} cores, load average before {load_before[0]:.2f}, "
          f"after {load_after[0]:.2f} (1-min)")  # fmt: skip
    if base_late:
        print(f"baseline: an empty asyncio loop waking at 50 Hz is late by p50 "
              f"{percentile(base_late, 50):.2f} ms, p99 {percentile(base_late, 99):.2f} ms, "
              f"max {max(base_late):.2f} ms ({args.baseline_s:g} s, just before)")  # fmt: skip
    print(f"mock CPU: {cpu * 100:.0f}% of one core")
    print(f"sim/wall: min {min(ratios):.4f}, mean {sum(ratios) / n:.4f}")
    print(f"delivered LOCAL_POSITION_NED: min {min(delivered):.4f}, mean {sum(delivered) / n:.4f}")
    print(f"interval ms (pooled): p50 {percentile(intervals, 50):.2f}, "
          f"p99 {percentile(intervals, 99):.2f}, max {max(intervals):.2f}; "
          f"worst per-vehicle p99 {max(p99s):.2f}")  # fmt: skip
    print(f"interval ms at the sender (time_boot_ms steps): p50 {percentile(sent_iv, 50):.2f}, "
          f"p99 {percentile(sent_iv, 99):.2f}, max {max(sent_iv):.2f}")  # fmt: skip
    ok = min(ratios) >= 0.99 and max(p99s) <= 25.0
    print(f"target (sim/wall >= 0.99, p99 <= 25 ms): {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
