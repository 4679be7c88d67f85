"""Benchmark: setpoint rate seen by the autopilot, and offboard-loss failsafes, in a flight.

    .venv/bin/python benchmarks/bench_offboard_rate.py [--vehicles 5] [--duration 600]
        [--speed 1] [--personality px4]

Set-up: one ``mock-autopilot --vehicles N`` (PX4 personality, default COM_OF_LOSS_T = 1 s,
default telemetry), N ``nf-bridge`` processes with default rates (GLOBAL_POSITION_INT at
10 Hz drives the guidance, re-send at 20 Hz when no sample came), peers by unicast. Between
each bridge and its vehicle sits a pass-through UDP relay in this process that timestamps
every SET_POSITION_TARGET_LOCAL_NED on arrival (wall clock); it forwards everything
unchanged. Measured once every vehicle is in OFFBOARD at altitude, until --duration wall
seconds after start: setpoints per second per vehicle, the p50/p99/max interval between
consecutive setpoints, intervals above 100 ms and above COM_OF_LOSS_T, and offboard-loss
failsafes (the mock's "offboard lost" reports plus any HEARTBEAT leaving OFFBOARD on the
GCS port). Ends with the team's metrics from the GCS stream. Prints one JSON record.

``--flood HZ`` (with ``--flood-after S``, ``--flood-for S``): a child process sends HZ
datagrams/s of random bytes (1 to 300 of them, a third starting with a MAVLink 2 magic) to
bridge 0's peer port for that window, counted from control; the record then gives that
bridge's setpoint intervals inside the window apart (``interval_ms_during_flood``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "bridge"))

from bridge_fleet import BIN, GcsListener, default_mission, free_base_port, free_udp_port

from bridge.guidance.metrics import metric_series
from bridge.mavlink.codec import MavlinkCodec

SETPOINT_MSGID = 84


class Relay:
    """One child process relaying N links; records setpoint arrival times per link.

    A process of its own, so that the judge's work in this one never delays a setpoint.
    """

    def __init__(self, base_port: int, n: int, out: Path) -> None:
        self.pairs = []
        self.times: list[list[float]] = [[] for _ in range(n)]
        self.bridge_ports = []
        for i in range(n):
            a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            a.bind(("127.0.0.1", base_port + i))  # the mock streams here
            b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            b.bind(("127.0.0.1", 0))  # the bridge talks to this one
            port = free_udp_port()
            self.bridge_ports.append(port)
            self.pairs.append((a, b, ("127.0.0.1", port), ("127.0.0.1", base_port + 40 + i)))
        self.codecs = [MavlinkCodec(250, 191) for _ in range(n)]
        self.out = out
        self._stop = multiprocessing.get_context("fork").Event()
        self.proc = multiprocessing.get_context("fork").Process(target=self._run, daemon=True)
        self.proc.start()
        for a, b, _, _ in self.pairs:  # the child owns them now
            a.close()
            b.close()

    def _run(self) -> None:
        lookup = {}
        for i, (a, b, bridge, vehicle) in enumerate(self.pairs):
            lookup[a] = (i, b, bridge, False)
            lookup[b] = (i, a, vehicle, True)
        socks = list(lookup)
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.2)
            now = time.monotonic()
            for s in ready:
                data, _ = s.recvfrom(65536)
                i, out, dest, from_bridge = lookup[s]
                if from_bridge:
                    for msg in self.codecs[i].parse_buffer(data):
                        if msg.get_msgId() == SETPOINT_MSGID:
                            self.times[i].append(now)
                out.sendto(data, dest)
        self.out.write_text(json.dumps(self.times))

    def close(self) -> list[list[float]]:
        self._stop.set()
        self.proc.join(5)
        return list(json.loads(self.out.read_text()))


def flood(ports: list[int], rate_hz: float, start_at: float, seconds: float) -> None:
    """Send garbage to ``ports`` at ``rate_hz`` in total from monotonic ``start_at`` on."""
    rng = np.random.default_rng(1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pool = [bytes(rng.integers(0, 256, rng.integers(1, 301), dtype=np.uint8)) for _ in range(4096)]
    pool = [(b"\xfd" + d[1:]) if k % 3 == 0 else d for k, d in enumerate(pool)]
    while time.monotonic() < start_at:
        time.sleep(0.01)
    sent = 0
    while (now := time.monotonic()) < start_at + seconds:
        due = int((now - start_at) * rate_hz)
        while sent < due:
            sock.sendto(pool[sent % len(pool)], ("127.0.0.1", ports[sent % len(ports)]))
            sent += 1
        time.sleep(0.002)
    print(json.dumps({"sent": sent, "rate_hz": sent / seconds}), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--vehicles", type=int, default=5)
    p.add_argument("--duration", type=float, default=600.0, help="wall seconds from start")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--personality", default="px4", choices=["px4", "ardupilot"])
    p.add_argument("--flood", type=float, default=0.0, help="garbage datagrams/s to the peer ports")
    p.add_argument("--flood-after", type=float, default=10.0, help="s after control (10)")
    p.add_argument("--flood-for", type=float, default=10.0, help="s of flood (10)")
    args = p.parse_args()
    n = args.vehicles
    tmp = Path(tempfile.mkdtemp(prefix="bench_offboard_"))
    base = free_base_port(n)
    relay = Relay(base, n, tmp / "setpoint_times.json")
    load_start = os.getloadavg()
    gcs = GcsListener()
    mission = default_mission(n)
    peers = [free_udp_port() for _ in range(n)]
    procs: list[subprocess.Popen[bytes]] = []
    mock_err = open(tmp / "mock.log", "wb")  # noqa: SIM115
    procs.append(
        subprocess.Popen(
            [str(BIN / "mock-autopilot"), "--vehicles", str(n), "--personality",
             args.personality, "--base-port", str(base), "--gcs-port", str(gcs.port),
             "--speed", str(args.speed), "--log-level", "WARNING"],
            stdout=mock_err, stderr=subprocess.STDOUT,
        )
    )  # fmt: skip
    peer_flags = [x for port in peers for x in ("--peer", f"127.0.0.1:{port}")]
    for i in range(n):
        procs.append(
            subprocess.Popen(
                [str(BIN / "nf-bridge"), "--connect", f"udpin:127.0.0.1:{relay.bridge_ports[i]}",
                 "--target", f"{mission.target_lat_deg},{mission.target_lon_deg}",
                 "--radius", str(mission.radius_m), "--altitude", str(mission.altitude_m),
                 "--peer-listen", f"127.0.0.1:{peers[i]}", *peer_flags,
                 "--time-scale", str(args.speed), "--vehicle", str(i)],
                stdout=subprocess.DEVNULL, stderr=open(tmp / f"bridge{i}.log", "wb"),  # noqa: SIM115
            )
        )  # fmt: skip
    t_start = time.monotonic()
    ours = "OFFBOARD" if args.personality == "px4" else "GUIDED"
    ids = list(range(1, n + 1))
    t_control: float | None = None
    flood_window: tuple[float, float] | None = None
    flooder: subprocess.Popen[str] | None = None
    mode_losses = 0
    try:
        while time.monotonic() - t_start < args.duration:
            time.sleep(0.05)
            modes = [gcs.mode(s, args.personality) for s in ids]
            if t_control is None:
                latest = gcs.latest(ids)
                if (
                    latest
                    and all(m == ours for m in modes)
                    and all(latest[s].rel_alt_m > mission.altitude_m - 1.5 for s in ids)
                ):
                    t_control = time.monotonic()
                    if args.flood > 0:
                        t0 = t_control + args.flood_after
                        flood_window = (t0, t0 + args.flood_for)
                        code = (
                            f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
                            f"from bench_offboard_rate import flood; "
                            f"flood({peers[:1]!r}, {args.flood}, {t0!r}, {args.flood_for})"
                        )
                        flooder = subprocess.Popen(
                            [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True
                        )
            elif any(m != ours for m in modes):
                mode_losses += 1
                t_control = time.monotonic()  # count each loss once; keep going
    finally:
        flood_report = None
        if flooder is not None:
            try:
                flood_report = json.loads(flooder.communicate(timeout=args.flood_for + 30)[0])
            except (subprocess.TimeoutExpired, json.JSONDecodeError):
                flooder.kill()
                flooder.wait(5)
        for proc in procs[1:]:
            proc.send_signal(signal.SIGINT)
        for proc in procs[1:]:
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
        procs[0].terminate()
        procs[0].wait(5)
        times = relay.close()
        gcs.close()
        mock_err.close()
    if t_control is None:
        raise SystemExit(f"the team never reached control; logs in {tmp}")
    t_end = t_start + args.duration
    intervals = []
    rates = []
    worst: list[tuple[float, int, float]] = []
    for i, ts in enumerate(times):
        w = np.array([t for t in ts if t_control <= t <= t_end])
        if len(w) > 1:
            intervals.append(np.diff(w))
            rates.append((len(w) - 1) / (w[-1] - w[0]))
            k = int(np.argmax(np.diff(w)))
            worst.append((round(float(w[k] - t_control), 1), i + 1, round(float(np.diff(w)[k]), 3)))
    iv = np.concatenate(intervals) * 1000.0 if intervals else np.zeros(1)
    during = None
    if flood_window is not None:
        d = np.diff([t for t in times[0] if flood_window[0] <= t <= flood_window[1]]) * 1000.0
        during = {
            "flood": flood_report,
            "window_s": args.flood_for,
            "flooded_bridge_setpoints_per_s": round(float(d.size / args.flood_for), 2),
            "p50": round(float(np.percentile(d, 50)), 2),
            "p99": round(float(np.percentile(d, 99)), 2),
            "max": round(float(d.max()), 2),
        }
    mock_text = (tmp / "mock.log").read_text(errors="replace")
    lost = mock_text.count("offboard lost")
    stalls = sum(
        (tmp / f"bridge{i}.log").read_text(errors="replace").count("event loop stalled")
        for i in range(n)
    )
    f = mission.frame
    latest = gcs.latest(ids)
    q = np.array([f.to_ne_m(latest[s].lat_deg, latest[s].lon_deg) for s in ids]) if latest else None
    metrics = {}
    if q is not None:
        ser = metric_series(q[None], np.zeros(2), mission.cfg)
        metrics = {k: round(float(v[-1]), 5) for k, v in ser.items()}
    record = {
        "setup": {
            "vehicles": n, "personality": args.personality, "speed": args.speed,
            "duration_wall_s": args.duration, "measured_s": round(t_end - t_control, 1),
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "load_avg_1min_start_end": [round(load_start[0], 2), round(os.getloadavg()[0], 2)],
        },
        "setpoint_rate_hz_per_vehicle": [round(r, 2) for r in rates],
        "interval_ms": {
            "p50": round(float(np.percentile(iv, 50)), 2),
            "p99": round(float(np.percentile(iv, 99)), 2),
            "max": round(float(iv.max()), 2),
            "count": int(iv.size),
            "over_100ms": int((iv > 100).sum()),
            "over_1000ms": int((iv > 1000).sum()),
        },
        "largest_gap_per_vehicle_s_after_t_s": [
            {"sysid": v, "gap_s": g, "at_s": t} for t, v, g in worst
        ],
        "interval_ms_during_flood": during,
        "bridge_event_loop_stalls_over_250ms": stalls,
        "offboard_lost_reported_by_mock": lost,
        "left_offboard_seen_on_gcs": mode_losses,
        "final_metrics": metrics,
        "logs": str(tmp),
    }  # fmt: skip
    print(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
