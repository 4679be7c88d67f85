"""Command latency: how long a setpoint took to become the autopilot's target.

The bridge logs every SET_POSITION_TARGET_LOCAL_NED it sends (``/vehicle/<sysid>/setpoint``,
simulation time) and every datagram it receives (``/vehicle/<sysid>/mavlink``, raw). The
autopilot reports the target it is tracking in POSITION_TARGET_LOCAL_NED, stamped with its
own ``time_boot_ms`` (the log's time line). A reported target equal, in float32, to a sent
velocity identifies that setpoint; the latency is the report's time minus the time of the
latest send of those values before it. The guidance changes its command at every step, so
a match is unambiguous; a value re-sent unchanged matches its latest send, which makes
the figure a lower bound. Only the guidance phase counts (sends and reports between a
vehicle's first and last guidance step); reports that match nothing are ignored. The
mock reports exactly what it was sent. A real PX4 reports its position controller's
setpoint (uORB vehicle_local_position_setpoint), which need not equal the command bit for
bit; then few or no reports match and the figure is missing rather than wrong.

Why it matters: on a machine too slow for ``--speed``, setpoints queued for seconds of
simulated time and the vehicles flew on stale commands (docs/sitl.md); a flight whose
commands arrive late does not test the guidance. Pure: it reads a :class:`FlightLog`.
"""

from __future__ import annotations

import bisect
import re
import struct
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from bridge.flightlog.reader import FlightLog
from bridge.flightlog.replay import recorded_frames
from bridge.mavlink.codec import MavlinkCodec

__all__ = ["KEPT_UP_P99_S", "LatencyStats", "command_latency", "latency_summary"]

#: A flight "kept up" when the p99 command latency is at most this (simulated s): at the
#: default 5 m/s, 0.5 s of stale command is 2.5 m, a quarter of the 10 m band between the
#: collision radius (5 m) and the sensing radius (15 m) in which the law avoids others.
KEPT_UP_P99_S = 0.5

MSGID_POSITION_TARGET_LOCAL_NED = 85
_WANTED = frozenset({MSGID_POSITION_TARGET_LOCAL_NED})
_VEHICLE_TOPIC = re.compile(r"^/vehicle/(\d+)/(setpoint|guidance)$")


@dataclass(frozen=True)
class LatencyStats:
    """Latency in simulated seconds over ``matched`` reports of one vehicle (or all)."""

    matched: int
    p50_s: float
    p99_s: float
    max_s: float

    def as_dict(self) -> dict[str, float | int]:
        return {"matched": self.matched, "p50_s": self.p50_s, "p99_s": self.p99_s,
                "max_s": self.max_s}  # fmt: skip


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def _key(vn: float, ve: float, vd: float) -> tuple[float, float, float]:
    return (_f32(vn), _f32(ve), _f32(vd))


def _stats(values: list[float]) -> LatencyStats | None:
    if not values:
        return None
    a = np.asarray(values)
    return LatencyStats(
        matched=len(values),
        p50_s=float(np.percentile(a, 50)),
        p99_s=float(np.percentile(a, 99)),
        max_s=float(a.max()),
    )


def command_latency(log: FlightLog) -> tuple[dict[int, LatencyStats], LatencyStats | None]:
    """Per vehicle and over all vehicles; empty / None when nothing could be matched."""
    window: dict[int, tuple[float, float]] = {}  # first and last guidance step
    setpoints: dict[int, list[tuple[float, tuple[float, float, float]]]] = defaultdict(list)
    for m in log.messages:
        match = _VEHICLE_TOPIC.match(m.topic)
        if match is None:
            continue
        sysid, d = int(match.group(1)), m.data
        t = float(d["t_s"])
        if match.group(2) == "guidance":
            lo, hi = window.get(sysid, (t, t))
            window[sysid] = (min(lo, t), max(hi, t))
        else:
            setpoints[sysid].append((t, _key(d["vn_m_s"], d["ve_m_s"], d["vd_m_s"])))
    # Send times of each commanded value within the guidance phase, sorted once.
    sent: dict[int, dict[tuple[float, float, float], list[float]]] = {}
    for sysid, (lo, hi) in window.items():
        by_key: dict[tuple[float, float, float], list[float]] = defaultdict(list)
        for t, key in sorted(setpoints[sysid]):
            if lo <= t <= hi:
                by_key[key].append(t)
        sent[sysid] = by_key
    codecs: dict[int, MavlinkCodec] = {}
    lat: dict[int, list[float]] = defaultdict(list)
    for frame in recorded_frames(log, "in"):
        if frame.sysid not in sent:
            continue
        lo, hi = window[frame.sysid]
        codec = codecs.setdefault(frame.sysid, MavlinkCodec(255, 0))
        for msg in codec.parse_buffer(frame.raw, wanted=_WANTED):
            if msg.get_msgId() != MSGID_POSITION_TARGET_LOCAL_NED:
                continue
            t_report = msg.time_boot_ms / 1000.0
            if msg.get_srcSystem() != frame.sysid or not lo <= t_report <= hi:
                continue
            times = sent[frame.sysid].get((float(msg.vx), float(msg.vy), float(msg.vz)), [])
            i = bisect.bisect_right(times, t_report)
            if i > 0:
                lat[frame.sysid].append(t_report - times[i - 1])
    per = {sysid: st for sysid in sorted(lat) if (st := _stats(lat[sysid])) is not None}
    return per, _stats([x for sysid in sorted(lat) for x in lat[sysid]])


def latency_summary(log: FlightLog) -> dict[str, object]:
    """``command_latency`` (over all vehicles, or None) and ``kept_up`` (None if unknown)."""
    _, overall = command_latency(log)
    if overall is None:
        return {"command_latency": None, "kept_up": None}
    return {"command_latency": overall.as_dict(), "kept_up": overall.p99_s <= KEPT_UP_P99_S}
