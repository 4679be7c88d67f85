"""Typed MCAP flight-log writer.

API (stable; what ``nf-bridge --log`` and the harness call)::

    from bridge.flightlog import FlightLogWriter

    with FlightLogWriter("logs/v1.mcap", mission={...}, start_unix_ns=t0_ns) as log:
        log.vehicle_state(sysid, t_s, north_m=..., east_m=..., down_m=...,
                          vn_m_s=..., ve_m_s=..., vd_m_s=...,
                          lat_deg=..., lon_deg=..., alt_m=..., mode="OFFBOARD", armed=True)
        log.target(t_s, north_m, east_m, radius_m)          # + lat_deg=, lon_deg=, vn_m_s=, ve_m_s=
        log.range(t_s, sysid, range_m=..., variance_m2=..., north_m=..., east_m=..., down_m=...)
        log.target_estimate(t_s, sysid, north_m=..., east_m=..., vn_m_s=..., ve_m_s=...,
                            cov_ne_m2=P_ne)                 # P_ne: 2x2 or 4 numbers row-major
        log.setpoint(sysid, t_s, vn_m_s=..., ve_m_s=..., vd_m_s=..., type_mask=3527)
        log.guidance(sysid, t_s, own_ne_m=q, neighbours_ne_m=nbrs, target_ne_m=x,
                     step=nf_step_result, neighbour_ids=[2, 3])
        log.event(t_s, "warning", sysid, "failsafe: offboard lost")
        log.mavlink(sysid, t_s, "in", raw_bytes)            # "in" = from the autopilot
    # close() (or leaving the with block) writes the summary and footer.

Times: every method takes ``sim_time_s``, simulation seconds since mission start;
log_time = ``start_unix_ns`` + round(sim_time_s * 1e9). All writers of one flight must be
given the same ``start_unix_ns`` so that per-vehicle files merge onto one time line.
A time earlier than the channel's previous one is clamped to it (log times stay monotonic
per channel), counted in ``clamped[topic]``, and a step back of more than 50 ms is logged
as a warning once per topic.

Topics written (schemas in :mod:`bridge.flightlog.schemas`):

    /vehicle/<sysid>/state     nf.VehicleState        (contract: north_m, east_m, down_m)
    /vehicle/<sysid>/fix       foxglove.LocationFix   (when lat/lon are given)
    /vehicle/<sysid>/pose      foxglove.PoseInFrame   (frame mission_enu, for the 3D panel)
    /vehicle/<sysid>/setpoint  nf.VelocitySetpoint
    /vehicle/<sysid>/guidance  nf.GuidanceStep        (inputs and outputs of nf_step)
    /vehicle/<sysid>/mavlink   nf.MavlinkFrame        (raw bytes, base64, direction in/out)
    /vehicle/<sysid>/range     nf.Range               (contract: range_m, variance_m2,
                                                       north_m, east_m, down_m)
    /vehicle/<sysid>/target_estimate      nf.TargetEstimate  (contract: north_m, east_m,
                                                       vn_m_s, ve_m_s, cov_ne_m2)
    /vehicle/<sysid>/target_estimate/fix  foxglove.LocationFix (with its covariance ellipse)
    /target/state              nf.TargetState         (contract: north_m, east_m, vn_m_s,
                                                       ve_m_s: the ground truth)
    /target/fix                foxglove.LocationFix   (when lat/lon are given)
    /target/scene              foxglove.SceneUpdate   (target sphere + sweet-spot circle)
    /events                    foxglove.Log
    metadata "mission"         see bridge.flightlog.metadata

Crash safety: data is written in chunks as the flight goes. A chunk is closed and flushed
to the OS when it spans ``chunk_duration_s`` of log time (default 1 s) or holds
``chunk_bytes`` (default 256 KiB), so a SIGKILL loses at most the open chunk; a file
without footer is read with :func:`bridge.flightlog.reader.read_log`.

Signals: ``close()`` may be called from a ``signal.signal`` handler at any moment. If the
handler interrupts a write in progress, the close is deferred to the end of that write;
writes after close are dropped (counted in ``dropped_after_close``). With asyncio prefer
``loop.add_signal_handler(sig, stop.set)`` and close in the daemon's ``finally``; both work.
Not thread-safe: call it from one thread.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import operator
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol

import numpy as np
from mcap.writer import CompressionType, Writer

from bridge.flightlog import schemas as sch
from bridge.flightlog.errors import FlightLogError, TopicTypeError
from bridge.flightlog.metadata import LOG_FORMAT, MISSION, encode_mission
from bridge.frames import MissionFrame

log = logging.getLogger(__name__)

EVENTS_TOPIC = "/events"
TARGET_STATE_TOPIC = "/target/state"
TARGET_FIX_TOPIC = "/target/fix"
TARGET_SCENE_TOPIC = "/target/scene"
SCENE_FRAME = "mission_enu"
_CIRCLE_POINTS = 72
# A moving target is redrawn in the scene when it has moved this far (or once a period):
# a 72-point circle on every target() call of a 10 Hz truth would dominate the file.
_SCENE_MOVE_M = 1.0
_CLAMP_WARN_NS = 50_000_000


def vehicle_topic(sysid: int, kind: str) -> str:
    """``/vehicle/<sysid>/<kind>``; kind in state, fix, pose, setpoint, guidance, mavlink,
    range, target_estimate, target_estimate/fix."""
    return f"/vehicle/{int(sysid)}/{kind}"


def _sysid(sysid: Any) -> int:
    # operator.index refuses a float, so a call with time and sysid swapped fails here
    # instead of writing to /vehicle/0/...
    try:
        return operator.index(sysid)
    except TypeError:
        raise FlightLogError(f"sysid {sysid!r}: must be an integer system id") from None


def _cov_ne(cov_ne_m2: Any) -> list[float]:
    a = np.asarray(cov_ne_m2, dtype=np.float64)
    if a.shape not in ((2, 2), (4,)):
        raise FlightLogError(
            f"cov_ne_m2: expected the 2x2 (north, east) covariance as 2x2 or 4 numbers "
            f"row-major, got shape {a.shape}"
        )
    return [float(v) for v in a.reshape(4)]


def enu_covariance(cov_ne_m2: Sequence[float]) -> list[float]:
    """foxglove.LocationFix ``position_covariance`` (3x3, East-North-Up, row-major) of a
    (north, east) covariance [nn, ne, en, ee]; nothing in Up (a ground target)."""
    nn, ne, en, ee = (float(v) for v in cov_ne_m2)
    return [ee, en, 0.0, ne, nn, 0.0, 0.0, 0.0, 0.0]


class GuidanceOutput(Protocol):
    """What :meth:`FlightLogWriter.guidance` reads from a step (``NFStep`` satisfies it)."""

    @property
    def vel_ne_m_s(self) -> Any: ...
    @property
    def phi(self) -> float: ...
    @property
    def grad_phi(self) -> Any: ...
    @property
    def n_team(self) -> int: ...
    @property
    def spacing_chord_m(self) -> float: ...
    @property
    def goal_distance_m(self) -> float: ...


def _f(x: Any) -> float:
    return float(x)


def _opt(x: Any) -> float | None:
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _vec2(x: Any) -> list[float]:
    vals = [float(v) for v in x]
    if len(vals) != 2:
        raise FlightLogError(f"expected a 2-vector (north, east), got {len(vals)} values")
    return vals


def first_msgid(raw: bytes) -> int:
    """Message id of the first MAVLink packet in ``raw`` (v1 0xFE or v2 0xFD), else -1."""
    if len(raw) >= 10 and raw[0] == 0xFD:
        return raw[7] | (raw[8] << 8) | (raw[9] << 16)
    if len(raw) >= 6 and raw[0] == 0xFE:
        return raw[5]
    return -1


def stamp(log_time_ns: int) -> dict[str, int]:
    """Foxglove ``time`` of a log time in Unix ns."""
    return {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000}


_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class FlightLogWriter:
    """One MCAP flight log. See the module docstring for the API and guarantees.

    ``path``: file path (created/truncated) or a binary stream (left open on close).
    ``mission``: scenario dict stored as the ``mission`` metadata record.
    ``start_unix_ns``: mission start; log_time = start_unix_ns + sim_time_s * 1e9.
    ``frame``: the mission frame of the record's ``origin_lat_deg``/``origin_lon_deg``/
    ``origin_alt_m`` (None without them); it places target estimates on the map.
    """

    def __init__(
        self,
        path: str | Path | IO[bytes],
        mission: Mapping[str, Any],
        start_unix_ns: int,
        *,
        chunk_duration_s: float = 1.0,
        chunk_bytes: int = 256 * 1024,
        compression: str = "zstd",
        scene_period_s: float = 1.0,
    ) -> None:
        if compression not in _COMPRESSION:
            raise FlightLogError(
                f"compression={compression!r}: unknown (use one of {sorted(_COMPRESSION)})"
            )
        if not chunk_duration_s > 0 or chunk_bytes <= 0:
            raise FlightLogError("chunk_duration_s and chunk_bytes must be positive")
        self.start_unix_ns = int(start_unix_ns)
        if isinstance(path, (str, Path)):
            self.path: Path | None = Path(path)
            self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close)
            self._owns_stream = True
        else:
            self.path = None
            self._stream = path
            self._owns_stream = False
        self._writer = Writer(
            self._stream,
            chunk_size=max(4 * chunk_bytes, 1 << 20),
            compression=_COMPRESSION[compression],
        )
        self._chunk_ns = int(chunk_duration_s * 1e9)
        self._chunk_bytes = int(chunk_bytes)
        self._scene_period_ns = int(scene_period_s * 1e9)
        self._schema_ids: dict[sch.TopicSchema, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._last_ns: dict[str, int] = {}
        self._warned_clamp: set[str] = set()
        self.counts: dict[str, int] = {}
        self.clamped: dict[str, int] = {}
        self._pending_bytes = 0
        self._pending_start_ns: int | None = None
        self._last_scene: tuple[float, float, float] | None = None
        self._last_scene_ns = 0
        self._busy = 0
        self._close_requested = False
        self._closing = False
        self.closed = False
        self.dropped_after_close = 0

        meta = dict(mission)
        self.frame = _mission_frame(meta)
        meta.setdefault("start_unix_ns", self.start_unix_ns)
        meta.setdefault("log_format", LOG_FORMAT)
        self._writer.start(profile="", library=f"{LOG_FORMAT} (mcap-python)")
        self._writer.add_metadata(MISSION, encode_mission(meta))
        self._stream.flush()

    # -- context manager ---------------------------------------------------------------

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- generic typed write -----------------------------------------------------------

    def log_time_ns(self, sim_time_s: float) -> int:
        return self.start_unix_ns + round(float(sim_time_s) * 1e9)

    def write(
        self, topic: str, schema: sch.TopicSchema, sim_time_s: float, message: Mapping[str, Any]
    ) -> None:
        """Write one JSON message on ``topic`` typed ``schema``.

        The first write on a topic registers its channel (and the schema, once per file);
        a later write with another schema raises :class:`TopicTypeError`.
        """
        self._busy += 1
        try:
            if self.closed or self._closing:
                self.dropped_after_close += 1
                return
            self._write(topic, schema, self.log_time_ns(sim_time_s), message)
        finally:
            self._busy -= 1
            if self._close_requested and self._busy == 0:
                self._finish()

    def _channel(self, topic: str, schema: sch.TopicSchema) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema.name:
                raise TopicTypeError(topic, known[1], schema.name)
            return known[0]
        schema_id = self._schema_ids.get(schema)
        if schema_id is None:
            schema_id = self._writer.register_schema(schema.name, sch.JSONSCHEMA, schema.data)
            self._schema_ids[schema] = schema_id
        channel_id = self._writer.register_channel(topic, sch.JSON, schema_id)
        self._channels[topic] = (channel_id, schema.name)
        return channel_id

    def _write(
        self, topic: str, schema: sch.TopicSchema, t_ns: int, message: Mapping[str, Any]
    ) -> None:
        channel_id = self._channel(topic, schema)
        last = self._last_ns.get(topic)
        if last is not None and t_ns < last:
            back_ns = last - t_ns
            self.clamped[topic] = self.clamped.get(topic, 0) + 1
            if back_ns > _CLAMP_WARN_NS and topic not in self._warned_clamp:
                # small steps back are clock-estimate jitter; a large one is worth a look
                self._warned_clamp.add(topic)
                log.warning("flight log %s: time went back %.3f s; clamped", topic, back_ns / 1e9)
            t_ns = last
        self._last_ns[topic] = t_ns
        try:
            data = json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
        except ValueError:
            # JSON has no inf/NaN: a non-finite value (e.g. d_N of a lone vehicle) is null.
            data = json.dumps(_finite(message), separators=(",", ":")).encode()
        self._writer.add_message(channel_id, log_time=t_ns, data=data, publish_time=t_ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self._pending_start_ns is None:
            self._pending_start_ns = t_ns
        self._pending_bytes += len(data) + 32
        if (
            self._pending_bytes >= self._chunk_bytes
            or abs(t_ns - self._pending_start_ns) >= self._chunk_ns
        ):
            self._flush_chunk()

    def _flush_chunk(self) -> None:
        self._writer.flush()  # closes the open chunk, writes it and flushes the stream
        self._pending_bytes = 0
        self._pending_start_ns = None

    def flush(self) -> None:
        """Close the open chunk now and hand it to the OS (e.g. on a quiet link)."""
        self._busy += 1
        try:
            if not (self.closed or self._closing):
                self._flush_chunk()
        finally:
            self._busy -= 1
            if self._close_requested and self._busy == 0:
                self._finish()

    # -- typed helpers -----------------------------------------------------------------

    def vehicle_state(
        self,
        sysid: int,
        sim_time_s: float,
        *,
        north_m: float,
        east_m: float,
        down_m: float,
        vn_m_s: float = 0.0,
        ve_m_s: float = 0.0,
        vd_m_s: float = 0.0,
        lat_deg: float | None = None,
        lon_deg: float | None = None,
        alt_m: float | None = None,
        mode: str = "",
        armed: bool = False,
        phase: str = "",
    ) -> None:
        """``/vehicle/<sysid>/state`` (mission-frame NED), ``.../pose`` (the same in ENU for
        Foxglove's 3D panel) and, with lat/lon, ``.../fix``."""
        lat, lon, alt = _opt(lat_deg), _opt(lon_deg), _opt(alt_m)
        self.write(
            vehicle_topic(sysid, "state"),
            sch.VEHICLE_STATE,
            sim_time_s,
            {
                "sysid": int(sysid),
                "t_s": _f(sim_time_s),
                "north_m": _f(north_m),
                "east_m": _f(east_m),
                "down_m": _f(down_m),
                "vn_m_s": _f(vn_m_s),
                "ve_m_s": _f(ve_m_s),
                "vd_m_s": _f(vd_m_s),
                "lat_deg": lat,
                "lon_deg": lon,
                "alt_m": alt,
                "mode": str(mode),
                "armed": bool(armed),
                "phase": str(phase),
            },
        )
        self.write(
            vehicle_topic(sysid, "pose"),
            sch.POSE_IN_FRAME,
            sim_time_s,
            enu_pose(self.log_time_ns(sim_time_s), north_m, east_m, down_m, vn_m_s, ve_m_s),
        )
        if lat is not None and lon is not None:
            self._fix(
                vehicle_topic(sysid, "fix"), f"vehicle_{int(sysid)}", sim_time_s, lat, lon, alt
            )

    def _fix(
        self,
        topic: str,
        frame: str,
        sim_time_s: float,
        lat: float,
        lon: float,
        alt: float | None,
        covariance_enu: Sequence[float] | None = None,
    ) -> None:
        cov = [float(v) for v in covariance_enu] if covariance_enu is not None else []
        known = bool(cov) and all(math.isfinite(v) for v in cov)
        if not known:  # a fix without (or with an unusable) covariance says UNKNOWN
            cov = [0.0] * 9
        self.write(
            topic,
            sch.LOCATION_FIX,
            sim_time_s,
            {
                "timestamp": stamp(self.log_time_ns(sim_time_s)),
                "frame_id": frame,
                "latitude": lat,
                "longitude": lon,
                "altitude": 0.0 if alt is None else alt,
                "position_covariance": cov,
                "position_covariance_type": FIX_COVARIANCE_KNOWN if known else 0,
            },
        )

    def target(
        self,
        sim_time_s: float,
        north_m: float,
        east_m: float,
        radius_m: float,
        *,
        lat_deg: float | None = None,
        lon_deg: float | None = None,
        vn_m_s: float = 0.0,
        ve_m_s: float = 0.0,
    ) -> None:
        """``/target/state``: the ground truth (in simulation, where the target really is),
        its velocity (0 for a fixed target) and b2; whoever knows the truth writes it, over
        time for a moving target. ``/target/scene`` (target + sweet-spot circle) when it
        moved 1 m since last drawn, b2 changed, or once per ``scene_period_s``;
        ``/target/fix`` with lat/lon, at the scene's times."""
        lat, lon = _opt(lat_deg), _opt(lon_deg)
        self.write(
            TARGET_STATE_TOPIC,
            sch.TARGET_STATE,
            sim_time_s,
            {
                "t_s": _f(sim_time_s),
                "north_m": _f(north_m),
                "east_m": _f(east_m),
                "radius_m": _f(radius_m),
                "lat_deg": lat,
                "lon_deg": lon,
                "vn_m_s": _f(vn_m_s),
                "ve_m_s": _f(ve_m_s),
            },
        )
        key = (_f(north_m), _f(east_m), _f(radius_m))
        t_ns = self.log_time_ns(sim_time_s)
        last = self._last_scene
        if (
            last is None
            or key[2] != last[2]
            or math.hypot(key[0] - last[0], key[1] - last[1]) >= _SCENE_MOVE_M
            or t_ns - self._last_scene_ns >= self._scene_period_ns
        ):
            self._last_scene = key
            self._last_scene_ns = t_ns
            self.write(TARGET_SCENE_TOPIC, sch.SCENE_UPDATE, sim_time_s, target_scene(t_ns, *key))
            if lat is not None and lon is not None:
                self._fix(TARGET_FIX_TOPIC, "target", sim_time_s, lat, lon, None)

    def range(
        self,
        sim_time_s: float,
        sysid: int,
        *,
        range_m: float,
        variance_m2: float,
        north_m: float,
        east_m: float,
        down_m: float,
    ) -> None:
        """``/vehicle/<sysid>/range``: one slant range to the target measured by vehicle
        ``sysid`` at ``sim_time_s``, the variance the sensor reported (m^2), and where the
        vehicle was then (mission-frame NED, m). Log a measurement once, on the topic of
        the vehicle that took it (analysis counts a repeated one once)."""
        sid = _sysid(sysid)
        self.write(
            vehicle_topic(sid, "range"),
            sch.RANGE,
            sim_time_s,
            {
                "sysid": sid,
                "t_s": _f(sim_time_s),
                "range_m": _f(range_m),
                "variance_m2": _f(variance_m2),
                "north_m": _f(north_m),
                "east_m": _f(east_m),
                "down_m": _f(down_m),
            },
        )

    def target_estimate(
        self,
        sim_time_s: float,
        sysid: int,
        *,
        north_m: float,
        east_m: float,
        vn_m_s: float,
        ve_m_s: float,
        cov_ne_m2: Any,
        lat_deg: float | None = None,
        lon_deg: float | None = None,
    ) -> None:
        """``/vehicle/<sysid>/target_estimate``: bridge ``sysid``'s estimate of the target
        at ``sim_time_s`` (mission frame; velocity 0 from a fixed-target filter) and its
        (north, east) position covariance ``cov_ne_m2`` (2x2, or 4 numbers row-major, m^2).

        Also ``/vehicle/<sysid>/target_estimate/fix``, a foxglove.LocationFix whose
        ``position_covariance`` is the same covariance in East-North-Up
        (:func:`enu_covariance`, type KNOWN) so Foxglove's Map panel draws the ellipse;
        lat/lon are ``lat_deg``/``lon_deg`` if given, else converted with the mission
        frame (the mission record's ``origin_lat_deg``/``origin_lon_deg``/
        ``origin_alt_m``); with neither, no fix is written.
        """
        sid = _sysid(sysid)
        cov = _cov_ne(cov_ne_m2)
        self.write(
            vehicle_topic(sid, "target_estimate"),
            sch.TARGET_ESTIMATE,
            sim_time_s,
            {
                "sysid": sid,
                "t_s": _f(sim_time_s),
                "north_m": _f(north_m),
                "east_m": _f(east_m),
                "vn_m_s": _f(vn_m_s),
                "ve_m_s": _f(ve_m_s),
                "cov_ne_m2": cov,
            },
        )
        lat, lon, alt = _opt(lat_deg), _opt(lon_deg), None
        if (lat is None or lon is None) and self.frame is not None:
            lat, lon, alt = self.frame.to_geodetic(_f(north_m), _f(east_m))
        if lat is not None and lon is not None:
            self._fix(
                vehicle_topic(sid, "target_estimate/fix"),
                f"target_estimate_{sid}",
                sim_time_s,
                lat,
                lon,
                alt,
                enu_covariance(cov),
            )

    def setpoint(
        self,
        sysid: int,
        sim_time_s: float,
        *,
        vn_m_s: float,
        ve_m_s: float,
        vd_m_s: float = 0.0,
        yaw_rad: float | None = None,
        yaw_rate_rad_s: float | None = None,
        type_mask: int = 3527,
        frame: int = 1,
    ) -> None:
        """``/vehicle/<sysid>/setpoint``: a SET_POSITION_TARGET_LOCAL_NED as sent."""
        self.write(
            vehicle_topic(sysid, "setpoint"),
            sch.SETPOINT,
            sim_time_s,
            {
                "sysid": int(sysid),
                "t_s": _f(sim_time_s),
                "vn_m_s": _f(vn_m_s),
                "ve_m_s": _f(ve_m_s),
                "vd_m_s": _f(vd_m_s),
                "yaw_rad": _opt(yaw_rad),
                "yaw_rate_rad_s": _opt(yaw_rate_rad_s),
                "type_mask": int(type_mask),
                "frame": int(frame),
            },
        )

    def guidance(
        self,
        sysid: int,
        sim_time_s: float,
        *,
        own_ne_m: Sequence[float] | Any,
        neighbours_ne_m: Sequence[Sequence[float]] | Any,
        target_ne_m: Sequence[float] | Any,
        step: GuidanceOutput,
        neighbour_ids: Sequence[int] = (),
        obstacles_ne_m: Sequence[Sequence[float]] | Any = (),
        obstacle_ids: Sequence[int] = (),
    ) -> None:
        """``/vehicle/<sysid>/guidance``: the exact inputs given to ``nf_step`` and its
        outputs, so ``nf-log rerun`` can recompute the step with today's code.
        ``obstacles_ne_m``: silent peers still avoided (collision term only)."""
        self.write(
            vehicle_topic(sysid, "guidance"),
            sch.GUIDANCE,
            sim_time_s,
            {
                "sysid": int(sysid),
                "t_s": _f(sim_time_s),
                "own_ne_m": _vec2(own_ne_m),
                "neighbours_ne_m": [_vec2(p) for p in neighbours_ne_m],
                "neighbour_ids": [int(i) for i in neighbour_ids],
                "obstacles_ne_m": [_vec2(p) for p in obstacles_ne_m],
                "obstacle_ids": [int(i) for i in obstacle_ids],
                "target_ne_m": _vec2(target_ne_m),
                "vel_ne_m_s": _vec2(step.vel_ne_m_s),
                "phi": _f(step.phi),
                "grad_phi": _vec2(step.grad_phi),
                "n_team": int(step.n_team),
                "spacing_chord_m": _f(step.spacing_chord_m),
                "goal_distance_m": _f(step.goal_distance_m),
            },
        )

    def event(self, sim_time_s: float, level: str | int, sysid: int | None, text: str) -> None:
        """``/events`` as foxglove.Log. ``level``: debug, info, warning, error, fatal (or
        0..5); ``sysid`` None for flight-wide events (name "flight")."""
        if isinstance(level, str):
            try:
                lvl = sch.LOG_LEVELS[level.lower()]
            except KeyError:
                raise FlightLogError(
                    f"event level {level!r}: unknown (use one of {list(sch.LOG_LEVELS)})"
                ) from None
        else:
            lvl = int(level)
            if not 0 <= lvl <= 5:
                raise FlightLogError(f"event level {level!r}: out of range 0..5")
        self.write(
            EVENTS_TOPIC,
            sch.LOG,
            sim_time_s,
            {
                "timestamp": stamp(self.log_time_ns(sim_time_s)),
                "level": lvl,
                "message": str(text),
                "name": "flight" if sysid is None else f"vehicle/{int(sysid)}",
                "file": "",
                "line": 0,
            },
        )

    def mavlink(self, sysid: int, sim_time_s: float, direction: str, raw: bytes) -> None:
        """``/vehicle/<sysid>/mavlink``: raw bytes (one datagram or packet). ``direction``
        "in" = received from the autopilot, "out" = sent to it."""
        if direction not in ("in", "out"):
            raise FlightLogError(f"mavlink direction {direction!r}: use 'in' or 'out'")
        data = bytes(raw)
        self.write(
            vehicle_topic(sysid, "mavlink"),
            sch.MAVLINK,
            sim_time_s,
            {
                "sysid": int(sysid),
                "t_s": _f(sim_time_s),
                "direction": direction,
                "msgid": first_msgid(data),
                "len": len(data),
                "data_b64": base64.b64encode(data).decode("ascii"),
            },
        )

    # -- finalisation ------------------------------------------------------------------

    def close(self) -> None:
        """Write the summary and footer and close the file. Idempotent; safe from a
        signal handler (deferred to the end of an interrupted write)."""
        if self.closed or self._closing:
            return
        if self._busy:
            self._close_requested = True
            return
        self._finish()

    def _finish(self) -> None:
        if self.closed or self._closing:
            return
        self._closing = True
        try:
            self._writer.finish()
            self._stream.flush()
        finally:
            if self._owns_stream:
                self._stream.close()
            self.closed = True


FIX_COVARIANCE_KNOWN = 3  # foxglove.PositionCovarianceType KNOWN: the full matrix is given


def _mission_frame(mission: Mapping[str, Any]) -> MissionFrame | None:
    """The mission frame from the record's origin keys, if it has them."""
    try:
        lat, lon = float(mission["origin_lat_deg"]), float(mission["origin_lon_deg"])
        alt = float(mission.get("origin_alt_m", 0.0))
    except (KeyError, TypeError, ValueError):
        return None
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        return None
    return MissionFrame(lat, lon, alt)


def enu_pose(
    log_time_ns: int,
    north_m: float,
    east_m: float,
    down_m: float,
    vn_m_s: float,
    ve_m_s: float,
) -> dict[str, Any]:
    """foxglove.PoseInFrame in ``mission_enu``; yaw (about z up, from x east) along the
    horizontal velocity, 0 when hovering (below 0.1 m/s)."""
    vn, ve = float(vn_m_s), float(ve_m_s)
    yaw = math.atan2(vn, ve) if math.hypot(vn, ve) > 0.1 else 0.0
    return {
        "timestamp": stamp(log_time_ns),
        "frame_id": SCENE_FRAME,
        "pose": {
            "position": {"x": float(east_m), "y": float(north_m), "z": -float(down_m)},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
        },
    }


def target_scene(
    log_time_ns: int, north_m: float, east_m: float, radius_m: float
) -> dict[str, Any]:
    """foxglove.SceneUpdate with the target (red sphere) and the sweet-spot circle (green
    line loop) in frame ``mission_enu`` (x east, y north, z up; z = 0)."""
    ts = stamp(log_time_ns)
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    origin = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": ident}
    circle = [
        {
            "x": east_m + radius_m * math.sin(2 * math.pi * k / _CIRCLE_POINTS),
            "y": north_m + radius_m * math.cos(2 * math.pi * k / _CIRCLE_POINTS),
            "z": 0.0,
        }
        for k in range(_CIRCLE_POINTS)
    ]

    def entity(ident_: str, **prims: list[dict[str, Any]]) -> dict[str, Any]:
        base: dict[str, Any] = {
            "timestamp": ts,
            "frame_id": SCENE_FRAME,
            "id": ident_,
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "metadata": [],
        }
        for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts"):
            base[kind] = prims.get(kind, [])
        base["models"] = []
        return base

    target_pose = {"position": {"x": east_m, "y": north_m, "z": 0.0}, "orientation": ident}
    return {
        "deletions": [],
        "entities": [
            entity(
                "target",
                spheres=[
                    {
                        "pose": target_pose,
                        "size": {"x": 3.0, "y": 3.0, "z": 3.0},
                        "color": {"r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0},
                    }
                ],
                texts=[
                    {
                        "pose": target_pose,
                        "billboard": True,
                        "font_size": 14.0,
                        "scale_invariant": True,
                        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                        "text": "target",
                    }
                ],
            ),
            entity(
                "sweet_spot",
                lines=[
                    {
                        "type": 1,
                        "pose": origin,
                        "thickness": 0.5,
                        "scale_invariant": False,
                        "points": circle,
                        "color": {"r": 0.1, "g": 0.8, "b": 0.2, "a": 1.0},
                        "colors": [],
                        "indices": [],
                    }
                ],
            ),
        ],
    }
