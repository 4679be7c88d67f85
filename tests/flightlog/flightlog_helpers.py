"""Shared builders for the flight-log tests (synthetic flights with known geometry)."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np

from bridge.flightlog import FlightLogWriter

START_NS = 1_765_000_000_000_000_000
TARGET_NE = (30.0, -20.0)
MISSION = {
    "n": 5,
    "radius_m": 50.0,
    "collision_radius_m": 5.0,
    "max_speed_m_s": 5.0,
    "origin_lat_deg": 47.397742,
    "origin_lon_deg": 8.545594,
    "origin_alt_m": 488.0,
    "target_north_m": TARGET_NE[0],
    "target_east_m": TARGET_NE[1],
    "personality": "px4",
}


def circle_positions(bearings_deg: Sequence[float], radii_m: Sequence[float]) -> np.ndarray:
    """(N, 2) north/east of vehicles at bearings/ranges about TARGET_NE."""
    b = np.radians(np.asarray(bearings_deg, dtype=float))
    r = np.asarray(radii_m, dtype=float)
    return np.stack([TARGET_NE[0] + r * np.cos(b), TARGET_NE[1] + r * np.sin(b)], axis=-1)


def static_flight(
    out: str | Path | IO[bytes],
    q_ne_m: np.ndarray,
    *,
    duration_s: float = 10.0,
    rate_hz: float = 10.0,
    sysids: Sequence[int] | None = None,
    mission: dict | None = None,
    time_offset_s: Sequence[float] | None = None,
) -> None:
    """A log whose vehicles hold the positions q (N, 2) for duration_s, each vehicle's
    samples shifted by time_offset_s[i] (so time bases differ)."""
    n = q_ne_m.shape[0]
    ids = list(sysids) if sysids is not None else list(range(1, n + 1))
    offsets = list(time_offset_s) if time_offset_s is not None else [0.0] * n
    m = dict(MISSION, n=n) if mission is None else dict(mission)
    with FlightLogWriter(out, m, START_NS) as log:
        steps = round(duration_s * rate_hz) + 1
        for k in range(steps):
            t = k / rate_hz
            log.target(t, TARGET_NE[0], TARGET_NE[1], m["radius_m"])
            for j, sysid in enumerate(ids):
                log.vehicle_state(
                    sysid,
                    t + offsets[j],
                    north_m=float(q_ne_m[j, 0]),
                    east_m=float(q_ne_m[j, 1]),
                    down_m=-20.0,
                )


def static_flight_bytes(q_ne_m: np.ndarray, **kw: object) -> bytes:
    buf = io.BytesIO()
    static_flight(buf, q_ne_m, **kw)  # type: ignore[arg-type]
    return buf.getvalue()


def eta_d_equal_alpha(bearings_deg: Sequence[float]) -> float:
    """eta_D = 1 - |sum exp(2 j beta)|^2 / N^2 for equal alphas (all on the circle)."""
    z = sum(
        complex(math.cos(2 * math.radians(b)), math.sin(2 * math.radians(b))) for b in bearings_deg
    )
    return 1.0 - abs(z) ** 2 / len(bearings_deg) ** 2
