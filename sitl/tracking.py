"""The batch side of range-only tracking: a target the team must estimate.

``EstimateSpec`` is what ``nf-sitl sweep --estimate`` configures; ``simulate(...,
tracking=spec)`` (``sitl.batch``) then runs, for every seed at once:

- truth: x(0) drawn from the prior N(mean, sigma^2 I) with the seed's own generator; a
  moving target keeps its speed and turns at a constant rate (heading random per seed
  with ``random_direction``);
- sensing: every vehicle measures its slant range at ``range_rate_hz`` from
  ``altitude_m`` (``bridge.estimation.ranging``), noise from the seed's own stream;
- estimation: per run, a bank of EKFs from the prior (``bridge.estimation.bank``) until
  the ranges decide, then one EKF (``ekf``) fusing every vehicle's ranges, re-seeded as a
  bank if the ranges disagree with it for a second; a moving target gets the
  coordinated-turn model by default; and the PCRLB along the flown path (``pcrlb``);
- guidance on the estimate only: the law gets x_hat (predicted to the step time), and for
  a moving target the estimated velocity is fed forward, u = sat_vmax(law(q, x_hat) + v_hat).

Every metric is about the truth: the batch evaluates eta_D, radial and spacing error and
``success`` at the true target; the records add ``target_error_m`` (final |x_hat - x|),
``pcrlb_m`` (final sqrt trace of the position bound) and ``nees`` (final position NEES).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.errors import ConfigError
from bridge.estimation import (
    MotionModel,
    bound_from_prior,
    bound_predict,
    bound_update,
    nees,
    predict,
)
from bridge.estimation.ekf import motion_model
from bridge.estimation.ranging import simulate_ranges
from bridge.estimation.target import TargetMotion, truth_path
from bridge.estimation.team_filter import FilterSpec, TargetFilter
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import eta_d
from bridge.guidance.metrics import (
    min_pair_distance_m,
    mission_met,
    radial_error,
    spacing_error_deg,
    time_lower_bound_s,
)
from bridge.guidance.vectors import clamp_norm
from sitl.batch import BatchResult, VelocityLaw

Array = NDArray[np.float64]

# Seed streams: the truth and the sensor noise of seed s come from default_rng([s, tag]),
# independent of the start positions (default_rng(s)) and of the batch's composition.
_TRUTH_STREAM = 0x7A
_NOISE_STREAM = 0x5E

# The error threshold of the paper's-premise experiment (the estimate report's second table).
ERROR_THRESHOLD_M = 1.0
ERROR_AT_S = 300.0


MOTION_MODELS = ("cv", "ca", "ct")


@dataclass(frozen=True)
class EstimateSpec:
    """Options of ``--estimate``. A moving target gets the constant-velocity filter."""

    prior_sigma_m: float = 30.0
    prior_mean_ne_m: tuple[float, float] = (0.0, 0.0)
    range_rate_hz: float = 10.0
    altitude_m: float = 20.0
    motion: TargetMotion = field(default_factory=TargetMotion)
    accel_psd_m2_s3: float = 1e-4
    velocity_prior_sigma_m_s: float = 3.0
    bank_rings: int = 3
    motion_model: str = "ct"
    jerk_psd_m2_s5: float = 1e-4
    turn_psd_rad2_s3: float = 1e-8

    def __post_init__(self) -> None:
        for name in ("prior_sigma_m", "range_rate_hz", "velocity_prior_sigma_m_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ConfigError(name, v, "must be > 0")
        if not math.isfinite(self.altitude_m) or self.altitude_m < 0:
            raise ConfigError("altitude_m", self.altitude_m, "must be >= 0")
        if self.motion_model not in MOTION_MODELS:
            raise ConfigError(
                "motion_model", self.motion_model, f"choose one of {', '.join(MOTION_MODELS)}"
            )
        if not math.isfinite(self.motion.turn_rate_rad_s):
            raise ConfigError("turn_rate", self.motion.turn_rate_rad_s, "must be finite")

    def model(self) -> MotionModel:
        name = self.motion_model if self.motion.moving else "static"
        return motion_model(name, self.accel_psd_m2_s3, self.turn_psd_rad2_s3, self.jerk_psd_m2_s5)

    def start(self, seeds: Sequence[int], n: int, cfg: MissionConfig, t_s: Array) -> Tracker:
        return Tracker(self, seeds, n, cfg, t_s)


@dataclass(frozen=True)
class TrackingResult:
    """Per-run records (the sweep's extra fields) and the series at measurement epochs:
    ``t_s`` (E,), ``error_m`` |x_hat - x|, ``pcrlb_m``, ``nees`` (R, E), and ``met``
    (R, E): the mission criteria about the truth, no collision so far. ``t_decided_s``:
    the last time the hypothesis bank collapsed to one EKF for every run (None: never)."""

    records: list[dict[str, Any]]
    t_s: Array
    error_m: Array
    pcrlb_m: Array
    nees: Array
    met: NDArray[np.bool_]
    t_decided_s: float | None


def merge_results(parts: Sequence[TrackingResult]) -> TrackingResult:
    """One batch's tracking from its chunks, in seed order (``sitl.parallel.merge``).
    Every run is its own (``bridge.estimation.team_filter``), so this is the whole
    batch's result: runs concatenated, and the bank decided for every run when it had
    for every chunk's (the latest of their times; None while any was undecided)."""
    decided = [p.t_decided_s for p in parts]
    last = None if any(t is None for t in decided) else max(t for t in decided if t is not None)
    return TrackingResult(
        records=[r for p in parts for r in p.records],
        t_s=parts[0].t_s,
        error_m=np.concatenate([p.error_m for p in parts]),
        pcrlb_m=np.concatenate([p.pcrlb_m for p in parts]),
        nees=np.concatenate([p.nees for p in parts]),
        met=np.concatenate([p.met for p in parts]),
        t_decided_s=last,
    )


_met = np.vectorize(
    lambda e, r, s, c: mission_met(float(e), float(r), float(s), collided=bool(c)),
    otypes=[bool],
)


class Tracker:
    """One batch's truth, sensors, filters and bounds (``sitl.batch.Tracking``)."""

    def __init__(
        self, spec: EstimateSpec, seeds: Sequence[int], n: int, cfg: MissionConfig, t_s: Array
    ) -> None:
        self.spec, self.cfg, self.n, self.t = spec, cfg, n, t_s
        dt = float(t_s[1] - t_s[0]) if t_s.size > 1 else 1.0
        every = 1.0 / (spec.range_rate_hz * dt)
        if abs(every - round(every)) > 1e-6 or round(every) < 1:
            raise ConfigError(
                "range_rate_hz",
                spec.range_rate_hz,
                f"must divide the step rate 1/dt = {1 / dt:g} Hz",
                "e.g. 10 Hz with --dt 0.05",
            )
        self.every = round(every)
        self.model = spec.model()
        runs = len(seeds)
        mean = np.broadcast_to(np.asarray(spec.prior_mean_ne_m, dtype=np.float64), (runs, 2))
        x0 = np.empty((runs, 2))
        heading = np.empty(runs)
        vn, ve = spec.motion.velocity_ne_m_s
        epochs = (t_s.size - 1) // self.every + 1
        self.noise = np.empty((runs, epochs, n))
        for r, seed in enumerate(seeds):
            g = np.random.default_rng([int(seed), _TRUTH_STREAM])
            x0[r] = mean[r] + spec.prior_sigma_m * g.standard_normal(2)
            turn = g.uniform(0.0, 2.0 * math.pi) if spec.motion.random_direction else 0.0
            heading[r] = math.atan2(ve, vn) + turn
            self.noise[r] = np.random.default_rng([int(seed), _NOISE_STREAM]).standard_normal(
                (epochs, n)
            )
        self.x0, self.heading0 = x0, heading
        self.filter = TargetFilter(
            FilterSpec(
                spec.prior_sigma_m, self.model, spec.velocity_prior_sigma_m_s, spec.bank_rings
            ),
            cfg,
            mean,
            float(t_s[0]),
        )
        self.bound = bound_from_prior(self.filter.prior)
        self.q0: Array | None = None
        self.min_d = np.full(runs, np.inf)
        self._t: list[float] = []
        self._err: list[Array] = []
        self._pcrlb: list[Array] = []
        self._nees: list[Array] = []
        self._met: list[NDArray[np.bool_]] = []

    def _truth(self, t_s: float) -> tuple[Array, Array]:
        m = self.spec.motion
        return truth_path(self.x0, self.heading0, m.speed_m_s, m.turn_rate_rad_s, t_s)

    def _truth_state(self, t_s: float) -> Array:
        """The true state in the filter's layout (the PCRLB's linearisation point)."""
        pos, vel = self._truth(t_s)
        w = self.spec.motion.turn_rate_rad_s
        extra = {
            2: [],
            4: [vel],
            5: [vel, np.full((pos.shape[0], 1), w)],
            6: [vel, w * np.stack([-vel[:, 1], vel[:, 0]], axis=-1)],
        }[self.model.dim]
        return np.concatenate([pos, *extra], axis=-1)

    def truth_ne_m(self, k: int) -> Array:
        return self._truth(float(self.t[k]))[0]

    def command(self, k: int, q_ne_m: Array, law: VelocityLaw, law_cfg: MissionConfig) -> Array:
        t = float(self.t[k])
        if self.q0 is None:
            self.q0 = q_ne_m.copy()
        self.min_d = np.minimum(self.min_d, min_pair_distance_m(q_ne_m))
        if k % self.every == 0:
            self._measure(k // self.every, t, q_ne_m)
        x_hat, v_hat = self.filter.at(t)
        v = law(q_ne_m, x_hat, law_cfg)
        if not self.spec.motion.moving:
            return v
        return clamp_norm(v + v_hat[:, None, :], law_cfg.max_speed_m_s)

    def _measure(self, epoch: int, t: float, q_ne_m: Array) -> None:
        truth = self._truth(t)[0]
        alt = np.full((*q_ne_m.shape[:-1], 1), -self.spec.altitude_m)
        ned = np.concatenate([q_ne_m, alt], axis=-1)
        z = simulate_ranges(np.full(self.n, t), ned, truth, self.noise[:, epoch], self.cfg)
        self.filter.step(z, t)
        self.bound = bound_update(
            bound_predict(self.bound, t, self.model, self._truth_state(t)), ned, truth, self.cfg
        )
        self._t.append(t)
        self._err.append(np.linalg.norm(self.filter.est.position_ne_m - truth, axis=-1))
        self._pcrlb.append(self.bound.position_bound_m())
        self._nees.append(nees(self.filter.est, truth))
        self._met.append(
            _met(
                eta_d(q_ne_m, truth, self.cfg),
                radial_error(q_ne_m, truth, self.cfg),
                spacing_error_deg(q_ne_m, truth),
                self.min_d < self.cfg.collision_radius_m,
            )
        )

    def result(self) -> TrackingResult:
        t = np.asarray(self._t)
        err, bnd = np.stack(self._err, axis=1), np.stack(self._pcrlb, axis=1)
        ne, met = np.stack(self._nees, axis=1), np.stack(self._met, axis=1)
        t_end = float(self.t[-1])
        truth_end, vel_end = self._truth(t_end)
        est = predict(self.filter.est, t_end, self.model)
        final_err = np.linalg.norm(est.position_ne_m - truth_end, axis=-1)
        final_nees = nees(est, truth_end)
        final_bound = bound_predict(
            self.bound, t_end, self.model, self._truth_state(t_end)
        ).position_bound_m()
        records = []
        for r in range(err.shape[0]):
            rec: dict[str, Any] = {
                "target_error_m": float(final_err[r]),
                "pcrlb_m": float(final_bound[r]),
                "nees": float(final_nees[r]),
                "target_north_east_m": [float(v) for v in truth_end[r]],
                "target_estimate_north_east_m": [float(v) for v in est.position_ne_m[r]],
                "target_estimate_velocity_ne_m_s": [float(v) for v in est.velocity_ne_m_s[r]],
                "t_error_below_1m_s": settle_time_s(t, err[r] < ERROR_THRESHOLD_M),
                "target_error_300s_m": value_at(t, err[r], ERROR_AT_S),
                "reseeds": int(self.filter.reseeds[r]),
            }
            rec.update(after_convergence(t, err[r], bnd[r], met[r]))
            if self.spec.motion.moving and self.q0 is not None:
                # The batch's T_lb is about the final truth; a moving target's is about x(0).
                rec["t_lb_s"] = time_lower_bound_s(self.q0[r], self.x0[r], self.cfg)
                rec["target_velocity_ne_m_s"] = [float(v) for v in vel_end[r]]
            records.append(rec)
        return TrackingResult(
            records=records,
            t_s=t,
            error_m=err,
            pcrlb_m=bnd,
            nees=ne,
            met=met,
            t_decided_s=self.filter.t_decided_s,
        )


def settle_time_s(t_s: Array, ok: NDArray[np.bool_]) -> float | None:
    """First time after which ``ok`` holds to the end; None if it does not hold at the end."""
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(t_s[0] if bad.size == 0 else t_s[bad[-1] + 1])


def value_at(t_s: Array, series: Array, at_s: float) -> float | None:
    """The series at the last sample not after ``at_s``; None if the run ended more than
    one sample interval before it."""
    step = float(t_s[1] - t_s[0]) if t_s.size > 1 else 0.0
    if t_s[-1] < at_s - step - 1e-9:
        return None
    return float(series[np.searchsorted(t_s, at_s + 1e-9) - 1])


def after_convergence(
    t_s: Array, error_m: Array, pcrlb_m: Array, met: NDArray[np.bool_]
) -> dict[str, Any]:
    """After the first time the criteria hold about the truth: the fraction of samples
    they hold, the squared-error sum and the squared-bound sum (for pooled RMS) and the
    sample count."""
    hit = np.flatnonzero(met)
    if hit.size == 0:
        return {
            "t_first_met_s": None,
            "met_fraction": 0.0,
            "samples_after": 0,
            "sq_error_sum_m2": 0.0,
            "sq_pcrlb_sum_m2": 0.0,
        }
    i = int(hit[0])
    return {
        "t_first_met_s": float(t_s[i]),
        "met_fraction": float(np.mean(met[i:])),
        "samples_after": int(met.size - i),
        "sq_error_sum_m2": float(np.sum(error_m[i:] ** 2)),
        "sq_pcrlb_sum_m2": float(np.sum(pcrlb_m[i:] ** 2)),
    }


def parse_velocity(text: str) -> tuple[float, float]:
    """``--target-velocity VN,VE`` in m/s."""
    try:
        vn, ve = (float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(
            "--target-velocity", text, "not a velocity", "use VN,VE in m/s, e.g. 3,0"
        ) from None
    if not (math.isfinite(vn) and math.isfinite(ve)):
        raise ConfigError("--target-velocity", text, "must be finite")
    return vn, ve


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The sweep's ``--estimate`` options (system.md, "Range sensing and the target estimate")."""
    g = p.add_argument_group("target estimate")
    g.add_argument(
        "--estimate",
        action="store_true",
        help="the target is unknown: truth drawn from the prior per seed, guidance flies on "
        "the EKF estimate from slant ranges; rows gain target_error_m, pcrlb_m, nees",
    )
    g.add_argument(
        "--target-prior-sigma", type=float, default=30.0, metavar="M", help="prior spread (30)"
    )
    g.add_argument(
        "--target-velocity", default=None, metavar="VN,VE", help="moving target, m/s (fixed)"
    )
    g.add_argument(
        "--target-turn-rate",
        type=float,
        default=0.0,
        metavar="DEG_S",
        help="turn rate, deg/s, positive from north towards east (0)",
    )
    g.add_argument(
        "--random-direction",
        action="store_true",
        help="rotate --target-velocity by a random angle per seed (same speed)",
    )
    g.add_argument("--range-rate-hz", type=float, default=10.0, help="range rate, Hz (10)")
    g.add_argument("--altitude", type=float, default=20.0, help="flight altitude, m (20)")
    g.add_argument(
        "--target-model",
        choices=MOTION_MODELS,
        default=EstimateSpec.motion_model,
        help="moving target: the filter's motion model, constant velocity, constant "
        f"acceleration or coordinated turn ({EstimateSpec.motion_model})",
    )
    g.add_argument(
        "--accel-psd",
        type=float,
        default=EstimateSpec.accel_psd_m2_s3,
        metavar="M2_S3",
        help=f"cv/ct: the filter's white-acceleration density q ({EstimateSpec.accel_psd_m2_s3:g})",
    )


def spec_from_args(args: argparse.Namespace) -> EstimateSpec | None:
    """The spec ``--estimate`` asks for; None without it (the sweep is then unchanged)."""
    moving_flags = args.target_velocity is not None or args.target_turn_rate != 0.0
    if not args.estimate:
        if moving_flags or args.random_direction:
            raise ConfigError(
                "--target-velocity", args.target_velocity, "needs --estimate", "add --estimate"
            )
        return None
    vel = (0.0, 0.0) if args.target_velocity is None else parse_velocity(args.target_velocity)
    if args.target_turn_rate != 0.0 and vel == (0.0, 0.0):
        raise ConfigError(
            "--target-turn-rate",
            args.target_turn_rate,
            "a turning target needs a speed",
            "give --target-velocity",
        )
    motion = TargetMotion(
        velocity_ne_m_s=vel,
        turn_rate_rad_s=math.radians(args.target_turn_rate),
        random_direction=bool(args.random_direction),
    )
    return EstimateSpec(
        prior_sigma_m=args.target_prior_sigma,
        range_rate_hz=args.range_rate_hz,
        altitude_m=args.altitude,
        motion=motion,
        accel_psd_m2_s3=args.accel_psd,
        motion_model=args.target_model,
    )


def pooled(res: BatchResult) -> dict[str, float]:
    """Aggregates over the runs of one batch (docs/results.md, targets 1 to 3)."""
    recs = res.records()
    err = np.array([r["target_error_m"] for r in recs])
    bnd = np.array([r["pcrlb_m"] for r in recs])
    ne = np.array([r["nees"] for r in recs])
    samples = sum(r["samples_after"] for r in recs)
    sq_e = sum(r["sq_error_sum_m2"] for r in recs)
    sq_b = sum(r["sq_pcrlb_sum_m2"] for r in recs)
    rms_e, rms_b = float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(bnd**2)))
    return {
        "target_error_rms_m": rms_e,
        "pcrlb_rms_m": rms_b,
        "error_over_pcrlb": rms_e / rms_b if rms_b > 0 else math.nan,
        "nees_mean": float(np.mean(ne)),
        "met_fraction_mean": float(np.mean([r["met_fraction"] for r in recs])),
        "met_fraction_min": float(np.min([r["met_fraction"] for r in recs])),
        "rmse_after_m": math.sqrt(sq_e / samples) if samples else math.nan,
        "pcrlb_rms_after_m": math.sqrt(sq_b / samples) if samples else math.nan,
    }


def summary(res: BatchResult) -> dict[str, Any]:
    """The sweep's summary additions with --estimate; empty without."""
    return {} if res.tracking is None else pooled(res)


def render_table(rows: list[dict[str, Any]], console: Any) -> None:
    from rich.table import Table

    table = Table(title="nf-sitl sweep --estimate (about the true target)")
    for col in (
        "method",
        "N",
        "target error RMS m",
        "PCRLB RMS m",
        "ratio",
        "NEES mean",
        "criteria held after 1st conv. mean/min",
        "RMSE / PCRLB after conv. m",
    ):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["method"],
            str(r["n"]),
            f"{r['target_error_rms_m']:.4f}",
            f"{r['pcrlb_rms_m']:.4f}",
            f"{r['error_over_pcrlb']:.3f}",
            f"{r['nees_mean']:.2f}",
            f"{r['met_fraction_mean']:.3f} / {r['met_fraction_min']:.3f}",
            f"{r['rmse_after_m']:.4f} / {r['pcrlb_rms_after_m']:.4f}",
        )
    console.print(table)
