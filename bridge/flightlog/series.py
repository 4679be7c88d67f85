"""The numbers analysis reads, collected from a stream of messages into compact arrays.

``nf-log analyze`` needs a few fields of a few topics; :func:`collect` decodes only those
as the messages stream past and keeps their numbers in ``array`` module buffers, dropping
the raw bytes. Per sample:

=====================================  =====================================  ========
topic                                  kept                                    bytes
=====================================  =====================================  ========
``/vehicle/<sysid>/state``             log time; north, east, down, vn, ve,    56
                                       vd (float64)
``/target/state``                      log time; north, east, vn, ve           40
``/vehicle/<sysid>/target_estimate``   log time; north, east, vn, ve, cov (4)  72
``/vehicle/<sysid>/range``             log time; sysid, north, east, down,     56
                                       range, variance
``/vehicle/<sysid>/setpoint``          t_s (float64); vn, ve, vd (float32)     20
``/vehicle/<sysid>/mavlink`` (in)      POSITION_TARGET_LOCAL_NED only:         20
                                       time_boot_ms / 1000; vx, vy, vz
``/vehicle/<sysid>/guidance``          first and last time; twice a second     24 per
                                       the lowest sysid's view of every peer   peer
                                       and every peer's view of it: log
                                       time, north, east
=====================================  =====================================  ========

Every other topic (pose, fixes, scene, events, outgoing MAVLink) is skipped undecoded.

The views are what :mod:`bridge.flightlog.clocks` aligns the vehicles' clocks with (both
ways, so that the network's delay cancels). The lowest sysid is known only at the end, so
the views of and by the lowest seen so far are kept, and dropped when a lower one appears
(in a merged log it is among the first guidance records' neighbours).

Order: the messages may come in any order (a file's order, or log-time order). Rows are
kept in arrival order, and :meth:`Rows.ordered` sorts them stably by log time, which is
the order of ``read_log(...).messages`` restricted to them (the stable log-time sort of
the whole log restricted to some messages is the stable sort of those messages). So
results do not depend on which order the messages came in. The latency's rows need no
order: it matches values, and takes percentiles.
"""

from __future__ import annotations

import base64
import binascii
import re
import struct
from array import array
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.flightlog.message import LogMessage, bad_message
from bridge.mavlink.codec import MavlinkCodec

__all__ = ["ALL_KINDS", "LogSeries", "Rows", "Stamped", "collect", "reads"]

MSGID_POSITION_TARGET_LOCAL_NED = 85
#: the lowest sysid's view of its peers is kept at most this often (log time)
VIEW_EVERY_NS = 500_000_000
_WANTED = frozenset({MSGID_POSITION_TARGET_LOCAL_NED})
_VEHICLE_TOPIC = re.compile(
    r"^/vehicle/(\d+)/(state|guidance|setpoint|mavlink|range|target_estimate)$"
)
TRUTH_TOPIC = "/target/state"

ALL_KINDS = frozenset({"state", "truth", "guidance", "setpoint", "mavlink", "range", "estimate"})
_KIND = {"target_estimate": "estimate"}


class Rows:
    """Rows of ``width`` numbers (float64, or float32 with ``typecode="f"``), each stamped
    with a log time (ns), kept in arrival order."""

    __slots__ = ("t_ns", "vals", "width")

    def __init__(self, width: int, typecode: str = "d") -> None:
        self.width = width
        self.t_ns = array("q")
        self.vals: array[float] = array(typecode)

    def __len__(self) -> int:
        return len(self.t_ns)

    def add(self, t_ns: int, values: Iterable[float]) -> None:
        self.vals.extend(values)
        self.t_ns.append(t_ns)

    def ordered(self) -> tuple[NDArray[np.int64], NDArray[Any]]:
        """(log times (K,), values (K, width)) sorted by log time, stable: equal times keep
        their arrival order."""
        dtype = np.float32 if self.vals.typecode == "f" else np.float64
        if not len(self):
            return np.zeros(0, np.int64), np.zeros((0, self.width), dtype)
        t = np.frombuffer(self.t_ns, dtype=np.int64)
        v = np.frombuffer(self.vals, dtype=dtype).reshape(-1, self.width)
        order = np.argsort(t, kind="stable")
        return t[order], v[order]


class Stamped:
    """Rows of one float64 time and ``width`` float32 numbers, in arrival order (the
    latency's sends and reports: their order does not matter, their float32 values are
    what is compared)."""

    __slots__ = ("t_s", "vals", "width")

    def __init__(self, width: int) -> None:
        self.width = width
        self.t_s = array("d")
        self.vals = array("f")

    def __len__(self) -> int:
        return len(self.t_s)

    def add(self, t_s: float, values: Iterable[float]) -> None:
        self.vals.extend(values)
        self.t_s.append(t_s)

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
        """(times (K,), values (K, width))."""
        t = np.frombuffer(self.t_s, dtype=np.float64) if len(self) else np.zeros(0)
        v = np.frombuffer(self.vals, dtype=np.float32) if len(self) else np.zeros(0, np.float32)
        return t, v.reshape(-1, self.width)


def _rows(table: dict[int, Rows], sysid: int, width: int) -> Rows:
    rows = table.get(sysid)
    if rows is None:
        rows = table[sysid] = Rows(width)
    return rows


def _stamped(table: dict[int, Stamped], sysid: int) -> Stamped:
    rows = table.get(sysid)
    if rows is None:
        rows = table[sysid] = Stamped(3)
    return rows


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


@dataclass
class LogSeries:
    """What :func:`collect` kept, per vehicle where it is per vehicle (see the module
    docstring). ``guidance_ns``/``guidance_t_s``: first and last guidance step by log time
    and by the ``t_s`` field."""

    states: dict[int, Rows] = field(default_factory=dict)
    truth: Rows = field(default_factory=lambda: Rows(4))
    estimates: dict[int, Rows] = field(default_factory=dict)
    ranges: Rows = field(default_factory=lambda: Rows(6))
    setpoints: dict[int, Stamped] = field(default_factory=dict)
    reports: dict[int, Stamped] = field(default_factory=dict)
    guidance_ns: dict[int, tuple[int, int]] = field(default_factory=dict)
    guidance_t_s: dict[int, tuple[float, float]] = field(default_factory=dict)
    #: ``ref``, the lowest sysid in the guidance records: its view of each peer (peer
    #: sysid -> rows of log time, north, east), and each peer's view of it (by viewer)
    ref: int | None = None
    views: dict[int, Rows] = field(default_factory=dict)
    views_of_ref: dict[int, Rows] = field(default_factory=dict)
    codecs: dict[int, MavlinkCodec] = field(default_factory=dict)
    messages: int = 0
    _view_due_ns: dict[int, int] = field(default_factory=dict)

    # -- one handler per kind: (message, sysid) -------------------------------------------

    def _state(self, m: LogMessage, sysid: int) -> None:
        d = m.data
        try:
            row = (
                float(d["north_m"]),
                float(d["east_m"]),
                float(d["down_m"]),
                float(d.get("vn_m_s", 0.0)),
                float(d.get("ve_m_s", 0.0)),
                float(d.get("vd_m_s", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise bad_message(m, exc) from exc
        _rows(self.states, sysid, 6).add(m.log_time_ns, row)

    def _truth(self, m: LogMessage, sysid: int) -> None:
        d = m.data
        try:
            row = (
                float(d["north_m"]),
                float(d["east_m"]),
                float(d.get("vn_m_s", 0.0)),
                float(d.get("ve_m_s", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise bad_message(m, exc) from exc
        self.truth.add(m.log_time_ns, row)

    def _estimate(self, m: LogMessage, sysid: int) -> None:
        d = m.data
        try:
            cov = [float(v) for v in d["cov_ne_m2"]]
            if len(cov) != 4:
                raise ValueError(f"cov_ne_m2 has {len(cov)} values, not 4")
            row = (
                float(d["north_m"]),
                float(d["east_m"]),
                float(d["vn_m_s"]),
                float(d["ve_m_s"]),
                *cov,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise bad_message(m, exc) from exc
        _rows(self.estimates, sysid, 8).add(m.log_time_ns, row)

    def _range(self, m: LogMessage, sysid: int) -> None:
        d = m.data
        try:
            n, e, down = float(d["north_m"]), float(d["east_m"]), float(d["down_m"])
            r, var = float(d["range_m"]), float(d["variance_m2"])
        except (KeyError, TypeError, ValueError) as exc:
            raise bad_message(m, exc) from exc
        self.ranges.add(m.log_time_ns, (float(sysid), n, e, down, r, var))

    def _guidance(self, m: LogMessage, sysid: int) -> None:
        t_ns = m.log_time_ns
        lo, hi = self.guidance_ns.get(sysid, (t_ns, t_ns))
        self.guidance_ns[sysid] = (min(lo, t_ns), max(hi, t_ns))
        t = self._t_s(m)
        lo_s, hi_s = self.guidance_t_s.get(sysid, (t, t))
        self.guidance_t_s[sysid] = (min(lo_s, t), max(hi_s, t))
        if t_ns < self._view_due_ns.get(sysid, -(2**62)):
            return
        self._view_due_ns[sysid] = t_ns + VIEW_EVERY_NS
        d = m.data
        try:
            pairs = zip(d["neighbour_ids"], d["neighbours_ne_m"], strict=True)
            seen = [(int(p), (float(ne[0]), float(ne[1]))) for p, ne in pairs]
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise bad_message(m, exc) from exc
        lowest = min([sysid, *(p for p, _ in seen)])
        if self.ref is None or lowest < self.ref:
            self.ref, self.views, self.views_of_ref = lowest, {}, {}
        for peer, ne in seen:
            if sysid == self.ref:
                _rows(self.views, peer, 2).add(t_ns, ne)
            elif peer == self.ref:
                _rows(self.views_of_ref, sysid, 2).add(t_ns, ne)

    def _setpoint(self, m: LogMessage, sysid: int) -> None:
        d = m.data
        try:
            t = float(d["t_s"])
            vel = (_f32(d["vn_m_s"]), _f32(d["ve_m_s"]), _f32(d["vd_m_s"]))
        except (KeyError, TypeError, ValueError, OverflowError, struct.error) as exc:
            raise bad_message(m, exc) from exc
        _stamped(self.setpoints, sysid).add(t, vel)

    def _mavlink(self, m: LogMessage, sysid: int) -> None:
        d = m.data
        if d.get("direction") != "in":
            return
        try:
            raw = base64.b64decode(d["data_b64"], validate=True)
        except (KeyError, TypeError, binascii.Error) as exc:
            raise bad_message(m, exc) from exc
        codec = self.codecs.get(sysid)
        if codec is None:
            codec = self.codecs[sysid] = MavlinkCodec(255, 0)
        for msg in codec.parse_buffer(raw, wanted=_WANTED):
            if msg.get_msgId() != MSGID_POSITION_TARGET_LOCAL_NED or msg.get_srcSystem() != sysid:
                continue
            vel = (float(msg.vx), float(msg.vy), float(msg.vz))
            _stamped(self.reports, sysid).add(msg.time_boot_ms / 1000.0, vel)

    @staticmethod
    def _t_s(m: LogMessage) -> float:
        try:
            return float(m.data["t_s"])
        except (KeyError, TypeError, ValueError) as exc:
            raise bad_message(m, exc) from exc

    def handler(
        self, topic: str, kinds: Collection[str]
    ) -> tuple[Callable[[LogMessage, int], None], int] | None:
        """(handler, sysid) for a topic analysis reads, None for one it skips."""
        if topic == TRUTH_TOPIC:
            return (self._truth, 0) if "truth" in kinds else None
        match = _VEHICLE_TOPIC.match(topic)
        if match is None:
            return None
        kind = _KIND.get(match.group(2), match.group(2))
        if kind not in kinds:
            return None
        return getattr(self, f"_{kind}"), int(match.group(1))


def reads(topic: str, kinds: Collection[str] = ALL_KINDS) -> bool:
    """Whether :func:`collect` reads ``topic`` for ``kinds`` (a reader can skip the rest)."""
    return LogSeries().handler(topic, kinds) is not None


def collect(messages: Iterable[LogMessage], kinds: Collection[str] = ALL_KINDS) -> LogSeries:
    """The series of ``kinds`` (default all) from ``messages``, in any order."""
    series = LogSeries()
    handlers: dict[str, tuple[Callable[[LogMessage, int], None], int] | None] = {}
    count = 0
    for m in messages:
        count += 1
        topic = m.topic
        try:
            h = handlers[topic]
        except KeyError:
            h = handlers[topic] = series.handler(topic, kinds)
        if h is not None:
            h[0](m, h[1])
    series.messages = count
    return series
