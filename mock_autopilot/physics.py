"""Vehicle dynamics: a planar integrator with vertical motion, advanced on simulated time.

State, in the vehicle's local NED frame about its own home (metres, m/s):

    p = (north_m, east_m, down_m),  v = (v_n, v_e, v_d)

Horizontal, with the commanded velocity ``u`` saturated at ``|u| <= v_max``:

    tau = 0 (default, the paper's single integrator):  v = u
    tau > 0 (first-order response):                     dv/dt = (u - v) / tau

integrated exactly for piecewise-constant ``u``, so the result does not depend on how a
time interval is split into steps (``--speed`` independence). A constant wind ``w``
drifts the airborne vehicle: ``dp/dt = v + w``. Vertically the vehicle follows a
commanded climb/descent rate (saturated by the personality's limits); on the ground
everything is held at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Command", "VehicleState", "advance"]


@dataclass
class VehicleState:
    """Mutable true state (what a perfect estimator would report)."""

    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    vd_m_s: float = 0.0
    yaw_rad: float = 0.0
    on_ground: bool = True


@dataclass(frozen=True)
class Command:
    """What the flight logic asks of the airframe for the next interval."""

    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    vd_m_s: float = 0.0
    yaw_rad: float | None = None
    yaw_rate_rad_s: float = 0.0
    v_max_xy_m_s: float = 12.0
    v_max_up_m_s: float = 3.0
    v_max_down_m_s: float = 1.5


def saturate_xy(vn: float, ve: float, v_max: float) -> tuple[float, float]:
    """Scale (vn, ve) down to norm ``v_max`` if it is longer (direction kept)."""
    speed = math.hypot(vn, ve)
    if speed <= v_max or speed == 0.0:
        return vn, ve
    k = v_max / speed
    return vn * k, ve * k


def advance(
    state: VehicleState,
    cmd: Command,
    dt_s: float,
    *,
    tau_s: float = 0.0,
    wind_ne_m_s: tuple[float, float] = (0.0, 0.0),
) -> None:
    """Advance ``state`` by ``dt_s`` seconds under ``cmd`` (in place)."""
    if dt_s <= 0.0:
        return
    un, ue = saturate_xy(cmd.vn_m_s, cmd.ve_m_s, cmd.v_max_xy_m_s)
    ud = min(max(cmd.vd_m_s, -cmd.v_max_up_m_s), cmd.v_max_down_m_s)
    if state.on_ground and ud >= 0.0:
        state.vn_m_s = state.ve_m_s = state.vd_m_s = 0.0
        state.down_m = 0.0
        return
    state.on_ground = False
    if tau_s > 0.0:
        # Exact solution of dv/dt = (u - v)/tau over dt for constant u:
        # v(dt) = u + (v0 - u) e^{-dt/tau};  p(dt) = p0 + u dt + (v0 - u) tau (1 - e^{-dt/tau})
        decay = math.exp(-dt_s / tau_s)
        gain = tau_s * (1.0 - decay)
        for axis, u in (("n", un), ("e", ue), ("d", ud)):
            v0 = getattr(state, f"v{axis}_m_s")
            setattr(state, f"v{axis}_m_s", u + (v0 - u) * decay)
            pos_name = {"n": "north_m", "e": "east_m", "d": "down_m"}[axis]
            setattr(state, pos_name, getattr(state, pos_name) + u * dt_s + (v0 - u) * gain)
    else:
        state.vn_m_s, state.ve_m_s, state.vd_m_s = un, ue, ud
        state.north_m += un * dt_s
        state.east_m += ue * dt_s
        state.down_m += ud * dt_s
    state.north_m += wind_ne_m_s[0] * dt_s
    state.east_m += wind_ne_m_s[1] * dt_s
    if cmd.yaw_rad is not None:
        state.yaw_rad = cmd.yaw_rad
    else:
        state.yaw_rad = _wrap(state.yaw_rad + cmd.yaw_rate_rad_s * dt_s)
    if state.down_m >= 0.0:
        # Touched the ground (landing or a descent command at low altitude).
        state.down_m = 0.0
        state.vn_m_s = state.ve_m_s = state.vd_m_s = 0.0
        state.on_ground = True


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
