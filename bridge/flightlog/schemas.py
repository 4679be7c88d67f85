"""JSON Schemas of every flight-log topic (message encoding ``json``, schema encoding
``jsonschema``).

Two families:

* Foxglove well-known types, written here from Foxglove's published schema definitions so
  that a log opens in Foxglove as is: ``foxglove.LocationFix`` (Map panel),
  ``foxglove.SceneUpdate`` (3D panel), ``foxglove.Log`` (Log panel). Their ``timestamp``
  field is ``{"sec": int, "nsec": int}`` and equals the record's log_time.
* The project's own types, named ``nf.*``. Every one carries ``t_s``, the simulation time in
  seconds since mission start (log_time = mission start Unix ns + t_s * 1e9).

A :class:`TopicSchema` is immutable; the writer registers one MCAP schema per distinct
``TopicSchema`` and refuses to put a second type on a topic.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

JSONSCHEMA = "jsonschema"
JSON = "json"


@dataclass(frozen=True)
class TopicSchema:
    """A named JSON Schema. ``data`` is the UTF-8 JSON text stored in the MCAP schema record."""

    name: str
    data: bytes

    @classmethod
    def from_dict(cls, schema: dict[str, Any]) -> TopicSchema:
        return cls(name=str(schema["title"]), data=json.dumps(schema, sort_keys=True).encode())


# -- building blocks ------------------------------------------------------------------------

_NUM: dict[str, Any] = {"type": "number"}
_NUM_OR_NULL: dict[str, Any] = {"type": ["number", "null"]}
_INT: dict[str, Any] = {"type": "integer"}
_STR: dict[str, Any] = {"type": "string"}
_BOOL: dict[str, Any] = {"type": "boolean"}


def _obj(title: str, props: dict[str, Any], required: list[str] | None = None) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props) if required is None else required,
    }


def _vec(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


_TIME = {
    "title": "time",
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}
_DURATION = {
    "title": "duration",
    "type": "object",
    "properties": {"sec": _INT, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
}
_VECTOR3 = _obj("foxglove.Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
_POINT3 = _obj("foxglove.Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUAT})
_COLOR = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_KV = _obj("foxglove.KeyValuePair", {"key": _STR, "value": _STR})


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_SPHERE = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_LINE_TYPE = {
    "title": "foxglove.LineType",
    "oneOf": [
        {"title": "LINE_STRIP", "const": 0},
        {"title": "LINE_LOOP", "const": 1},
        {"title": "LINE_LIST", "const": 2},
    ],
}
_LINE = _obj(
    "foxglove.LinePrimitive",
    {
        "type": _LINE_TYPE,
        "pose": _POSE,
        "thickness": _NUM,
        "scale_invariant": _BOOL,
        "points": _array(_POINT3),
        "color": _COLOR,
        "colors": _array(_COLOR),
        "indices": _array({"type": "integer", "minimum": 0}),
    },
)
_TEXT = _obj(
    "foxglove.TextPrimitive",
    {
        "pose": _POSE,
        "billboard": _BOOL,
        "font_size": _NUM,
        "scale_invariant": _BOOL,
        "color": _COLOR,
        "text": _STR,
    },
)
_ENTITY = _obj(
    "foxglove.SceneEntity",
    {
        "timestamp": _TIME,
        "frame_id": _STR,
        "id": _STR,
        "lifetime": _DURATION,
        "frame_locked": _BOOL,
        "metadata": _array(_KV),
        "arrows": _array({"type": "object"}),
        "cubes": _array({"type": "object"}),
        "spheres": _array(_SPHERE),
        "cylinders": _array({"type": "object"}),
        "lines": _array(_LINE),
        "triangles": _array({"type": "object"}),
        "texts": _array(_TEXT),
        "models": _array({"type": "object"}),
    },
)
_DELETION = _obj(
    "foxglove.SceneEntityDeletion",
    {
        "timestamp": _TIME,
        "type": {
            "title": "foxglove.SceneEntityDeletionType",
            "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}],
        },
        "id": _STR,
    },
)

# -- Foxglove well-known schemas -----------------------------------------------------------

LOCATION_FIX = TopicSchema.from_dict(
    {
        **_obj(
            "foxglove.LocationFix",
            {
                "timestamp": _TIME,
                "frame_id": _STR,
                "latitude": _NUM,
                "longitude": _NUM,
                "altitude": _NUM,
                "position_covariance": {
                    "type": "array",
                    "items": _NUM,
                    "minItems": 9,
                    "maxItems": 9,
                },
                "position_covariance_type": {
                    "title": "foxglove.PositionCovarianceType",
                    "oneOf": [
                        {"title": "UNKNOWN", "const": 0},
                        {"title": "APPROXIMATED", "const": 1},
                        {"title": "DIAGONAL_KNOWN", "const": 2},
                        {"title": "KNOWN", "const": 3},
                    ],
                },
            },
        ),
        "description": "A navigation satellite fix (vehicle or target position on the map)",
    }
)

SCENE_UPDATE = TopicSchema.from_dict(
    {
        **_obj(
            "foxglove.SceneUpdate", {"deletions": _array(_DELETION), "entities": _array(_ENTITY)}
        ),
        "description": "Target and sweet-spot circle in the mission frame (x east, y north, z up)",
    }
)

POSE_IN_FRAME = TopicSchema.from_dict(
    {
        **_obj("foxglove.PoseInFrame", {"timestamp": _TIME, "frame_id": _STR, "pose": _POSE}),
        "description": "Vehicle pose in the mission frame (x east, y north, z up), heading "
        "along the horizontal velocity",
    }
)

LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

LOG = TopicSchema.from_dict(
    {
        **_obj(
            "foxglove.Log",
            {
                "timestamp": _TIME,
                "level": {
                    "title": "foxglove.LogLevel",
                    "oneOf": [{"title": k.upper(), "const": v} for k, v in LOG_LEVELS.items()],
                },
                "message": _STR,
                "name": _STR,
                "file": _STR,
                "line": {"type": "integer", "minimum": 0},
            },
        ),
        "description": "Flight event: mode change, failsafe, peer joined or left, ...",
    }
)

# -- project schemas -------------------------------------------------------------------------

VEHICLE_STATE = TopicSchema.from_dict(
    {
        **_obj(
            "nf.VehicleState",
            {
                "sysid": _INT,
                "t_s": _NUM,
                "north_m": _NUM,
                "east_m": _NUM,
                "down_m": _NUM,
                "vn_m_s": _NUM,
                "ve_m_s": _NUM,
                "vd_m_s": _NUM,
                "lat_deg": _NUM_OR_NULL,
                "lon_deg": _NUM_OR_NULL,
                "alt_m": _NUM_OR_NULL,
                "mode": _STR,
                "armed": _BOOL,
                "phase": _STR,
            },
        ),
        "description": "Vehicle state; position in the mission frame (NED about the mission "
        "origin), alt_m above mean sea level",
    }
)

TARGET_STATE = TopicSchema.from_dict(
    {
        **_obj(
            "nf.TargetState",
            {
                "t_s": _NUM,
                "north_m": _NUM,
                "east_m": _NUM,
                "radius_m": _NUM,
                "lat_deg": _NUM_OR_NULL,
                "lon_deg": _NUM_OR_NULL,
                "vn_m_s": _NUM,
                "ve_m_s": _NUM,
            },
        ),
        "description": "The target's ground truth (where it really is, in simulation) in "
        "the mission frame, its velocity, and the sweet-spot radius b2",
    }
)

RANGE = TopicSchema.from_dict(
    {
        **_obj(
            "nf.Range",
            {
                "sysid": _INT,
                "t_s": _NUM,
                "range_m": _NUM,
                "variance_m2": _NUM,
                "north_m": _NUM,
                "east_m": _NUM,
                "down_m": _NUM,
            },
        ),
        "description": "One slant-range measurement of the target by vehicle sysid: the "
        "range, the variance the sensor reports, and where the vehicle was (mission-frame "
        "NED) when it measured",
    }
)

TARGET_ESTIMATE = TopicSchema.from_dict(
    {
        **_obj(
            "nf.TargetEstimate",
            {
                "sysid": _INT,
                "t_s": _NUM,
                "north_m": _NUM,
                "east_m": _NUM,
                "vn_m_s": _NUM,
                "ve_m_s": _NUM,
                "cov_ne_m2": _vec(4),
            },
        ),
        "description": "A bridge's estimate of the target at t_s in the mission frame: "
        "position, velocity (0 for a fixed-target filter) and the 2x2 (north, east) "
        "position covariance, row-major [nn, ne, en, ee]",
    }
)

SETPOINT = TopicSchema.from_dict(
    {
        **_obj(
            "nf.VelocitySetpoint",
            {
                "sysid": _INT,
                "t_s": _NUM,
                "vn_m_s": _NUM,
                "ve_m_s": _NUM,
                "vd_m_s": _NUM,
                "yaw_rad": _NUM_OR_NULL,
                "yaw_rate_rad_s": _NUM_OR_NULL,
                "type_mask": _INT,
                "frame": _INT,
            },
        ),
        "description": "SET_POSITION_TARGET_LOCAL_NED as sent (velocities NED, m/s)",
    }
)

GUIDANCE = TopicSchema.from_dict(
    {
        **_obj(
            "nf.GuidanceStep",
            {
                "sysid": _INT,
                "t_s": _NUM,
                "own_ne_m": _vec(2),
                "neighbours_ne_m": _array(_vec(2)),
                "neighbour_ids": _array(_INT),
                "obstacles_ne_m": _array(_vec(2)),
                "obstacle_ids": _array(_INT),
                "target_ne_m": _vec(2),
                "vel_ne_m_s": _vec(2),
                "phi": _NUM,
                "grad_phi": _vec(2),
                "n_team": _INT,
                "spacing_chord_m": _NUM_OR_NULL,
                "goal_distance_m": _NUM_OR_NULL,
            },
        ),
        "description": "One nf_step: its inputs (own, neighbours, silent peers still "
        "avoided as obstacles, target) and outputs; "
        "spacing_chord_m is null for a lone vehicle (d_1 is infinite)",
    }
)

MAVLINK = TopicSchema.from_dict(
    {
        **_obj(
            "nf.MavlinkFrame",
            {
                "sysid": _INT,
                "t_s": _NUM,
                "direction": {"type": "string", "enum": ["in", "out"]},
                "msgid": _INT,
                "len": _INT,
                "data_b64": _STR,
            },
        ),
        "description": "Raw MAVLink bytes as received from (in) or sent to (out) the "
        "autopilot, base64; msgid of the first packet or -1",
    }
)

ALL = (
    LOCATION_FIX,
    SCENE_UPDATE,
    POSE_IN_FRAME,
    LOG,
    VEHICLE_STATE,
    TARGET_STATE,
    RANGE,
    TARGET_ESTIMATE,
    SETPOINT,
    GUIDANCE,
    MAVLINK,
)
