"""Import a MAVProxy / QGroundControl telemetry log (``.tlog``) as an MCAP flight log.

tlog format: a sequence of records, each an 8-byte big-endian count of microseconds since
the Unix epoch followed by one MAVLink packet (v1 or v2). Packets are parsed with a
pymavlink MAVLink 2 codec (which also accepts MAVLink 1) as a pure codec; the framing is
driven by the codec's ``bytes_needed()``, as pymavlink's own log reader does, without
switching pymavlink's process-wide dialect.

Mapping:

* mission start = the first record's time; sim time = record time - mission start;
* vehicles = systems whose HEARTBEAT names a real autopilot (not MAV_AUTOPILOT_INVALID),
  else systems that send GLOBAL_POSITION_INT;
* every packet from a vehicle -> ``/vehicle/<sysid>/mavlink`` direction ``in``; packets from
  other systems (ground stations, companions) addressed to a vehicle (``target_system``)
  -> direction ``out`` on that vehicle; the rest is counted as skipped;
* GLOBAL_POSITION_INT -> ``/vehicle/<sysid>/state`` (and ``/fix``): lat/lon/alt (MSL)
  converted to NED about the origin with pymap3d; velocities from vx/vy/vz; mode and armed
  from the vehicle's last HEARTBEAT;
* the origin is the first GLOBAL_POSITION_INT fix, or the one given.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pymap3d
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.writer import FlightLogWriter

MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128


@dataclass(frozen=True)
class TlogRecord:
    time_us: int
    sysid: int
    compid: int
    msg: Any  # pymavlink message
    raw: bytes


def read_tlog(path: str | Path) -> list[TlogRecord]:
    """Every decodable packet of a tlog, in file order."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot open: {exc.strerror or exc}") from exc
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=0)
    mav.robust_parsing = True
    out: list[TlogRecord] = []
    pos = 0
    while pos + 8 <= len(data):
        (time_us,) = struct.unpack_from(">Q", data, pos)
        pos += 8
        msg = None
        while msg is None and pos < len(data):
            n = max(1, mav.bytes_needed())
            chunk = data[pos : pos + n]
            pos += len(chunk)
            msg = mav.parse_char(chunk)
        if msg is None:
            break
        if msg.get_type() == "BAD_DATA":
            continue
        out.append(
            TlogRecord(
                time_us, msg.get_srcSystem(), msg.get_srcComponent(), msg, bytes(msg.get_msgbuf())
            )
        )
    if not out and data:
        raise LogFormatError(f"{path}: no MAVLink packets found (is it a .tlog?)")
    return out


def _vehicles(records: list[TlogRecord]) -> set[int]:
    ids = {
        r.sysid
        for r in records
        if r.msg.get_type() == "HEARTBEAT" and r.msg.autopilot != MAV_AUTOPILOT_INVALID
    }
    if not ids:
        ids = {r.sysid for r in records if r.msg.get_type() == "GLOBAL_POSITION_INT"}
    return ids


@dataclass(frozen=True)
class ImportReport:
    packets: int
    vehicles: list[int]
    states: int
    skipped: int
    origin: tuple[float, float, float] | None
    duration_s: float


def import_tlog(
    path: str | Path,
    out: str | Path,
    *,
    origin: tuple[float, float, float] | None = None,
    mission: Mapping[str, Any] | None = None,
) -> ImportReport:
    """Convert the tlog ``path`` into the MCAP flight log ``out`` (see module docstring).

    ``origin``: (lat_deg, lon_deg, alt_m MSL) of the mission frame; ``mission``: extra
    mission metadata (e.g. radius_m, collision_radius_m, max_speed_m_s for analysis).
    """
    records = read_tlog(path)
    if not records:
        raise LogFormatError(f"{path}: empty tlog")
    vehicles = _vehicles(records)
    if origin is None:
        for r in records:
            if r.msg.get_type() == "GLOBAL_POSITION_INT" and r.sysid in vehicles:
                origin = (r.msg.lat / 1e7, r.msg.lon / 1e7, r.msg.alt / 1000.0)
                break
    t0_us = records[0].time_us
    meta: dict[str, Any] = {"source": "tlog", "source_file": Path(path).name}
    if vehicles:
        meta["n"] = len(vehicles)
    if origin is not None:
        meta.update(origin_lat_deg=origin[0], origin_lon_deg=origin[1], origin_alt_m=origin[2])
    meta.update(mission or {})
    heartbeats: dict[int, Any] = {}
    states = skipped = 0
    with FlightLogWriter(out, meta, t0_us * 1000) as log:
        for r in records:
            t_s = (r.time_us - t0_us) / 1e6
            kind = r.msg.get_type()
            if r.sysid in vehicles:
                log.mavlink(r.sysid, t_s, "in", r.raw)
            else:
                target = getattr(r.msg, "target_system", 0)
                if target in vehicles:
                    log.mavlink(target, t_s, "out", r.raw)
                else:
                    skipped += 1
                continue
            if kind == "HEARTBEAT" and r.msg.autopilot != MAV_AUTOPILOT_INVALID:
                if r.sysid not in heartbeats:
                    log.event(t_s, "info", r.sysid, "vehicle seen")
                elif mavutil.mode_string_v10(heartbeats[r.sysid]) != mavutil.mode_string_v10(r.msg):
                    log.event(t_s, "info", r.sysid, f"mode {mavutil.mode_string_v10(r.msg)}")
                heartbeats[r.sysid] = r.msg
            elif kind == "GLOBAL_POSITION_INT" and origin is not None:
                lat, lon, alt = r.msg.lat / 1e7, r.msg.lon / 1e7, r.msg.alt / 1000.0
                n, e, d = pymap3d.geodetic2ned(lat, lon, alt, *origin)
                hb = heartbeats.get(r.sysid)
                log.vehicle_state(
                    r.sysid,
                    t_s,
                    north_m=float(n),
                    east_m=float(e),
                    down_m=float(d),
                    vn_m_s=r.msg.vx / 100.0,
                    ve_m_s=r.msg.vy / 100.0,
                    vd_m_s=r.msg.vz / 100.0,
                    lat_deg=lat,
                    lon_deg=lon,
                    alt_m=alt,
                    mode=mavutil.mode_string_v10(hb) if hb is not None else "",
                    armed=bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED) if hb else False,
                )
                states += 1
    return ImportReport(
        packets=len(records),
        vehicles=sorted(vehicles),
        states=states,
        skipped=skipped,
        origin=origin,
        duration_s=(records[-1].time_us - t0_us) / 1e6,
    )
