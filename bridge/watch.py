"""``python -m bridge.watch``: judge a team live from the GLOBAL_POSITION_INT on a GCS port.

Listens where the autopilots (or ``mock-autopilot --gcs-port``) stream to a ground
station, converts every vehicle's latest position to the mission frame (NED about the
target at the first vehicle's home altitude) and prints, once a second, the metrics of
``shared/design/guidance.md`` Section 5 for the vehicles heard in the last few seconds:
eta_D, radial error, spacing error, the smallest pair distance now and over the whole
watch. With ``--until-converged`` it exits 0 as soon as eta_D >= 0.999, radial error
<= 1 % and spacing error <= 1 deg hold for the expected ``--vehicles`` (1 on timeout).
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from dataclasses import dataclass

import numpy as np

from bridge.config import parse_floats
from bridge.errors import ConfigError
from bridge.frames import MissionFrame
from bridge.guidance import MissionConfig
from bridge.guidance.metrics import (
    ETA_D_MIN,
    RADIAL_ERROR_MAX,
    SPACING_ERROR_MAX_DEG,
    metric_series,
)
from bridge.mavlink.codec import MavlinkCodec


@dataclass
class Track:
    ne_m: np.ndarray
    heard_at_s: float


def team_metrics(
    q_ne_m: np.ndarray, target_ne_m: np.ndarray, cfg: MissionConfig
) -> dict[str, float]:
    """Metrics of one snapshot q (N, 2) (the project's single definition)."""
    series = metric_series(q_ne_m[None, :, :], target_ne_m, cfg)
    keys = ("eta_d", "radial_error", "spacing_error_deg", "min_distance_m")
    return {k: float(series[k][-1]) for k in keys}


def converged(m: dict[str, float]) -> bool:
    return (
        m["eta_d"] >= ETA_D_MIN
        and m["radial_error"] <= RADIAL_ERROR_MAX
        and m["spacing_error_deg"] <= SPACING_ERROR_MAX_DEG
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bridge.watch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--gcs-port", type=int, default=14550, help="UDP port to listen on")
    p.add_argument("--target", required=True, metavar="LAT,LON")
    p.add_argument("--radius", type=float, default=50.0, metavar="M")
    p.add_argument("--collision-radius", type=float, default=5.0, metavar="M")
    p.add_argument("--vehicles", type=int, default=0, help="expected team size (0: any)")
    p.add_argument("--until-converged", action="store_true")
    p.add_argument("--timeout", type=float, default=0.0, help="give up after S (0: never)")
    args = p.parse_args(argv)
    try:
        lat, lon = parse_floats("--target", args.target, 2)
        cfg = MissionConfig(radius_m=args.radius, collision_radius_m=args.collision_radius)
    except ConfigError as exc:
        print(f"watch: {exc}", file=sys.stderr)
        return 2
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("0.0.0.0", args.gcs_port))
    sock.settimeout(0.1)
    codecs: dict[object, MavlinkCodec] = {}
    tracks: dict[int, Track] = {}
    frame: MissionFrame | None = None
    target = np.zeros(2)
    worst_m = float("inf")
    t0 = last_print = time.monotonic()
    try:
        while True:
            now = time.monotonic()
            if args.timeout and now - t0 > args.timeout:
                print("watch: timed out", file=sys.stderr)
                return 1
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                data, addr = b"", None
            codec = codecs.setdefault(addr, MavlinkCodec(250, 190))
            for msg in codec.parse_buffer(data) if data else []:
                if msg.get_type() != "GLOBAL_POSITION_INT" or msg.lat == 0:
                    continue
                if frame is None:
                    home_alt = msg.alt / 1000.0 - msg.relative_alt / 1000.0
                    frame = MissionFrame(lat, lon, home_alt)
                    target = frame.to_ne_m(lat, lon)
                ne = frame.to_ne_m(msg.lat * 1e-7, msg.lon * 1e-7)
                tracks[msg.get_srcSystem()] = Track(ne, now)
            live = sorted(s for s, t in tracks.items() if now - t.heard_at_s < 3.0)
            if len(live) >= 2:
                q = np.stack([tracks[s].ne_m for s in live])
                m = team_metrics(q, target, cfg)
                worst_m = min(worst_m, m["min_distance_m"])
                done = converged(m) and (not args.vehicles or len(live) == args.vehicles)
                if now - last_print >= 1.0 or (done and args.until_converged):
                    last_print = now
                    print(
                        f"t={now - t0:6.1f} s  N={len(live)}  eta_D={m['eta_d']:.5f}  "
                        f"radial={100 * m['radial_error']:.3f} %  "
                        f"spacing={m['spacing_error_deg']:.3f} deg  "
                        f"min_dist={m['min_distance_m']:.1f} m (run {worst_m:.1f} m)"
                        + ("  CONVERGED" if done else ""),
                        flush=True,
                    )
                if done and args.until_converged:
                    return 0
    except KeyboardInterrupt:
        return 0
    finally:
        sock.close()


if __name__ == "__main__":
    sys.exit(main())
