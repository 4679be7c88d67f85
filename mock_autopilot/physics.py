"""Vehicle dynamics: a planar velocity response with vertical motion, on simulated time.

State, in the vehicle's local NED frame about its own home (metres, m/s):

    p = (north_m, east_m, down_m),  v = (v_n, v_e, v_d)

Horizontal, with the commanded velocity ``u`` saturated at ``|u| <= v_max``:

    tau = 0 (default, the paper's single integrator):  v = u
    tau > 0 (first-order response):                     dv/dt = (u - v) / tau
    a vehicle model (``mock_autopilot.dynamics``, ``--dynamics px4-sih`` etc.): an
    acceleration limit and a slow second part, ``dynamics.advance_xy``

and vertically the first-order response with the same tau,

integrated exactly for piecewise-constant ``u``, so the result does not depend on how a
time interval is split into steps (``--speed`` independence). A constant wind ``w``
drifts the airborne vehicle: ``dp/dt = v + w``. Vertically the vehicle follows a
commanded climb/descent rate (saturated by the personality's limits); on the ground
everything is held at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mock_autopilot.dynamics import Dynamics, advance_xy_floats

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
    #: Internal state of a vehicle model (dynamics.XYState): its velocity reference and
    #: the slow part of the velocity (the fast part is v - slow).
    ref_n_m_s: float = 0.0
    ref_e_m_s: float = 0.0
    slow_n_m_s: float = 0.0
    slow_e_m_s: float = 0.0

    def rest(self) -> None:
        self.vn_m_s = self.ve_m_s = self.vd_m_s = 0.0
        self.ref_n_m_s = self.ref_e_m_s = self.slow_n_m_s = self.slow_e_m_s = 0.0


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
    model: Dynamics | None = None,
) -> None:
    """Advance ``state`` by ``dt_s`` seconds under ``cmd`` (in place).

    ``model`` (a vehicle model) takes the horizontal axes, and its ``tau_s`` the
    vertical; without one, ``tau_s`` applies to all three axes.
    """
    if dt_s <= 0.0:
        return
    un, ue = saturate_xy(cmd.vn_m_s, cmd.ve_m_s, cmd.v_max_xy_m_s)
    ud = min(max(cmd.vd_m_s, -cmd.v_max_up_m_s), cmd.v_max_down_m_s)
    if state.on_ground and ud >= 0.0:
        state.rest()
        state.down_m = 0.0
        return
    state.on_ground = False
    if model is not None:
        tau_s = model.tau_s
    if model is not None and not (math.isinf(model.accel_max_m_s2) and model.fast_gain == 1.0):
        _advance_model(state, model, (un, ue), ud, dt_s)
    elif tau_s > 0.0:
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
        state.rest()
        state.on_ground = True


def _advance_model(
    state: VehicleState, model: Dynamics, u_ne: tuple[float, float], ud: float, dt_s: float
) -> None:
    st = (state.ref_n_m_s, state.ref_e_m_s, state.vn_m_s - state.slow_n_m_s,
          state.ve_m_s - state.slow_e_m_s, state.slow_n_m_s, state.slow_e_m_s)  # fmt: skip
    (rn, re, fn, fe, sn, se), (dn, de) = advance_xy_floats(model, st, u_ne, dt_s)
    state.north_m += dn
    state.east_m += de
    state.vn_m_s, state.ve_m_s = fn + sn, fe + se
    state.ref_n_m_s, state.ref_e_m_s = rn, re
    state.slow_n_m_s, state.slow_e_m_s = sn, se
    if model.tau_s > 0.0:
        decay = math.exp(-dt_s / model.tau_s)
        v0 = state.vd_m_s
        state.vd_m_s = ud + (v0 - ud) * decay
        state.down_m += ud * dt_s + (v0 - ud) * model.tau_s * (1.0 - decay)
    else:
        state.vd_m_s = ud
        state.down_m += ud * dt_s


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
