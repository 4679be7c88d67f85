"""Benchmark: what each process of a flight costs in CPU, bridges beside their autopilots.

    .venv/bin/python benchmarks/bench_bridge_cpu.py [--vehicles 8] [--sim mock|px4]
        [--speed 1] [--window 30] [--profile OUT.txt] [-- EXTRA nf-sitl fly ARGS]

Set-up: one ``nf-sitl fly`` (the harness, with its flight log and every bridge's
``--log``) at ``--speed`` (real time by default), on the mock or on real PX4 SIH
(``--px4-sitl DIR``, default ``$NF_PX4_SITL``). Once every vehicle shows its offboard mode
(OFFBOARD or GUIDED) in the harness's status line, plus ``--settle`` wall seconds, the CPU
time (user + system, psutil) of every process of the flight is read, and again
``--window`` wall seconds later: cost = CPU seconds / wall seconds, in % of one core.
Processes are told apart by their command line (``nf-bridge``, ``mock-autopilot``, a PX4
``px4`` binary, the harness itself). The flight is then stopped with SIGINT. Beside
each process's cost: ``of_which_system`` (kernel time) and ``wakeups_per_s`` (voluntary
context switches: how often it slept and was woken).

Baseline in the same window: ``empty_loop``, an asyncio process that only wakes (200
times a second: a timer and a datagram to itself, each 100 Hz), the cost of an event loop
before any work. ``bridge_over_empty_loop`` is the bridge's cost in those units, which
moves less with the state of a shared machine than % of a core does.

``--profile OUT``: py-spy (``pip install py-spy``) samples bridge 0 over the same window,
on-CPU samples only, and OUT gets the collapsed stacks; the top functions by own and by
inclusive samples are printed. The load average is printed at the start and at the end:
CPU time, unlike wall time, does not grow when other work shares the machine, but a
starved flight processes its messages in bigger batches, so a quiet machine is the
reference. Prints one JSON record last.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

BIN = Path(sys.executable).parent
OFFBOARD = re.compile(r"\[(\d+:[A-Z_.]+(?:,\d+:[A-Z_.]+)*)\]")


def kind_of(cmdline: list[str]) -> str | None:
    text = " ".join(cmdline)
    if "nf-bridge" in text or "bridge.cli" in text:
        return "bridge"
    if "mock-autopilot" in text or "mock_autopilot" in text:
        return "mock"
    if cmdline and Path(cmdline[0]).name == "px4":
        return "px4"
    return None


def flight_processes(harness: psutil.Process) -> dict[int, tuple[str, psutil.Process]]:
    found = {harness.pid: ("harness", harness)}
    for p in harness.children(recursive=True):
        try:
            kind = kind_of(p.cmdline())
        except psutil.Error:
            continue
        if kind is not None:
            found[p.pid] = (kind, p)
    return found


#: The baseline beside the flight: an asyncio loop that does nothing but wake, 100 times a
#: second on a timer and 100 times on a datagram it sent itself (what a bridge's loop
#: costs before any work). Its cost moves with the machine's state as the flight's does.
EMPTY_LOOP = """
import asyncio, socket
class P(asyncio.DatagramProtocol):
    def datagram_received(self, data, addr): pass
async def main():
    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(P, local_addr=("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = tr.get_extra_info("sockname")
    while True:
        await asyncio.sleep(0.005)
        tx.sendto(bytes(52), dest)
asyncio.run(main())
"""


def sample(p: psutil.Process) -> tuple[float, float, int] | None:
    """CPU seconds so far (user + system), of which system, and voluntary context
    switches (one per time the process slept and was woken); None once it is gone."""
    try:
        t = p.cpu_times()
        woken = p.num_ctx_switches().voluntary
    except psutil.Error:
        return None
    return float(t.user + t.system), float(t.system), int(woken)


def summarize_profile(collapsed: Path, top: int = 15) -> dict[str, list[tuple[str, float]]]:
    """Own and inclusive shares of samples per function, from py-spy's collapsed stacks."""
    own: collections.Counter[str] = collections.Counter()
    incl: collections.Counter[str] = collections.Counter()
    total = 0
    for line in collapsed.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = [re.sub(r" \(.*?:\d+\)$", "", f) for f in stack.split(";")]
        frames = [re.sub(r"\s+\(([^)]*)\)$", r" (\1)", f) for f in frames]
        own[frames[-1]] += n
        for f in set(frames):
            incl[f] += n
    if total == 0:
        return {"own": [], "inclusive": []}
    return {
        "own": [(f, round(100.0 * c / total, 1)) for f, c in own.most_common(top)],
        "inclusive": [(f, round(100.0 * c / total, 1)) for f, c in incl.most_common(top)],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=8)
    ap.add_argument("--sim", choices=("mock", "px4"), default="mock")
    ap.add_argument("--px4-sitl", default=os.environ.get("NF_PX4_SITL"))
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--settle", type=float, default=5.0, help="wall s after control")
    ap.add_argument("--window", type=float, default=30.0, help="wall s measured")
    ap.add_argument("--control-timeout", type=float, default=300.0, help="wall s")
    ap.add_argument("--profile", type=Path, help="py-spy collapsed stacks of bridge 0 here")
    ap.add_argument("extra", nargs="*", help="more nf-sitl fly arguments (after --)")
    args = ap.parse_args()
    if args.sim == "px4" and not args.px4_sitl:
        ap.error("--sim px4 needs --px4-sitl DIR (or NF_PX4_SITL)")

    tmp = Path(tempfile.mkdtemp(prefix="bench-cpu-"))
    argv = [str(BIN / "nf-sitl"), "fly", "--vehicles", str(args.vehicles), "--speed",
            str(args.speed), "--duration", "100000", "--json", "--out", str(tmp / "flight.mcap"),
            *args.extra]  # fmt: skip
    if args.sim == "px4":
        argv += ["--sim", "px4", "--px4-sitl", args.px4_sitl]
    load_start = os.getloadavg()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    in_control = threading.Event()
    tail: collections.deque[str] = collections.deque(maxlen=5)

    def watch_status() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            tail.append(line.rstrip())
            m = OFFBOARD.search(line)
            if m:
                modes = [kv.split(":")[1] for kv in m.group(1).split(",")]
                if len(modes) == args.vehicles and all(x in ("OFFBOARD", "GUIDED") for x in modes):
                    in_control.set()

    threading.Thread(target=watch_status, daemon=True).start()
    record: dict[str, object] = {}
    empty: subprocess.Popen[bytes] | None = None
    try:
        if not in_control.wait(args.control_timeout):
            print("no control within --control-timeout; last lines:", *tail, sep="\n  ")
            return 1
        time.sleep(args.settle)
        harness = psutil.Process(proc.pid)
        procs = flight_processes(harness)
        spy = None
        bridges = sorted(
            (p for k, p in procs.values() if k == "bridge"), key=lambda p: p.create_time()
        )
        if args.profile is not None and bridges:
            spy = subprocess.Popen(
                [str(BIN / "py-spy"), "record", "--pid", str(bridges[0].pid), "--format", "raw",
                 "--output", str(args.profile), "--duration", str(int(args.window)),
                 "--rate", "200", "--nonblocking"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
        empty = subprocess.Popen([sys.executable, "-c", EMPTY_LOOP])
        procs[empty.pid] = ("empty_loop", psutil.Process(empty.pid))
        time.sleep(1.0)  # its start-up is not part of the window
        before = {pid: sample(p) for pid, (_, p) in procs.items()}
        t0 = time.monotonic()
        time.sleep(args.window)
        after = {pid: sample(p) for pid, (_, p) in procs.items()}
        wall = time.monotonic() - t0
        per_kind: dict[str, list[float]] = collections.defaultdict(list)
        wakes: dict[str, list[float]] = collections.defaultdict(list)
        system: dict[str, list[float]] = collections.defaultdict(list)
        for pid, (kind, _) in procs.items():
            b, a = before[pid], after[pid]
            if b is not None and a is not None:
                per_kind[kind].append(100.0 * (a[0] - b[0]) / wall)
                system[kind].append(100.0 * (a[1] - b[1]) / wall)
                wakes[kind].append((a[2] - b[2]) / wall)
        record = {
            "setup": {"vehicles": args.vehicles, "sim": args.sim, "speed": args.speed,
                      "window_s": round(wall, 2), "extra": args.extra},
            "load_start": [round(x, 2) for x in load_start],
        }  # fmt: skip
        for kind, pcts in sorted(per_kind.items()):
            record[kind] = {"n": len(pcts), "mean_pct_core": round(sum(pcts) / len(pcts), 2),
                            "each": [round(x, 2) for x in pcts],
                            "of_which_system": round(sum(system[kind]) / len(pcts), 2),
                            "wakeups_per_s": round(sum(wakes[kind]) / len(pcts), 1)}  # fmt: skip
        mean = {kind: sum(p) / len(p) for kind, p in per_kind.items()}
        if "bridge" in mean and "empty_loop" in mean:
            record["bridge_over_empty_loop"] = round(mean["bridge"] / mean["empty_loop"], 2)
        if "bridge" in mean and "px4" in mean:
            record["bridge_over_px4"] = round(mean["bridge"] / mean["px4"], 3)
        if spy is not None:
            spy.wait(args.window + 30)
            if args.profile is not None and args.profile.exists():
                record["profile_bridge0"] = summarize_profile(args.profile)
    finally:
        if empty is not None:
            empty.kill()
            empty.wait(10)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    record["load_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
