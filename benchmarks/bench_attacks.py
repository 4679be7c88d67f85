"""Benchmark: three attacks on a converged 5-vehicle mock team, with and without signing.

    .venv/bin/python benchmarks/bench_attacks.py [--attacks none,phantom,replay,heartbeat]
        [--signing both|on|off] [--attack-s 20] [--json]

Set-up: one ``mock-autopilot --vehicles 5`` (PX4 personality, --speed 10) and five
``nf-bridge`` processes peering by unicast (tests/bridge/bridge_fleet.py), with
``--signing-key`` (mode 600 key file) for every bridge and the mock when signing is on.
Bridge 0 also sends its reports to a recorder socket from the start. Once the team has
converged (spacing error <= 1 deg), the attacker runs for --attack-s wall seconds (10x:
ten times as long simulated), from sockets of this process on 127.0.0.1:

phantom
    an unsigned GLOBAL_POSITION_INT of system id 99 at 20 Hz to every bridge's peer
    port, on the circle 15 deg ahead of vehicle 2 (7.8 m from it) at the team's altitude.
replay
    vehicle 1's own recorded reports (signed when signing is on: real frames), the ones
    from before convergence, replayed to every bridge's peer port at 20 Hz, looped.
heartbeat
    a forged HEARTBEAT of vehicle 3's autopilot (its system id, component 1) showing
    POSCTL, armed, at 5 Hz to its bridge's udpin autopilot port, from another socket.

At the end of the attack window: the team's spacing error and radial error (the five
real vehicles, from the mock's GCS stream), how far vehicle 2 moved during the attack,
how many bridges stopped commanding, and the rejections the bridges counted (their
end-of-flight lines). Prints a table (or one JSON record per run).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "bridge"))

from bridge_fleet import DatagramRecorder, Fleet, wait_for

from bridge.mavlink.autopilots import AUTOPILOTS
from bridge.mavlink.codec import MavlinkCodec

N = 5
PHANTOM_SYSID = 99
NEIGHBOUR = 2  # the vehicle the phantom sits next to (sysid)
FORGED = 3  # the vehicle whose autopilot HEARTBEAT is forged (sysid)


def _angle_deg(ne: np.ndarray) -> float:
    return math.degrees(math.atan2(ne[1], ne[0]))


def _attack(fleet: Fleet, kind: str, recorded: list[bytes], duration_s: float) -> int:
    """Run one attack for ``duration_s`` wall seconds (blocking); datagrams sent."""
    if kind == "none":
        time.sleep(duration_s)
        return 0
    sent = 0
    m = fleet.mission
    assert m is not None
    peers = [("127.0.0.1", p) for p in fleet.peer_ports[:N]]
    end = time.monotonic() + duration_s
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        if kind == "phantom":
            codec = MavlinkCodec(PHANTOM_SYSID, 191)
            q = fleet.positions_ne_m([NEIGHBOUR])
            assert q is not None
            a = math.radians(_angle_deg(q[0]) + 15.0)
            ne = np.array([math.cos(a), math.sin(a)]) * m.radius_m
            lat, lon, alt = m.frame.to_geodetic(float(ne[0]), float(ne[1]), -m.altitude_m)
            k = 0
            while time.monotonic() < end:
                gpi = codec.mav.global_position_int_encode(
                    k * 50, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                    int(m.altitude_m * 1000), 0, 0, 0, 0,
                )  # fmt: skip
                data = codec.encode(gpi)
                for p in peers:
                    s.sendto(data, p)
                    sent += 1
                k += 1
                time.sleep(0.05)
        elif kind == "replay":
            k = 0
            while time.monotonic() < end:
                for p in peers:
                    s.sendto(recorded[k % len(recorded)], p)
                    sent += 1
                k += 1
                time.sleep(0.05)
        elif kind == "heartbeat":
            codec = MavlinkCodec(FORGED, 1)
            ap = AUTOPILOTS["px4"]
            armed = 0x80 | 0x01  # SAFETY_ARMED | CUSTOM_MODE_ENABLED
            hb = codec.mav.heartbeat_encode(2, 12, armed, ap.custom_mode("POSCTL"), 4)
            while time.monotonic() < end:
                s.sendto(codec.encode(hb), ("127.0.0.1", fleet.base_port + FORGED - 1))
                sent += 1
                time.sleep(0.2)
        else:
            raise ValueError(kind)
    return sent


REJECTED = re.compile(
    r"autopilot link \((?P<how>[^)]*)\) rejected (?P<a_u>\d+) unsigned, (?P<a_b>\d+) bad "
    r"signature, (?P<a_r>\d+) replayed; peer network rejected (?P<p_u>\d+) unsigned, "
    r"(?P<p_b>\d+) bad signature, (?P<p_r>\d+) replayed"
)
FOREIGN = re.compile(r"ignored (\d+) datagrams from addresses other than the autopilot")


def run_one(kind: str, signing: bool, attack_s: float, tmp: Path) -> dict[str, Any]:
    fleet = Fleet(N, "px4", speed=10.0, tmp=tmp)
    recorder = DatagramRecorder()
    key = tmp / "team.key"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    result: dict[str, Any] = {"attack": kind, "signing": signing}
    try:
        if signing:
            fleet.mock_args = [*fleet.mock_args, "--signing-key", "ab" * 32]
        fleet.start_mock()
        ids = list(range(1, N + 1))
        for i in range(N):
            extra = ["--signing-key", str(key)] if signing else []
            if i == 0:
                extra += ["--peer", f"127.0.0.1:{recorder.port}"]
            fleet.start_bridge(i, *extra)
        t0 = time.monotonic()
        wait_for(lambda: fleet.converged(ids), 120, "convergence", poll_s=0.2)
        result["converged_wall_s"] = round(time.monotonic() - t0, 1)
        recorded = list(recorder.datagrams)
        before = fleet.positions_ne_m([NEIGHBOUR])
        assert before is not None
        result["sent"] = _attack(fleet, kind, recorded, attack_s)
        after = fleet.positions_ne_m([NEIGHBOUR])
        final = fleet.judge(ids)
        assert final is not None and after is not None
        result.update(
            spacing_error_deg=round(final["spacing_error_deg"], 3),
            radial_error_pct=round(100 * final["radial_error"], 2),
            neighbour_moved_m=round(float(np.hypot(*(after[0] - before[0]))), 2),
        )
        for i in range(N):
            fleet.stop(f"bridge{i}", signal.SIGINT)
        logs = [fleet.log(f"bridge{i}") for i in range(N)]
        result["stopped_commanding"] = sum("someone else has the vehicle" in x for x in logs)
        result["phantom_joined"] = sum(f"peer {PHANTOM_SYSID} joined" in x for x in logs)
        totals = dict.fromkeys(("a_u", "a_b", "a_r", "p_u", "p_b", "p_r"), 0)
        for x in logs:
            m = REJECTED.search(x)
            if m:
                for k in totals:
                    totals[k] += int(m.group(k))
        result["rejected_peer"] = {"unsigned": totals["p_u"], "bad_signature": totals["p_b"],
                                   "replay": totals["p_r"]}  # fmt: skip
        result["rejected_autopilot"] = totals["a_u"] + totals["a_b"] + totals["a_r"]
        result["foreign_ignored"] = sum(int(m.group(1)) for x in logs if (m := FOREIGN.search(x)))
    finally:
        recorder.close()
        fleet.close()
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--attacks", default="none,phantom,replay,heartbeat")
    p.add_argument("--signing", choices=("both", "on", "off"), default="both")
    p.add_argument("--attack-s", type=float, default=20.0, help="attack window, wall s")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    modes = {"both": (False, True), "on": (True,), "off": (False,)}[args.signing]
    rows = []
    for kind in args.attacks.split(","):
        for signing in modes:
            with tempfile.TemporaryDirectory(prefix="nf-attack-") as d:
                r = run_one(kind, signing, args.attack_s, Path(d))
            rows.append(r)
            if args.json:
                print(json.dumps(r), flush=True)
            else:
                print(
                    f"{r['attack']:9s} signing {'on ' if signing else 'off'}  "
                    f"spacing {r['spacing_error_deg']:7.3f} deg  "
                    f"radial {r['radial_error_pct']:5.2f} %  sent {r['sent']:5d}  "
                    f"v{NEIGHBOUR} moved {r['neighbour_moved_m']:6.2f} m  "
                    f"stopped {r['stopped_commanding']}  phantom joined {r['phantom_joined']}  "
                    f"rejected peer {r['rejected_peer']} autopilot {r['rejected_autopilot']}  "
                    f"foreign ignored {r['foreign_ignored']}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
