"""Horizontal velocity-response models of a multirotor, shared by the mock and the batch.

One source of truth: ``mock-autopilot --dynamics NAME`` and ``nf-sitl sweep --dynamics
NAME`` both take ``PRESETS[NAME]`` and advance it with ``advance_xy``. Pure numpy, no
clock: time steps are arguments.

Model (per vehicle, horizontal NED, arrays of shape (..., 2)). The commanded velocity
``u`` (already saturated at the speed limit) drives a reference ``r`` through an
acceleration limit, and the vehicle's velocity ``v = f + s`` follows ``r`` in two parts:

    dr/dt = a_max (u - r)/|u - r|      until r = u        (a_max = inf: r = u at once)
    df/dt = (g r - f) / tau            (tau = 0: f = g r)
    ds/dt = ((1 - g) r - s) / tau_slow (g = 1: s = 0)
    dp/dt = v = f + s

``g`` < 1 with a long ``tau_slow`` is what the firmware shows: drag makes the velocity
settle short of the command at once, and the velocity controller's integrator closes
the rest slowly (PX4 SIH: 1.9 m/s after 1 s, 2.5 after 5 s of a 3 m/s step). The
integrator preset (a_max = inf, tau = 0, g = 1) is the paper's q' = u.

For a constant ``u`` over a step every part has a closed form (``r`` is a ramp, then
constant; a first-order lag of a ramp is exact), so ``advance_xy`` is exact for any step
length and any split of a step into pieces: the mock's results do not depend on
``--speed``, and the batch's do not depend on ``--dt`` except through how often the
guidance is re-evaluated.

Reported-position noise: white Gaussian ``pos_noise_m`` per axis per report (the mock
draws it in ``telemetry.position_noise``), plus a slow wander ``wander_m`` with
correlation time ``wander_tau_s``: the estimator's position walking away from the truth
(measured at hover: the reported position moves by decimetres to metres while the
reported velocity stays near zero). ``wander_ne`` is a pure function of (seed, instance,
time), a sum of ``WANDER_TERMS`` sinusoids with random phases and frequencies drawn from
the Gaussian spectrum of the smooth autocorrelation exp(-dt^2 / (2 wander_tau_s^2)),
per axis: a stationary Gaussian process of standard deviation ``wander_m``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "PRESETS",
    "Dynamics",
    "Wander",
    "XYState",
    "advance_xy",
    "advance_xy_floats",
    "preset",
    "wander_ne",
]

Array = NDArray[np.float64]
WANDER_TERMS = 24


@dataclass(frozen=True)
class Dynamics:
    """Parameters of one vehicle model (see the module docstring for the equations)."""

    name: str
    accel_max_m_s2: float = math.inf
    tau_s: float = 0.0
    fast_gain: float = 1.0
    tau_slow_s: float = 0.0
    pos_noise_m: float = 0.0
    wander_m: float = 0.0
    wander_tau_s: float = 10.0
    source: str = ""

    def __post_init__(self) -> None:
        from bridge.errors import ConfigError

        if not (self.accel_max_m_s2 > 0.0):
            raise ConfigError("accel_max_m_s2", self.accel_max_m_s2, "must be > 0 (inf = none)")
        for name in ("tau_s", "tau_slow_s", "pos_noise_m", "wander_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(name, value, "must be a finite number >= 0")
        if not 0.0 < self.fast_gain <= 1.0:
            raise ConfigError("fast_gain", self.fast_gain, "must be in (0, 1]")
        if self.fast_gain < 1.0 and self.tau_slow_s <= 0.0:
            raise ConfigError("tau_slow_s", self.tau_slow_s, "must be > 0 when fast_gain < 1")
        if not (math.isfinite(self.wander_tau_s) and self.wander_tau_s > 0.0):
            raise ConfigError("wander_tau_s", self.wander_tau_s, "must be > 0")

    @property
    def instant(self) -> bool:
        """True for the paper's integrator: the velocity is the command, v = u."""
        return math.isinf(self.accel_max_m_s2) and self.tau_s == 0.0 and self.fast_gain == 1.0

    def with_overrides(
        self, tau_s: float | None = None, pos_noise_m: float | None = None
    ) -> Dynamics:
        """The preset with the mock's explicit ``--tau-s`` / ``--pos-noise-m`` applied."""
        out = self
        if tau_s is not None:
            out = replace(out, tau_s=tau_s)
        if pos_noise_m is not None:
            out = replace(out, pos_noise_m=pos_noise_m)
        return out


#: Fitted by ``python -m sitl.calibration fit NAME`` to the traces in docs/calibration/
#: (docs/mock_autopilot.md, "Calibration"; rounded). The wander is fitted to the
#: structure function of a 175 s hover (docs/calibration/px4-sih-long-hover.json).
PRESETS: dict[str, Dynamics] = {
    "integrator": Dynamics("integrator", source="the paper's single integrator q' = u"),
    "px4-sih": Dynamics(
        "px4-sih",
        accel_max_m_s2=13.2,
        tau_s=0.46,
        fast_gain=0.70,
        tau_slow_s=7.1,
        pos_noise_m=0.007,
        wander_m=1.4,
        wander_tau_s=7.4,
        source="docs/calibration/px4-sih.json (PX4 v1.16.0 SIH, OFFBOARD velocity setpoints)",
    ),
    "arducopter-sitl": Dynamics(
        "arducopter-sitl",
        accel_max_m_s2=2.85,
        tau_s=0.47,
        source="docs/calibration/arducopter-sitl.json (ArduCopter 4.7.0-dev SITL, GUIDED)",
    ),
}


def preset(name: str) -> Dynamics:
    """``PRESETS[name]``, or a ConfigError naming the choices."""
    from bridge.errors import ConfigError

    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(
            "dynamics", name, "unknown vehicle model", f"use one of {', '.join(PRESETS)}"
        ) from None


@dataclass
class XYState:
    """Horizontal model state, arrays of shape (..., 2): reference, fast and slow parts."""

    ref: Array
    fast: Array
    slow: Array

    @classmethod
    def at_rest(cls, shape: tuple[int, ...] = ()) -> XYState:
        z = np.zeros((*shape, 2))
        return cls(z.copy(), z.copy(), z.copy())

    @classmethod
    def steady(cls, model: Dynamics, vel: Array) -> XYState:
        """Flying steadily at ``vel`` (..., 2): every part at its equilibrium."""
        v = np.asarray(vel, dtype=np.float64)
        return cls(v.copy(), model.fast_gain * v, (1.0 - model.fast_gain) * v)

    @property
    def vel(self) -> Array:
        return self.fast + self.slow


class _Ops:
    """The few functions the model's closed form needs, for floats or for arrays: one
    implementation of the equations serves the mock (one vehicle, floats, fast) and the
    batch (arrays over runs and vehicles)."""

    def __init__(self, exp: Any, sqrt: Any, minimum: Any, where: Any, div0: Any) -> None:
        self.exp, self.sqrt, self.minimum, self.where, self.div0 = exp, sqrt, minimum, where, div0


def _div0_array(a: Array, b: Array) -> Array:
    return np.divide(a, b, out=np.zeros_like(a), where=b > 0.0)


_FLOAT = _Ops(
    math.exp, math.sqrt, min, lambda c, a, b: a if c else b, lambda a, b: a / b if b > 0.0 else 0.0
)
_ARRAY = _Ops(np.exp, np.sqrt, np.minimum, np.where, _div0_array)


def _lag(ops: _Ops, x0: Any, c0: Any, slope: Any, t: Any, tau: float) -> tuple[Any, Any]:
    """dx/dt = (c0 + slope t - x)/tau over [0, t]: (x(t), integral of x). tau = 0: x = c."""
    if tau == 0.0:
        return c0 + slope * t, c0 * t + 0.5 * slope * t * t
    decay = ops.exp(-t / tau)
    offset = x0 - c0 + slope * tau
    x = c0 + slope * (t - tau) + offset * decay
    integral = c0 * t + slope * (0.5 * t * t - tau * t) + offset * tau * (1.0 - decay)
    return x, integral


def _step(
    ops: _Ops, m: Dynamics, st: tuple[Any, ...], u: tuple[Any, Any], dt: float
) -> tuple[Any, ...]:
    """The closed form, per component. ``st`` = (ref, fast, slow) as (n, e) pairs,
    flattened to 6; returns the new 6 and the displacement (dn, de)."""
    rn, re, fn, fe, sn, se = st
    un, ue = u
    g = m.fast_gain
    if math.isinf(m.accel_max_m_s2):
        ramp = 0.0 * un
        dn = de = 0.0 * un
        rn, re = un, ue
    else:
        en, ee = un - rn, ue - re
        dist = ops.sqrt(en * en + ee * ee)
        ramp = ops.minimum(dt + 0.0 * dist, dist / m.accel_max_m_s2)
        dn = m.accel_max_m_s2 * ops.div0(en, dist)
        de = m.accel_max_m_s2 * ops.div0(ee, dist)
    rest = dt - ramp
    out = []
    disp = [0.0 * un, 0.0 * ue]
    arrived = ramp < dt
    for axis, (r0, d, f, sl, uu) in enumerate(((rn, dn, fn, sn, un), (re, de, fe, se, ue))):
        # Phase 1: the reference ramps towards u for ``ramp``; phase 2: it is constant.
        f1, if1 = _lag(ops, f, g * r0, g * d, ramp, m.tau_s)
        r1 = ops.where(arrived, uu, r0 + d * ramp)
        f2, if2 = _lag(ops, f1, g * r1, 0.0, rest, m.tau_s)
        if g < 1.0:
            h = 1.0 - g
            s1, is1 = _lag(ops, sl, h * r0, h * d, ramp, m.tau_slow_s)
            s2, is2 = _lag(ops, s1, h * r1, 0.0, rest, m.tau_slow_s)
        else:
            s2, is1, is2 = sl, 0.0, 0.0
        out.append((r1, f2, s2))
        disp[axis] = if1 + if2 + is1 + is2
    (rn1, fn1, sn1), (re1, fe1, se1) = out
    return (rn1, re1, fn1, fe1, sn1, se1), (disp[0], disp[1])


def advance_xy(model: Dynamics, st: XYState, u: Array, dt_s: float) -> tuple[XYState, Array]:
    """Advance ``st`` by ``dt_s`` under the constant command ``u`` (..., 2).

    Returns the new state and the displacement (..., 2) over the step; exact (closed
    form) for any ``dt_s``.
    """
    u = np.asarray(u, dtype=np.float64)
    flat = (st.ref[..., 0], st.ref[..., 1], st.fast[..., 0], st.fast[..., 1],
            st.slow[..., 0], st.slow[..., 1])  # fmt: skip
    new, (dn, de) = _step(_ARRAY, model, flat, (u[..., 0], u[..., 1]), float(dt_s))
    full = u.shape
    pair = [np.broadcast_to(np.asarray(x, dtype=np.float64), full[:-1]) for x in new]
    ref = np.stack(pair[0:2], axis=-1)
    fast = np.stack(pair[2:4], axis=-1)
    slow = np.stack(pair[4:6], axis=-1)
    disp = np.stack([np.broadcast_to(dn, full[:-1]), np.broadcast_to(de, full[:-1])], axis=-1)
    return XYState(ref, fast, slow), disp


def advance_xy_floats(
    model: Dynamics, st: tuple[float, ...], u_ne: tuple[float, float], dt_s: float
) -> tuple[tuple[float, ...], tuple[float, float]]:
    """``advance_xy`` for one vehicle in plain floats (the mock: about 20x faster than
    numpy on arrays of two). ``st`` = (ref_n, ref_e, fast_n, fast_e, slow_n, slow_e)."""
    new, disp = _step(_FLOAT, model, st, u_ne, dt_s)
    return tuple(float(x) for x in new), (float(disp[0]), float(disp[1]))


def wander_ne(model: Dynamics, seed: int, instance: Array | int, t_s: float) -> Array:
    """The estimator's slow position wander (..., 2) in metres at time ``t_s``.

    A pure function of (seed, instance, t): the same at any speed factor or tick pattern.
    Zero when ``model.wander_m`` is 0. ``instance`` may be an array (shape S): the result
    is then (*S, 2).
    """
    amp = model.wander_m * math.sqrt(2.0 / WANDER_TERMS)
    if isinstance(instance, int):
        if model.wander_m == 0.0:
            return np.zeros(2)
        om, ph = _one_wander(int(seed), instance, model.wander_tau_s)
        return amp * np.cos(om * t_s + ph).sum(axis=-1)
    inst = np.asarray(instance, dtype=np.int64)
    if model.wander_m == 0.0:
        return np.zeros((*inst.shape, 2))
    omega, phase = _wander_terms(seed, inst, model.wander_tau_s)
    return amp * np.sum(np.cos(omega * t_s + phase), axis=-1)


class Wander:
    """``wander_ne`` of many runs and vehicles at once: vehicle ``i`` of the run with
    seed ``s`` wanders as the mock's instance ``i`` with ``--seed s`` does."""

    def __init__(self, model: Dynamics, seeds: Sequence[int], vehicles: int) -> None:
        terms = [[_one_wander(int(s), i, model.wander_tau_s) for i in range(vehicles)]
                 for s in seeds]  # fmt: skip
        self.omega = np.array([[t[0] for t in row] for row in terms]).reshape(
            len(seeds), vehicles, 2, WANDER_TERMS
        )
        self.phase = np.array([[t[1] for t in row] for row in terms]).reshape(self.omega.shape)
        self.amp = model.wander_m * math.sqrt(2.0 / WANDER_TERMS)

    def at(self, t_s: float) -> Array:
        """(R, N, 2) wander in metres at time ``t_s``."""
        return self.amp * np.sum(np.cos(self.omega * t_s + self.phase), axis=-1)


def _wander_terms(seed: int, inst: NDArray[np.int64], tau_s: float) -> tuple[Array, Array]:
    """Frequencies and phases (*S, 2, WANDER_TERMS) of each (instance, axis)."""
    terms = [_one_wander(int(seed), int(i), tau_s) for i in inst.reshape(-1)]
    om = np.stack([t[0] for t in terms]) if terms else np.empty((0, 2, WANDER_TERMS))
    ph = np.stack([t[1] for t in terms]) if terms else np.empty((0, 2, WANDER_TERMS))
    return om.reshape(*inst.shape, 2, WANDER_TERMS), ph.reshape(*inst.shape, 2, WANDER_TERMS)


@lru_cache(maxsize=1024)
def _one_wander(seed: int, instance: int, tau_s: float) -> tuple[Array, Array]:
    rng = np.random.default_rng([seed & 0xFFFFFFFF, instance & 0xFFFFFFFF, 0x77A4])
    # Random-phase spectral sum: frequencies drawn from the (normalised) spectrum,
    # here that of exp(-dt^2 / (2 tau^2)), a normal density of standard deviation 1/tau.
    omega = rng.normal(0.0, 1.0 / tau_s, size=(2, WANDER_TERMS))
    phase = rng.uniform(0.0, 2.0 * math.pi, size=(2, WANDER_TERMS))
    return omega, phase
