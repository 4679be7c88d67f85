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

from bridge.config import parse_floats
from bridge.errors import ConfigError
from bridge.frames import MissionFrame
from bridge.guidance import MissionConfig
from bridge.mavlink.codec import MavlinkCodec
from bridge.teamview import TRACKED_MSGIDS, FlightTracker, Status

#: Vehicles not heard for this long (wall seconds) leave the judged team.
STALE_S = 3.0


def status_line(st: Status, elapsed_s: float, worst_m: float) -> str:
    assert st.eta_d is not None and st.radial_error is not None
    assert st.spacing_error_deg is not None and st.min_distance_m is not None
    return (
        f"t={elapsed_s:6.1f} s  N={st.seen}  eta_D={st.eta_d:.5f}  "
        f"radial={100 * st.radial_error:.3f} %  spacing={st.spacing_error_deg:.3f} deg  "
        f"min_dist={st.min_distance_m:.1f} m (run {worst_m:.1f} m)"
        + ("  CONVERGED" if st.ok else "")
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
    team: FlightTracker | None = None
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
            for msg in codec.parse_buffer(data, wanted=TRACKED_MSGIDS) if data else []:
                if team is None and msg.get_type() == "GLOBAL_POSITION_INT" and msg.lat:
                    # Mission frame: the target at the first vehicle's home altitude.
                    frame = MissionFrame(lat, lon, msg.alt / 1000.0 - msg.relative_alt / 1000.0)
                    team = FlightTracker(
                        n=args.vehicles, frame=frame, target_ne_m=frame.to_ne_m(lat, lon),
                        cfg=cfg, altitude_m=0.0, settle_s=0.0, require_airborne=False,
                        stale_after_s=STALE_S,
                    )  # fmt: skip
                if team is not None:
                    team.on_message(msg, now - t0)  # wall time since the watch started
            if team is None:
                continue
            team.advance(now - t0)
            st = team.evaluate()
            if st.eta_d is None:
                continue
            done = team.done(st)
            if now - last_print >= 1.0 or (done and args.until_converged):
                last_print = now
                print(status_line(st, now - t0, team.min_distance_seen_m), flush=True)
            if done and args.until_converged:
                return 0
    except KeyboardInterrupt:
        return 0
    finally:
        sock.close()


if __name__ == "__main__":
    sys.exit(main())
