"""In-process batch simulation: many seeded runs of one method at once.

Vectorised over runs and vehicles (no Python loop over vehicles or runs per step), no
MAVLink. The guidance law is evaluated every ``dt`` on the positions the vehicles
report and its velocity command held for the step; with the shaped law (the default)
the command goes through the same ``shaping.CommandShaper`` as the bridge's. The
vehicles follow it as the mock's model ``dynamics`` does (``mock_autopilot.dynamics``,
the same presets):

* ``integrator`` (default): single-integrator vehicles q' = u (paper eq. 1), forward
  Euler, exactly as before;
* ``px4-sih``, ``arducopter-sitl``: ``dynamics.advance_xy`` (exact for the held
  command), and the reported positions carry the model's noise (its slow wander,
  ``dynamics.Wander``, per (seed, vehicle), and white noise drawn per step from the
  run's own stream, ``WhiteNoise``).

With ``drift`` (by default the model's own, ``MODEL_DRIFT``: PX4 SIH's model only) the
command goes through the bridge's drift compensation
(``bridge.drift``; ``nf-bridge --drift-compensation --drift-source``): the drift is
measured from the reported positions (``position``) or from the velocity the vehicle
flew (``velocity``, which is what an autopilot reports here), against the command in
force over the step, low-passed and subtracted, and the result is held to v_max.

Every run depends on its seed alone, never on which other seeds share its batch, so a
sweep split into chunks of seeds (``sitl.parallel``) gives the same records bit for bit.

``judge`` says which positions the metrics are computed from: ``reported`` (default),
what the guidance sees and what ``nf-sitl fly`` judges a real firmware's flight by (its
GCS stream), or ``truth``, where the vehicles really are. They differ only with noise.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from bridge.drift import DRIFT_SOURCES, low_pass_clamped, settings
from bridge.errors import ConfigError
from bridge.guidance.baselines import fim_team_velocity
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import eta_d
from bridge.guidance.metrics import (
    RunMetrics,
    min_pair_distance_m,
    radial_error,
    spacing_error_deg,
    summarize,
)
from bridge.guidance.nf import team_velocity
from bridge.guidance.shaping import CommandShaper
from bridge.guidance.smoothness import Smoothness, StreamingSmoothness, criteria_series
from bridge.guidance.vectors import clamp_norm
from mock_autopilot.dynamics import Wander, XYState, advance_xy, preset

Array = NDArray[np.float64]
VelocityLaw = Callable[[Array, Array, MissionConfig], Array]

METHODS = ("nf", "dnf", "fim")
JUDGES = ("reported", "truth")


@dataclass(frozen=True)
class Drift:
    """The bridge's drift compensation, as ``nf-bridge --drift-compensation``."""

    source: str = "position"  # bridge.drift.DRIFT_SOURCES
    tau_s: float | None = None  # None: the bridge's default for the source
    max_m_s: float | None = None  # None: the bridge's default for the source

    def __post_init__(self) -> None:
        if self.source not in DRIFT_SOURCES:
            raise ConfigError(
                "--drift-compensation", self.source, "unknown", f"use {' or '.join(DRIFT_SOURCES)}"
            )
        for name, value in (("tau_s", self.time_constant_s), ("max_m_s", self.limit_m_s)):
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"drift {name}", value, "must be a finite number > 0")

    @property
    def time_constant_s(self) -> float:
        return settings(self.source, self.tau_s, self.max_m_s)[0]

    @property
    def limit_m_s(self) -> float:
        return settings(self.source, self.tau_s, self.max_m_s)[1]

    def label(self) -> str:
        return f"{self.source}, tau {self.time_constant_s:g} s, at most {self.limit_m_s:g} m/s"


#: The drift compensation each vehicle model flies unless told otherwise: what the harness
#: gives the bridges that fly the firmware it was fitted to (``sitl.plan``). PX4 SIH's
#: vehicle drifts by metres while its velocity estimate misses it, so its reported
#: positions show a drift that position feedback alone does not cancel (docs/guidance.md,
#: "Drift measured from positions"). The others have none to cancel; on ArduCopter's model
#: the compensation brings back reversals.
MODEL_DRIFT: dict[str, Drift] = {"px4-sih": Drift("position")}

#: ``simulate(drift=MODEL)``: the model's own (``MODEL_DRIFT``, else none).
MODEL = "model"


def model_drift(dynamics: str) -> Drift | None:
    """The drift compensation flown on ``dynamics`` by default (None: off)."""
    return MODEL_DRIFT.get(dynamics)


class Tracking(Protocol):
    """A target the team does not know (``sitl.tracking``): the truth it is judged
    against, and the velocities commanded when guidance flies on an estimate."""

    def truth_ne_m(self, k: int) -> Array:
        """The true target (R, 2) at step k."""
        ...

    def command(self, k: int, q_ne_m: Array, law: VelocityLaw, law_cfg: MissionConfig) -> Array:
        """Measure, estimate and return the commanded velocities (R, N, 2) at step k."""
        ...

    def result(self) -> Any:
        """Per-run records and series, once the run is over."""
        ...


class TrackingSpec(Protocol):
    def start(self, seeds: Sequence[int], n: int, cfg: MissionConfig, t_s: Array) -> Tracking:
        """A tracker for these runs; t_s (K + 1,) are the step times."""
        ...


def velocity_law(method: str, cfg: MissionConfig) -> tuple[VelocityLaw, MissionConfig]:
    """The control law of a method and the configuration it runs with."""
    if method == "nf":
        return team_velocity, cfg
    if method == "dnf":
        from dataclasses import replace

        return team_velocity, replace(cfg, kappa=0.0)
    if method == "fim":
        return fim_team_velocity, cfg
    raise ConfigError("method", method, f"unknown method; choose one of {', '.join(METHODS)}")


def seeded_start(seed: int, n: int, cfg: MissionConfig, target_ne_m: Array | None = None) -> Array:
    """Start positions (N, 2): uniform in a square of side 6 b2 centred on the target,
    every pair at least 2 delta_1 apart (rejection sampling, deterministic per seed)."""
    target = np.zeros(2) if target_ne_m is None else np.asarray(target_ne_m, dtype=np.float64)
    rng = np.random.default_rng(seed)
    half = 3.0 * cfg.radius_m
    min_sep = 2.0 * cfg.collision_radius_m
    q = np.empty((n, 2))
    placed = 0
    for _ in range(100_000):
        p = target + rng.uniform(-half, half, size=2)
        if placed == 0 or np.min(np.linalg.norm(q[:placed] - p, axis=1)) >= min_sep:
            q[placed] = p
            placed += 1
            if placed == n:
                return q
    raise ConfigError("n", n, "could not place the vehicles 2 collision radii apart in the box")


class WhiteNoise:
    """Per-step position noise (R, N, 2), metres: run r draws from its own generator
    ``default_rng([0x5EED, seed_r])``, in blocks of ``block`` steps (a block is the same
    numbers as that many single draws), so a run's noise does not depend on its batch."""

    def __init__(self, seeds: Sequence[int], n: int, sigma_m: float, block: int = 256) -> None:
        self._gens = [np.random.default_rng([0x5EED, int(s)]) for s in seeds]
        self._n, self._sigma_m, self._block = n, sigma_m, block
        self._start = 0
        self._buf: Array = np.empty((len(seeds), 0, n, 2))

    def at(self, k: int) -> Array:
        """The noise of step k; steps must be asked for in increasing order."""
        if k - self._start >= self._buf.shape[1]:
            self._start = k
            shape = (self._block, self._n, 2)
            self._buf = self._sigma_m * np.stack([g.standard_normal(shape) for g in self._gens])
        return self._buf[:, k - self._start]


class SampleSeries:
    """The per-sample metrics of every run, (R, K + 1) each: eta_D, the radial error, the
    closest pair and the spacing error. ``add(k, q, target)`` keeps sample k's judged
    positions (R, N, 2) and target (R, 2); every ``block`` samples they are evaluated in
    one call per metric over (block, R, N, 2), so the per-step Python cost of four numpy
    pipelines is paid once a block (docs/benchmarks.md, "Per-step cost"). The same
    element-wise operations and the same last-axis reductions as one call per sample:
    the same numbers to the bit."""

    def __init__(self, runs: int, n: int, samples: int, cfg: MissionConfig, block: int = 25):
        self.cfg = cfg
        self.eta = np.empty((runs, samples))
        self.radial = np.empty((runs, samples))
        self.min_pair = np.empty((runs, samples))
        self.spacing = np.empty((runs, samples))
        self._q = np.empty((block, runs, n, 2))
        self._tgt = np.empty((block, runs, 2))
        self._first = 0  # the sample in slot 0
        self._used = 0

    def add(self, k: int, q_ne_m: Array, target_ne_m: Array) -> None:
        if self._used == 0:
            self._first = k
        self._q[self._used] = q_ne_m
        self._tgt[self._used] = target_ne_m
        self._used += 1
        if self._used == self._q.shape[0]:
            self.flush()

    def flush(self) -> None:
        """Evaluate what is kept (called by ``add`` when the block is full, and once at
        the end)."""
        m = self._used
        if m == 0:
            return
        q, tgt, cols = self._q[:m], self._tgt[:m], slice(self._first, self._first + m)
        self.eta[:, cols] = eta_d(q, tgt, self.cfg).T
        self.radial[:, cols] = radial_error(q, tgt, self.cfg).T
        self.min_pair[:, cols] = min_pair_distance_m(q).T
        self.spacing[:, cols] = spacing_error_deg(q, tgt).T
        self._used = 0


@dataclass(frozen=True)
class BatchResult:
    """Runs of one method and team size. ``trajectories`` is (R, K, N, 2) sampled every
    ``record_every`` steps when requested, with ``t_record_s`` its (K,) times."""

    method: str
    n: int
    seeds: tuple[int, ...]
    dynamics: str
    judge: str
    metrics: tuple[RunMetrics, ...]
    target_ne_m: Array
    final_ne_m: Array
    t_s: Array
    eta_d_series: Array
    trajectories: Array | None
    t_record_s: Array | None
    tracking: Any = None
    smoothness: tuple[Smoothness, ...] = ()  # per run, the contract's four metrics

    def records(self) -> list[dict[str, Any]]:
        """One JSON-ready record per run (the ``nf-sitl sweep --json`` contract)."""
        out = []
        for i, (seed, m) in enumerate(zip(self.seeds, self.metrics, strict=True)):
            rec: dict[str, Any] = {
                "method": self.method, "n": self.n, "seed": seed,
                "dynamics": self.dynamics, "judged_on": self.judge,
            }  # fmt: skip
            rec.update(m.as_dict())
            if self.smoothness:
                rec.update(self.smoothness[i].as_dict())
            rec["target_north_east_m"] = [float(v) for v in self.target_ne_m]
            rec["final_north_east_m"] = [[float(a), float(b)] for a, b in self.final_ne_m[i]]
            if self.tracking is not None:
                rec.update(self.tracking.records[i])
            out.append(rec)
        return out


def simulate(
    method: str,
    n: int,
    seeds: Sequence[int],
    cfg: MissionConfig,
    duration_s: float = 600.0,
    dt_s: float = 0.05,
    record_every: int = 0,
    progress: Callable[[int, int], None] | None = None,
    dynamics: str = "integrator",
    judge: str = "reported",
    tracking: TrackingSpec | None = None,
    drift: Drift | str | None = MODEL,
    starts_ne_m: Array | None = None,
) -> BatchResult:
    """Run every seed of one method and team size at once, on the vehicle model
    ``dynamics`` (a name in ``mock_autopilot.dynamics.PRESETS``), with the metrics
    computed from the ``judge`` positions (``JUDGES``). With ``tracking`` the guidance
    flies on its estimate and every metric is about the true target (the ranges are
    taken at the positions the guidance sees, which differ from the truth only on a
    model with position noise). With ``drift`` the command is drift-compensated as the
    bridge's is (module docstring); ``MODEL`` (the default) flies the model's own
    (``MODEL_DRIFT``), None none. ``starts_ne_m`` (runs, n, 2), one run per seed, replaces
    the seeded starts (``seeded_start``) by given ones, about the target at the origin."""
    if isinstance(drift, str):
        if drift != MODEL:
            raise ConfigError("drift", drift, "unknown", f"use a Drift, None or {MODEL!r}")
        drift = model_drift(dynamics)
    if dt_s <= 0 or not np.isfinite(dt_s):
        raise ConfigError("dt", dt_s, "must be a positive number of seconds")
    if duration_s <= 0 or not np.isfinite(duration_s):
        raise ConfigError("duration", duration_s, "must be a positive number of seconds")
    cfg.check_team(n)
    model = preset(dynamics)
    if judge not in JUDGES:
        raise ConfigError("judge", judge, f"use one of {', '.join(JUDGES)}")
    law, law_cfg = velocity_law(method, cfg)
    target = np.zeros(2)
    if starts_ne_m is None:
        q0 = np.stack([seeded_start(s, n, cfg, target) for s in seeds])
    else:
        q0 = np.array(starts_ne_m, dtype=np.float64)
        if q0.shape != (len(seeds), n, 2):
            raise ConfigError(
                "starts_ne_m", q0.shape, f"must have shape ({len(seeds)}, {n}, 2): a start per seed"
            )
    runs = q0.shape[0]
    tgt = np.broadcast_to(target, (runs, 2))
    steps = round(duration_s / dt_s)
    t: Array = np.arange(steps + 1, dtype=np.float64) * dt_s
    series = SampleSeries(runs, n, steps + 1, cfg)
    rec: list[Array] = []
    q = q0.copy()
    xy = XYState.at_rest((runs, n))
    wander = Wander(model, seeds, n) if model.wander_m > 0.0 else None
    white = WhiteNoise(seeds, n, model.pos_noise_m) if model.pos_noise_m > 0.0 else None
    seen = q
    trk = None if tracking is None else tracking.start(seeds, n, cfg, t)
    smooth = StreamingSmoothness(runs, n, steps, dt_s)
    shaped = method in ("nf", "dnf") and law_cfg.law == "shaped"
    shaper = CommandShaper(law_cfg) if shaped else None
    tgt0 = tgt
    w_hat = np.zeros((runs, n, 2))
    sent: Array | None = None  # the command in force over the last step
    seen_before = q
    flown = np.zeros((runs, n, 2))  # the velocity flown over the last step
    for k in range(steps + 1):
        if trk is not None:
            tgt = trk.truth_ne_m(k)
            tgt0 = tgt if k == 0 else tgt0
        if not model.instant:
            seen = q
            if wander is not None:
                seen = seen + wander.at(k * dt_s)
            if white is not None:
                seen = seen + white.at(k)
        else:
            seen = q
        series.add(k, seen if judge == "reported" else q, tgt)
        if record_every and k % record_every == 0:
            rec.append(q.copy())
        if k == steps:
            break
        u = law(seen, tgt, law_cfg) if trk is None else trk.command(k, seen, law, law_cfg)
        if shaper is not None:
            u = shaper.step_team(u, seen, dt_s)
        if drift is not None:
            if sent is not None:
                measured = (seen - seen_before) / dt_s if drift.source == "position" else flown
                w_hat = low_pass_clamped(
                    w_hat, measured - sent, dt_s, drift.time_constant_s, drift.limit_m_s
                )
            u = clamp_norm(u - w_hat, law_cfg.max_speed_m_s)  # as safety.limit_velocity
            sent, seen_before = u, seen
        if model.instant:
            disp = dt_s * u
        else:
            xy, disp = advance_xy(model, xy, u, dt_s)
        q = q + disp
        flown = disp / dt_s
        smooth.feed(flown)  # where the vehicles really went over the step
        if progress is not None and k % 200 == 0:
            progress(k, steps)
    if progress is not None:
        progress(steps, steps)
    series.flush()
    eta, rad, mind, spacing = series.eta, series.radial, series.min_pair, series.spacing
    final = seen if judge == "reported" else q
    metrics = tuple(
        summarize(t, eta[r], rad[r], mind[r], q0[r], final[r], tgt[r], cfg) for r in range(runs)
    )
    ok = criteria_series(eta, rad, spacing)
    tgt0_runs = np.broadcast_to(tgt0, (runs, 2))
    smoothness = smooth.finish(t, ok, [m.t_conv_s for m in metrics], q0, tgt0_runs, cfg)
    traj = np.stack(rec, axis=1) if rec else None
    t_rec = t[::record_every] if record_every else None
    return BatchResult(
        method=method,
        n=n,
        seeds=tuple(int(s) for s in seeds),
        dynamics=dynamics,
        judge=judge,
        metrics=metrics,
        target_ne_m=target,
        final_ne_m=q,
        t_s=t,
        eta_d_series=eta,
        trajectories=traj,
        t_record_s=t_rec,
        tracking=None if trk is None else trk.result(),
        smoothness=tuple(smoothness),
    )


def parse_seeds(text: str) -> list[int]:
    """'0:100' -> 0..99; '3,7,9' -> those; '5' -> [5]."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            seeds = list(range(int(a), int(b)))
        else:
            seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(
            "--seeds", text, "not a seed list", "use START:STOP or a comma list"
        ) from None
    if not seeds:
        raise ConfigError("--seeds", text, "selects no seed", "use e.g. 0:100")
    return seeds


def parse_counts(text: str | Iterable[int]) -> list[int]:
    """'3,5,8' -> [3, 5, 8]."""
    if not isinstance(text, str):
        return list(text)
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(
            "--vehicles", text, "not a list of team sizes", "use e.g. 3,5,8"
        ) from None
    if not counts or any(c < 1 for c in counts):
        raise ConfigError("--vehicles", text, "team sizes must be >= 1", "use e.g. 3,5,8")
    return counts
