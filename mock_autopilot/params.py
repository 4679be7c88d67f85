"""Parameter store and the PARAM_VALUE wire encoding.

PARAM_VALUE/PARAM_SET carry every value in a float32 field. Integers are encoded either
*bytewise* (the int32's four bytes reinterpreted as a float, as PX4 does and announces
with MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE) or by a *C cast* (``(float)value``,
as ArduPilot does, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).
"""

from __future__ import annotations

import math
import struct

from mock_autopilot.personality import ParamSpec

__all__ = ["ParamStore", "decode_param", "encode_param"]


def encode_param(value: float, spec: ParamSpec, bytewise: bool) -> float:
    """The float32 that goes in PARAM_VALUE.param_value for ``value`` of ``spec``."""
    if not spec.is_int:
        return float(value)
    if bytewise:
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(int(value))


def decode_param(wire: float, spec: ParamSpec, bytewise: bool) -> float | None:
    """The value a PARAM_SET's float32 means; ``None`` if not a usable number."""
    if spec.is_int:
        if bytewise:
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        if not math.isfinite(wire) or wire != int(wire):
            return None
        return float(int(wire))
    if not math.isfinite(wire):
        return None
    return float(wire)


class ParamStore:
    """Current values of one vehicle's parameters, in table order (the index order)."""

    def __init__(self, specs: tuple[ParamSpec, ...], overrides: dict[str, float] | None = None):
        self.specs = specs
        self._index = {s.name: i for i, s in enumerate(specs)}
        self.values: dict[str, float] = {s.name: float(s.default) for s in specs}
        for name, value in (overrides or {}).items():
            if name not in self.values:
                raise KeyError(name)
            self.values[name] = float(value)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __contains__(self, name: object) -> bool:
        return name in self.values

    def __len__(self) -> int:
        return len(self.specs)

    def index(self, name: str) -> int:
        return self._index[name]

    def spec(self, name: str) -> ParamSpec:
        return self.specs[self._index[name]]

    def set(self, name: str, value: float) -> None:
        self.values[name] = float(value)
