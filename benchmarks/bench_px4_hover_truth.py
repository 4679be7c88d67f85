"""Measurement: where a hovering PX4 SIH vehicle is, against where it says it is.

    .venv/bin/python benchmarks/bench_px4_hover_truth.py [--hold-s 150] [--speed 1]
        [--px4-sitl DIR] [--param NAME=VALUE ...] [--out FILE]

Set-up: one real PX4 v1.16 SIH instance (the build named by ``--px4-sitl`` or
NF_PX4_SITL), planned and started as ``nf-sitl calibrate`` starts it (its own working
directory, free ports, stopped by PID), at ``--speed``. It takes off in OFFBOARD as the
calibration flight does and settles for 20 s, then holds still twice, ``--hold-s``
vehicle seconds each:

1. **velocity hold**: velocity setpoints of zero (what the bridge sends a vehicle that
   has arrived), 20 Hz;
2. **position hold**: a position setpoint at the position it reported when the hold began
   (PX4's own position controller holds it), 20 Hz.

Throughout, it records PX4's estimate (GLOBAL_POSITION_INT, LOCAL_POSITION_NED, 25 Hz)
and SIH's ground truth (HIL_STATE_QUATERNION, 25 Hz, which PX4 fills from its
``vehicle_*_groundtruth`` topics). v1.16 leaves that message's ``time_usec`` at 0, so each
truth sample is stamped with the newest ``time_boot_ms`` seen before it on the same link
(both streams are sent by one process at one rate: at most one period apart).

Prints the setup (load average before and after, speed, parameters) and, per hold: the
estimate's error against the truth (standard deviation per axis), how far the truth and
the estimate move (standard deviation per axis), the truth's mean speed, the reported
mean speed, and the range of the reported mean speed over 20 s windows (what
``held_speed_m_s`` judges). ``--out`` keeps every sample as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bridge.frames import MissionFrame
from sitl import calibrate as cal

MSG_HIL_STATE_QUATERNION = 115
MSG_GLOBAL_POSITION_INT = 33
TYPE_MASK_POSITION = 3576  # position only: velocity, acceleration and yaw ignored
RATE_HZ = 25.0


class Recorder:
    """Keeps every estimate and truth sample, truth stamped by the newest boot time."""

    def __init__(self) -> None:
        self.est: list[tuple[float, int, int]] = []  # (t_s, lat_e7, lon_e7)
        self.vel: list[tuple[float, float, float]] = []  # (t_s, vn, ve) from LOCAL_POSITION_NED
        self.truth: list[tuple[float, int, int, float, float]] = []  # (t_s, lat, lon, vn, ve)
        self.t_s = 0.0

    def take(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "GLOBAL_POSITION_INT":
            self.t_s = msg.time_boot_ms / 1000.0
            self.est.append((self.t_s, msg.lat, msg.lon))
        elif kind == "LOCAL_POSITION_NED":
            self.t_s = msg.time_boot_ms / 1000.0
            self.vel.append((self.t_s, msg.vx, msg.vy))
        elif kind == "HIL_STATE_QUATERNION":
            self.truth.append((self.t_s, msg.lat, msg.lon, msg.vx / 100.0, msg.vy / 100.0))


def pump_into(flight: cal.Flight, rec: Recorder) -> None:
    """Let ``flight.pump`` also hand every message to ``rec``."""
    conn = flight.conn
    recv = conn.recv_match

    def recv_match(*args: Any, **kwargs: Any) -> Any:
        msg = recv(*args, **kwargs)
        if msg is not None:
            rec.take(msg)
        return msg

    conn.recv_match = recv_match


def hold_position(flight: cal.Flight, north_m: float, east_m: float, seconds: float,
                  speed: float) -> None:  # fmt: skip
    assert flight.t_s is not None
    end = flight.t_s + seconds
    next_send = 0.0
    while flight.t_s < end:
        now = time.monotonic()
        if now >= next_send:
            flight.conn.mav.set_position_target_local_ned_send(
                round(flight.t_s * 1000) & 0xFFFFFFFF, flight.target_system, 1, 1,
                TYPE_MASK_POSITION, north_m, east_m, -cal.ALTITUDE_M,
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            )  # fmt: skip
            next_send = now + 1.0 / (cal.SETPOINT_HZ * speed)
        flight.pump(0.01)


def stats(rec: Recorder, start_s: float, end_s: float) -> dict[str, Any]:
    """The figures of one hold, from the samples stamped in [start_s + 10, end_s]."""
    est = np.array(rec.est, dtype=np.float64)
    tru = np.array(rec.truth, dtype=np.float64)
    vel = np.array(rec.vel, dtype=np.float64)
    frame = MissionFrame(tru[0, 1] * 1e-7, tru[0, 2] * 1e-7, 0.0)

    def ne(rows: np.ndarray) -> np.ndarray:
        return np.array([frame.to_ne_m(a * 1e-7, b * 1e-7) for a, b in rows[:, 1:3]])

    lo = start_s + 10.0  # the first seconds of a hold are the change of setpoint
    e_m, t_m, v_m = ((a[:, 0] >= lo) & (a[:, 0] <= end_s) for a in (est, tru, vel))
    e_ne, t_ne = ne(est[e_m]), ne(tru[t_m])
    # The truth at each estimate's time: the newest truth stamped at or before it.
    idx = np.clip(np.searchsorted(tru[t_m, 0], est[e_m, 0], side="right") - 1, 0, None)
    err = e_ne - t_ne[idx]
    rep_speed = np.hypot(vel[v_m, 1], vel[v_m, 2])
    t_v = vel[v_m, 0]
    windows = [rep_speed[(t_v >= a) & (t_v < a + 20.0)].mean()
               for a in np.arange(t_v[0], t_v[-1] - 20.0, 20.0)]  # fmt: skip
    return {
        "samples": int(e_m.sum()),
        "estimate_error_std_ne_m": np.round(err.std(axis=0), 3).tolist(),
        "truth_std_ne_m": np.round(t_ne.std(axis=0), 3).tolist(),
        "reported_std_ne_m": np.round(e_ne.std(axis=0), 3).tolist(),
        "truth_mean_speed_m_s": round(float(np.hypot(tru[t_m, 3], tru[t_m, 4]).mean()), 3),
        "reported_mean_speed_m_s": round(float(rep_speed.mean()), 3),
        "reported_20s_mean_speed_m_s": [round(float(w), 3) for w in (min(windows), max(windows))],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hold-s", type=float, default=150.0, help="each hold, vehicle s (150)")
    ap.add_argument("--speed", type=float, default=1.0, help="PX4_SIM_SPEED_FACTOR (1)")
    ap.add_argument("--px4-sitl", default=None, help="PX4 SIH build (default: NF_PX4_SITL)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a PX4 parameter set at start-up (repeatable)")  # fmt: skip
    ap.add_argument("--out", type=Path, default=None, help="every sample, as JSON")
    args = ap.parse_args()
    params = {}
    for text in args.param:
        name, sep, value = text.partition("=")
        if not sep or not name:
            ap.error(f"--param {text!r}: use NAME=VALUE, e.g. EKF2_GPS_DELAY=0")
        params[name] = value
    for name, value in params.items():
        os.environ[f"PX4_PARAM_{name}"] = value  # rcS sets PX4_PARAM_* (sitl.firmware)
    setup = {
        "speed": args.speed,
        "hold_s": args.hold_s,
        "params": params,
        "load_before": os.getloadavg(),
        "cpus": os.cpu_count(),
    }
    rec = Recorder()
    marks: dict[str, tuple[float, float]] = {}
    inst = cal.free_instance("px4")
    with cal.start_firmware("px4", inst, "px4-sih", args.px4_sitl, None, args.speed) as fw:
        flight = cal.Flight(fw.url, "px4", lambda msg: None)
        pump_into(flight, rec)
        try:
            flight.wait("a HEARTBEAT", lambda: flight.heartbeat is not None, 60.0,
                        lambda: flight.pump(0.1))  # fmt: skip
            flight.interval(MSG_HIL_STATE_QUATERNION, RATE_HZ)
            flight.interval(MSG_GLOBAL_POSITION_INT, RATE_HZ)
            trace = cal.Trace(sim="px4", dynamics="px4")
            # Take-off, 20 s settle, then the velocity hold (zero velocity setpoints).
            cal.fly_schedule(flight, trace, args.speed,
                             (("velocity hold", args.hold_s, (0.0, 0.0)),))  # fmt: skip
            seg = trace.segments[0]
            marks["velocity hold"] = (seg["t0_s"], seg["t0_s"] + args.hold_s)
            assert flight.t_s is not None
            t0 = flight.t_s
            here = flight.conn.messages["LOCAL_POSITION_NED"]  # pymavlink keeps the newest
            n0, e0 = float(here.x), float(here.y)
            hold_position(flight, n0, e0, args.hold_s, args.speed)
            marks["position hold"] = (t0, t0 + args.hold_s)
        finally:
            flight.conn.close()
    setup["load_after"] = os.getloadavg()
    result = {"setup": setup, **{k: stats(rec, *v) for k, v in marks.items()}}
    print(json.dumps(result, indent=1))
    if args.out is not None:
        args.out.write_text(json.dumps({"result": result, "est": rec.est, "vel": rec.vel,
                                        "truth": rec.truth, "marks": marks}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
