"""The ``mission`` metadata record: a dict of scenario values stored as MCAP metadata.

MCAP metadata values are strings, so the record holds two views of the same dict:

* one entry per key, readable in any MCAP tool: numbers as ``repr`` (round-trips floats
  exactly), booleans ``true``/``false``, strings as is, lists/dicts/None as JSON;
* ``mission_json``: the whole dict as one JSON object, the authoritative copy that
  :func:`decode_mission` reads (types preserved).

Keys the analysis uses (guidance.md Section 5 needs b2, delta_1, v_max): ``radius_m`` (b2),
``collision_radius_m`` (delta_1), ``max_speed_m_s`` (v_max); recommended too: ``n``,
``origin_lat_deg``, ``origin_lon_deg``, ``origin_alt_m``, ``target_north_m``,
``target_east_m``, ``altitude_m``, ``personality``, and any other field of
``bridge.guidance.MissionConfig`` (``rerun`` rebuilds the config from them). The writer
adds ``start_unix_ns`` and ``log_format``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

from bridge.flightlog.errors import LogFormatError

MISSION = "mission"
MISSION_JSON_KEY = "mission_json"
LOG_FORMAT = "nf-flightlog/1"
#: what the metrics need (b2, delta_1, v_max); analysis refuses a log without them
REQUIRED_MISSION_KEYS = ("radius_m", "collision_radius_m", "max_speed_m_s")


def _plain(value: Any) -> Any:
    """Convert numpy scalars/arrays and tuples into JSON-native values; NaN/inf -> None."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    raise LogFormatError(f"mission value {value!r} of type {type(value).__name__} is not JSON")


def encode_mission(mission: Mapping[str, Any]) -> dict[str, str]:
    """Mission dict -> MCAP metadata strings (see module docstring)."""
    plain = _plain(mission)
    out: dict[str, str] = {}
    for key, value in plain.items():
        if key == MISSION_JSON_KEY:
            raise LogFormatError(f"mission key {MISSION_JSON_KEY!r} is reserved")
        if isinstance(value, bool):
            out[key] = "true" if value else "false"
        elif isinstance(value, (int, float)):
            out[key] = repr(value)
        elif isinstance(value, str):
            out[key] = value
        else:
            out[key] = json.dumps(value)
    out[MISSION_JSON_KEY] = json.dumps(plain, sort_keys=True)
    return out


def decode_mission(metadata: Mapping[str, str]) -> dict[str, Any]:
    """MCAP metadata strings -> mission dict. Uses ``mission_json`` when present, otherwise
    parses each value as JSON where it parses (so numbers come back as numbers)."""
    if MISSION_JSON_KEY in metadata:
        try:
            value = json.loads(metadata[MISSION_JSON_KEY])
        except json.JSONDecodeError as exc:
            raise LogFormatError(
                f"mission metadata: {MISSION_JSON_KEY} is not JSON: {exc}"
            ) from exc
        if not isinstance(value, dict):
            raise LogFormatError(f"mission metadata: {MISSION_JSON_KEY} is not a JSON object")
        return value
    out: dict[str, Any] = {}
    for key, text in metadata.items():
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def find_mission(metadata: Iterable[tuple[str, Mapping[str, str]]]) -> dict[str, Any]:
    """The first ``mission`` record of a log's metadata, decoded (empty dict if none)."""
    for name, values in metadata:
        if name == MISSION:
            return decode_mission(values)
    return {}


def mission_start_unix_ns(mission: Mapping[str, Any], first_log_time_ns: int | None) -> int:
    """Mission start from the record, else the earliest log time, else 0."""
    start = mission.get("start_unix_ns")
    if isinstance(start, int):
        return start
    return first_log_time_ns if first_log_time_ns is not None else 0
