"""``nf-sitl vanish``: what the team does when one member falls silent.

A vehicle whose bridge dies does not leave the sky: the autopilot's offboard-loss
failsafe holds it where it was. Its peers stop hearing it, drop it from the team after
the peer timeout and re-space for N - 1. This experiment asks whether they then fly into
it. Vehicle 0 goes silent and stops at ``vanish_at_s``; the others carry on with the law
for a team of N - 1 under one of two policies:

- ``forget``: the silent vehicle is dropped altogether (what the bridge did first);
- ``avoid``: it stays in the collision term at its last position but out of the spacing
  term (``nf_step(..., obstacles_ne_m=...)``, what the bridge does now).

Same starts as ``nf-sitl sweep`` (``seeded_start``); single integrators, forward Euler,
vectorised over runs. By default the silent vehicle is stopped at once and avoided where
it stopped; in flight it is last heard up to the peer timeout before the others drop it,
and they keep avoiding it until then.

A real vehicle whose bridge stops flies its last setpoint until the firmware's offboard
timeout (PX4 COM_OF_LOSS_T, 1 s; ArduPilot GUID_TIMEOUT, 3 s). ``coast_s`` makes the
silent vehicle fly on at its last velocity for that long before it stops; the others then
avoid not where it is but where it may be: the path its last report and velocity give,
for at most ``carry_s``, as points every ``bridge.peers.OBSTACLE_STEP_M`` from the last
report on (0: the last report alone, the bridge's first design; the bridge now:
``bridge.peers.COAST_MAX_S``). ``carry_point`` avoids only the far end of that path (its
report carried forward, as the team carries a member), to measure that model too.
``member_s`` (the bridge's peer timeout) keeps the silent vehicle a team member for that
long first, at its last report carried forward by at most
``bridge.peers.EXTRAPOLATE_MAX_S``, as the bridge does before it drops a peer.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray
from rich.console import Console
from rich.table import Table

from bridge.errors import ConfigError
from bridge.guidance import MissionConfig
from bridge.guidance.fisher import eta_d
from bridge.guidance.metrics import (
    convergence_time_s,
    min_pair_distance_m,
    mission_met,
    radial_error,
    spacing_error_deg,
)
from bridge.guidance.nf import command, field, team_velocity
from bridge.guidance.shaping import CommandShaper
from bridge.peers import EXTRAPOLATE_MAX_S, OBSTACLE_STEP_M
from sitl.batch import parse_counts, parse_seeds, seeded_start
from sitl.sweep import add_batch_arguments

Array = NDArray[np.float64]
POLICIES = ("forget", "avoid")


@dataclass(frozen=True)
class VanishRun:
    """One run. Distances are over the whole run; the rest's metrics at its end."""

    seed: int
    n: int
    vanish_at_s: float
    policy: str
    min_distance_to_silent_m: float  # from any other vehicle, after it fell silent
    min_distance_m: float  # any pair, whole run
    collided: bool  # some pair closer than delta_1 at some step
    rest_eta_d: float
    rest_radial_error: float
    rest_spacing_error_deg: float
    rest_t_conv_s: float | None  # time after the vanishing until the rest converged
    success: bool  # the rest converged (guidance.md criteria) and nobody collided

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def simulate_vanish(
    n: int,
    seeds: Sequence[int],
    cfg: MissionConfig,
    vanish_at_s: float,
    policy: str,
    duration_s: float = 400.0,
    dt_s: float = 0.05,
    coast_s: float = 0.0,
    carry_s: float = 0.0,
    carry_point: bool = False,
    member_s: float = 0.0,
) -> list[VanishRun]:
    """Fly every seed with vehicle 0 falling silent at ``vanish_at_s``; see module doc."""
    if policy not in POLICIES:
        raise ConfigError("policy", policy, f"unknown; choose one of {', '.join(POLICIES)}")
    if n < 2:
        raise ConfigError("vehicles", n, "needs at least 2 (one falls silent)")
    if not 0.0 <= vanish_at_s < duration_s:
        raise ConfigError("at", vanish_at_s, f"must be in [0, duration {duration_s:g} s)")
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise ConfigError("dt", dt_s, "must be a positive number of seconds")
    for name, value in (("coast", coast_s), ("carry", carry_s), ("peer-timeout", member_s)):
        if not (value >= 0 and math.isfinite(value)):
            raise ConfigError(name, value, "must be a number of seconds >= 0")
    cfg.check_team(n)
    q0 = np.stack([seeded_start(s, n, cfg) for s in seeds])
    runs = q0.shape[0]
    tgt = np.zeros((runs, 2))
    steps = round(duration_s / dt_s)
    k_vanish = round(vanish_at_s / dt_s)
    # Rows: the N - 1 vehicles still flying (1..N-1); columns: every vehicle.
    valid = ~np.eye(n, dtype=bool)[1:]
    team = valid.copy()
    team[:, 0] = False
    seen = valid if policy == "avoid" else team
    q = q0.copy()
    d_silent = np.full(runs, math.inf)
    d_min = np.full(runs, math.inf)
    eta_rest = np.empty((runs, steps - k_vanish + 1))
    rad_rest = np.empty_like(eta_rest)
    shaper = CommandShaper(cfg) if cfg.law == "shaped" else None
    # The points the others avoid the silent vehicle at: fractions of its carried path.
    m = (
        1
        if carry_s == 0 or carry_point
        else math.ceil(cfg.max_speed_m_s * carry_s / OBSTACLE_STEP_M) + 1
    )
    frac = np.ones(1) if carry_point else np.linspace(0.0, 1.0, m)
    seen_pts = np.concatenate([np.repeat(seen[:, :1], m, axis=1), seen[:, 1:]], axis=1)
    team_pts = np.concatenate([np.repeat(team[:, :1], m, axis=1), team[:, 1:]], axis=1)
    v_last = np.zeros((runs, 2))  # the silent vehicle's velocity when it fell silent
    q_last = q0[:, 0].copy()  # and its position: its last report
    for k in range(steps + 1):
        d_min = np.minimum(d_min, min_pair_distance_m(q))
        if k >= k_vanish:
            rest = q[:, 1:]
            d = np.linalg.norm(rest - q[:, :1], axis=-1).min(axis=-1)
            d_silent = np.minimum(d_silent, d)
            eta_rest[:, k - k_vanish] = eta_d(rest, tgt, cfg)
            rad_rest[:, k - k_vanish] = radial_error(rest, tgt, cfg)
        if k == steps:
            break
        if k < k_vanish:
            v = team_velocity(q, tgt, cfg)
            if shaper is not None:
                v = shaper.step_team(v, q, dt_s)
        else:
            silent_s = (k - k_vanish) * dt_s
            if silent_s < member_s:
                # Not yet timed out: still a member, carried forward as the bridge does.
                believed = q.copy()
                believed[:, 0] = q_last + v_last * min(silent_s, EXTRAPOLATE_MAX_S)
                mask, spacing, n_team = valid, valid, n
            else:
                carried = v_last * min(silent_s, carry_s)
                path = q_last[:, None] + frac[None, :, None] * carried[:, None]  # (runs, m, 2)
                believed = np.concatenate([path, q[:, 1:]], axis=1)  # silent first
                mask, spacing, n_team = seen_pts, team_pts, n - 1
            others = np.broadcast_to(believed[:, None], (runs, n - 1, *believed.shape[1:]))
            f = field(q[:, 1:], others, mask, tgt[:, None], n_team, cfg, spacing=spacing)
            v = np.zeros_like(q)
            if silent_s < coast_s:  # flies its last setpoint until the firmware stops it
                v[:, 0] = v_last
            v[:, 1:] = command(f, q[:, 1:], tgt[:, None], n_team, cfg)
            if shaper is not None:
                last = shaper.last
                flying = CommandShaper(cfg, None if last is None else last[:, 1:])
                v[:, 1:] = flying.step(v[:, 1:], q[:, 1:], others, mask, dt_s)
                shaper.last = v.copy()
        if k == k_vanish - 1:
            v_last, q_last = v[:, 0].copy(), q[:, 0] + dt_s * v[:, 0]
        q = q + dt_s * v
    t_rest: Array = np.arange(steps - k_vanish + 1, dtype=np.float64) * dt_s
    out = []
    for r, seed in enumerate(seeds):
        rest = q[r, 1:]
        eta_end = float(eta_rest[r, -1])
        rad_end = float(rad_rest[r, -1])
        sp_end = float(spacing_error_deg(rest, np.zeros(2)))
        collided = bool(d_min[r] < cfg.collision_radius_m)
        ok = mission_met(eta_end, rad_end, sp_end, collided=collided)
        out.append(
            VanishRun(
                seed=int(seed),
                n=n,
                vanish_at_s=vanish_at_s,
                policy=policy,
                min_distance_to_silent_m=float(d_silent[r]),
                min_distance_m=float(d_min[r]),
                collided=collided,
                rest_eta_d=eta_end,
                rest_radial_error=rad_end,
                rest_spacing_error_deg=sp_end,
                rest_t_conv_s=convergence_time_s(t_rest, eta_rest[r], rad_rest[r]),
                success=bool(ok),
            )
        )
    return out


def summary_row(runs: list[VanishRun]) -> dict[str, Any]:
    """Aggregate of one (N, vanish time, policy) batch."""
    first = runs[0]
    conv = [r.rest_t_conv_s for r in runs if r.rest_t_conv_s is not None]
    return {
        "n": first.n,
        "vanish_at_s": first.vanish_at_s,
        "policy": first.policy,
        "runs": len(runs),
        "collided": sum(r.collided for r in runs),
        "success": sum(r.success for r in runs),
        "min_distance_to_silent_m": min(r.min_distance_to_silent_m for r in runs),
        "min_distance_m": min(r.min_distance_m for r in runs),
        "spacing_error_deg_max": max(r.rest_spacing_error_deg for r in runs),
        "t_conv_s_median": float(np.median(conv)) if conv else math.nan,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_batch_arguments(p, duration_s=400.0)
    p.add_argument(
        "--at",
        default="0,20,150",
        help="comma list of times (s) at which vehicle 0 falls silent: 0 = from the start, "
        "20 = on the way in, 150 = after convergence (default 0,20,150)",
    )
    p.add_argument(
        "--policy",
        default="forget,avoid",
        help="comma list: forget (drop the silent vehicle) and/or avoid (keep it as an "
        "obstacle, the bridge's behaviour); default both",
    )
    p.add_argument(
        "--coast",
        type=float,
        default=0.0,
        metavar="S",
        help="the silent vehicle flies on at its last velocity for S s before it stops, as "
        "a real one does until its firmware's offboard timeout (PX4 1, ArduPilot 3); "
        "default 0: it stops at once",
    )
    p.add_argument(
        "--carry",
        type=float,
        default=0.0,
        metavar="S",
        help="the others avoid the path its last report and velocity give for at most S s, "
        "a point every 2 m (the bridge: 3); default 0: its last report alone",
    )
    p.add_argument(
        "--peer-timeout",
        type=float,
        default=0.0,
        metavar="S",
        help="keep the silent vehicle a member for S s first, carried forward as the bridge "
        "carries a peer (the bridge: 2); default 0: an obstacle at once",
    )
    p.add_argument(
        "--carry-point",
        action="store_true",
        help="with --carry: avoid only the far end of that path (the report carried forward)",
    )


def _times(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError("at", text, "must be a comma list of seconds", "e.g. 0,20,150") from None
    if not values:
        raise ConfigError("at", text, "is empty", "e.g. 0,20,150")
    return values


def run(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    counts = parse_counts(args.vehicles)
    seeds = parse_seeds(args.seeds)
    times = _times(args.at)
    policies = [p.strip() for p in args.policy.split(",") if p.strip()]
    cfg = MissionConfig()
    rows = []
    for n in counts:
        for t in times:
            for policy in policies:
                runs = simulate_vanish(
                    n,
                    seeds,
                    cfg,
                    t,
                    policy,
                    args.duration,
                    args.dt,
                    args.coast,
                    args.carry,
                    args.carry_point,
                    args.peer_timeout,
                )
                if args.json:
                    for one in runs:
                        out.write(json.dumps(one.as_dict()) + "\n")
                    out.flush()
                rows.append(summary_row(runs))
    if not args.json:
        table = Table(title="nf-sitl vanish: vehicle 0 falls silent and holds")
        for col in ("N", "silent at s", "policy", "collided", "success",
                    "closest to silent m", "closest pair m", "spacing err max deg",
                    "rest T_conv med s"):  # fmt: skip
            table.add_column(col, justify="right")
        for r in rows:
            table.add_row(
                str(r["n"]), f"{r['vanish_at_s']:g}", r["policy"],
                f"{r['collided']}/{r['runs']}", f"{r['success']}/{r['runs']}",
                f"{r['min_distance_to_silent_m']:.2f}", f"{r['min_distance_m']:.2f}",
                f"{r['spacing_error_deg_max']:.2f}", f"{r['t_conv_s_median']:.1f}",
            )  # fmt: skip
        Console(file=out, width=160).print(table)
    return 0
