"""Properties of the pure helpers (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
from hypothesis import given
from hypothesis import strategies as st

from bridge.frames import MissionFrame, yaw_towards_rad
from bridge.safety import altitude_hold_vz_m_s, limit_velocity

finite = st.floats(-1e6, 1e6, allow_nan=False)
anything = st.floats(allow_nan=True, allow_infinity=True)


@given(st.tuples(anything, anything, anything), st.floats(0.1, 50), st.floats(0.1, 10))
def test_limit_velocity_never_exceeds_limits(
    v: tuple[float, float, float], vh: float, vv: float
) -> None:
    out = limit_velocity(np.array(v, dtype=np.float64), vh, vv)
    assert np.all(np.isfinite(out))
    assert math.hypot(out[0], out[1]) <= vh * (1 + 1e-9)
    assert abs(out[2]) <= vv


@given(st.tuples(finite, finite, finite), st.floats(0.1, 50), st.floats(0.1, 10))
def test_limit_velocity_keeps_direction(
    v: tuple[float, float, float], vh: float, vv: float
) -> None:
    out = limit_velocity(np.array(v, dtype=np.float64), vh, vv)
    # Clamping scales the horizontal part: same direction, never reversed.
    assert out[0] * v[0] >= 0 and out[1] * v[1] >= 0


@given(st.floats(-100, 200), st.floats(1, 120))
def test_altitude_hold_points_at_the_altitude(alt: float, target: float) -> None:
    vz = altitude_hold_vz_m_s(alt, target, 0.5, 2.0)
    assert abs(vz) <= 2.0
    if alt < target - 1e-9:
        assert vz < 0  # NED: climb is negative down-velocity
    elif alt > target + 1e-9:
        assert vz > 0


@given(st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-100, 100))
def test_frame_round_trip(n: float, e: float, d: float) -> None:
    f = MissionFrame(47.397742, 8.545594, 488.0)
    lat, lon, alt = f.to_geodetic(n, e, d)
    back = f.to_ned_m(lat, lon, alt)
    assert np.allclose(back, [n, e, d], atol=1e-3)


@given(
    st.floats(-80, 80), st.floats(-180, 180), st.floats(-400, 9000),
    st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-300, 3000),
)  # fmt: skip
def test_frame_is_pymap3d_geodetic2ned(
    lat0: float, lon0: float, alt0: float, dlat: float, dlon: float, dalt: float
) -> None:
    # The frame caches its origin's ECEF position; the answer must stay pymap3d's own.
    f = MissionFrame(lat0, lon0, alt0)
    point = (lat0 + dlat, lon0 + dlon, alt0 + dalt)
    for _ in range(2):  # the second call uses the cached origin
        want = pymap3d.geodetic2ned(*point, lat0, lon0, alt0)
        assert np.allclose(f.to_ned_m(*point), want, rtol=0, atol=1e-6)


@given(st.floats(1, 500), st.floats(-math.pi, math.pi))
def test_yaw_faces_the_target(r: float, bearing: float) -> None:
    target = np.zeros(2)
    own = -r * np.array([math.cos(bearing), math.sin(bearing)])  # target lies at `bearing`
    yaw = yaw_towards_rad(own, target)
    assert math.isclose(math.cos(yaw), math.cos(bearing), abs_tol=1e-9)
    assert math.isclose(math.sin(yaw), math.sin(bearing), abs_tol=1e-9)
