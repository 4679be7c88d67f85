"""Regenerate the side-by-side comparison (NF vs B0 vs B1) and the NF sweep tables.

    .venv/bin/python -m sitl.compare --out docs [--seeds 0:100]

Writes docs/results.md (markdown tables) and docs/figures/comparison.png
(trajectories of 5 vehicles for each method from the same start, and eta_D over
time). Same seeded starts, v_max and dt for every method. The later sections fly NF on
the mock's vehicle models fitted to real firmware (``--dynamics``), with the shaped law
(the default) and with the first, unit law (``MissionConfig.law``; docs/guidance.md).
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from bridge.guidance import MissionConfig
from bridge.guidance.config import unit_law
from sitl.batch import BatchResult, parse_counts, parse_seeds, simulate
from sitl.estimate_report import BEGIN as ESTIMATE_BEGIN
from sitl.sweep import summary_row

MODEL_NOTE = (
    "`nf-sitl sweep --dynamics px4-sih | arducopter-sitl` (docs/mock_autopilot.md, "
    '"Vehicle models"): the same starts, flown by the mock\'s models of PX4 v1.16 SIH and '
    "ArduCopter 4.7 SITL instead of q' = u; the same law (the shaped one). PX4's reported "
    'positions wander by about 1.4 m (as the firmware\'s do at hover); "reported" judges '
    'the metrics on those, as `nf-sitl fly` judges a real firmware\'s flight, "truth" on '
    "where the model's vehicles are. The model puts the wander in the report; on the "
    "firmware it is the vehicle that wanders, and it reports where it is to 0.06 to "
    '0.22 m (docs/mock_autopilot.md, "It is the vehicle that wanders"), so the "truth" '
    "rows are the model's, not the firmware's. ArduCopter's model has no position noise, "
    "so the two are equal there. PX4's model flies the drift compensation that `nf-sitl "
    "fly` gives PX4 SIH's bridges (the drift measured from the reported positions, 1 s, at "
    'most 0.5 m/s: `sitl.batch.MODEL_DRIFT`; docs/guidance.md, "Drift measured from '
    'positions"); the others fly none. The integrator rows are the NF sweep above.\n\n'
)

UNIT_NOTE = (
    'The same starts under the first control law (`law = "unit"`: unit NF direction, '
    "speed min(v_max, L / tau), tau = 1 s, eps = 0.1; `bridge.guidance.config.unit_law`), "
    'the before of docs/guidance.md, "Shaped command"; PX4\'s model with its drift '
    "compensation, as above.\n\n"
)

LABELS = {
    "nf": "NF (this project)",
    "dnf": "B0: DNF, no spacing term",
    "fim": "B1: ascent on log det FIM",
}


def _fmt(v: Any, digits: int = 2) -> str:
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.{digits}f}"
    return str(v)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| method | N | success | eta_D median | spacing error median / max (deg) | "
        "min distance (m) | collisions | converged | T_conv median (s) | "
        "T_conv/T_lb median / max | no reversal | path_ratio median | settled | "
        "held_speed_m_s median |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {r['method']} | {r['n']} | {r['success']}/{r['runs']} | {r['eta_d_median']:.4f} | "
        f"{_fmt(r['spacing_error_deg_median'])} / {_fmt(r['spacing_error_deg_max'])} | "
        f"{r['min_distance_m']:.2f} | {r['collisions']} | {r['converged']}/{r['runs']} | "
        f"{_fmt(r['t_conv_s_median'], 1)} | {_fmt(r['ratio_median'])} / {_fmt(r['ratio_max'])} | "
        f"{r['no_reversals']}/{r['runs']} | {_fmt(r['path_ratio_median'])} | "
        f"{r['settled']}/{r['runs']} | {_fmt(r['held_speed_median'], 3)} |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


#: (vehicle model, positions judged) of the vehicle-model section
MODEL_RUNS = (("px4-sih", "reported"), ("px4-sih", "truth"), ("arducopter-sitl", "reported"))


def model_table(results: list[BatchResult]) -> str:
    """NF on each vehicle model: like ``markdown_table`` plus the radial error."""
    head = (
        "| vehicle model | judged on | N | success | eta_D median | radial error median / "
        "max (%) | spacing error median / max (deg) | min distance (m) | collisions | "
        "converged | T_conv median (s) | T_conv/T_lb median / max | no reversal | "
        "path_ratio median | settled | held_speed_m_s median |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for res in results:
        r = summary_row(res)
        radial = [100 * m.radial_error for m in res.metrics]
        lines.append(
            f"| {res.dynamics} | {res.judge} | {r['n']} | {r['success']}/{r['runs']} | "
            f"{r['eta_d_median']:.4f} | {np.median(radial):.2f} / {max(radial):.2f} | "
            f"{_fmt(r['spacing_error_deg_median'])} / {_fmt(r['spacing_error_deg_max'])} | "
            f"{r['min_distance_m']:.2f} | {r['collisions']} | {r['converged']}/{r['runs']} | "
            f"{_fmt(r['t_conv_s_median'], 1)} | {_fmt(r['ratio_median'])} / "
            f"{_fmt(r['ratio_max'])} | {r['no_reversals']}/{r['runs']} | "
            f"{_fmt(r['path_ratio_median'])} | {r['settled']}/{r['runs']} | "
            f"{_fmt(r['held_speed_median'], 3)} |"
        )
    return head + "\n".join(lines) + "\n"


def model_results(
    counts: list[int],
    seeds: list[int],
    cfg: MissionConfig,
    duration_s: float,
    dt_s: float,
    runs: tuple[tuple[str, str], ...] = MODEL_RUNS,
) -> list[BatchResult]:
    return [
        simulate("nf", n, seeds, cfg, duration_s, dt_s, dynamics=d, judge=j)
        for d, j in runs
        for n in counts
    ]


def figure(results: dict[str, BatchResult], path: Path, cfg: MissionConfig) -> None:
    fig, axes = plt.subplots(1, 4, figsize=(20, 5))
    circle = np.linspace(0, 2 * np.pi, 361)
    for ax, (method, res) in zip(axes[:3], results.items(), strict=True):
        assert res.trajectories is not None
        traj = res.trajectories[0]
        ax.plot(cfg.radius_m * np.cos(circle), cfg.radius_m * np.sin(circle), "k--", lw=0.8)
        ax.plot(0, 0, "r*", ms=12)
        for i in range(traj.shape[1]):
            # east on x, north on y: the map view
            ax.plot(traj[:, i, 1], traj[:, i, 0], lw=1.2)
            ax.plot(traj[0, i, 1], traj[0, i, 0], "ko", ms=4)
            ax.plot(traj[-1, i, 1], traj[-1, i, 0], "s", ms=6)
        m = res.metrics[0]
        ax.set_title(
            f"{LABELS[method]}\neta_D={m.eta_d:.4f}, spacing err={m.spacing_error_deg:.1f} deg"
        )
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    ax = axes[3]
    for method, res in results.items():
        med = np.median(res.eta_d_series, axis=0)
        lo, hi = np.percentile(res.eta_d_series, [10, 90], axis=0)
        ax.plot(res.t_s, med, label=LABELS[method])
        ax.fill_between(res.t_s, lo, hi, alpha=0.2)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("eta_D (median, 10-90 % band)")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="lower right")
    ax.set_title(f"eta_D over time, N=5, {results['nf'].eta_d_series.shape[0]} seeds")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default="docs", help="output folder (docs)")
    p.add_argument("--seeds", default="0:100", help="seeds (0:100)")
    p.add_argument("--vehicles", default="2,3,4,5,6,8,12,16", help="NF sweep team sizes")
    p.add_argument("--compare-vehicles", default="3,5,8", help="team sizes for NF vs B0 vs B1")
    p.add_argument(
        "--model-vehicles",
        default="2,3,4,5,6,8,12,16",
        help="team sizes on the fitted vehicle models",
    )
    p.add_argument(
        "--unit-vehicles", default="3,5,8", help="team sizes flown with the unit law too"
    )
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--dt", type=float, default=0.05)
    args = p.parse_args(argv)
    out = Path(args.out)
    cfg = MissionConfig()
    seeds = parse_seeds(args.seeds)
    started = time.perf_counter()

    nf_rows = []
    for n in parse_counts(args.vehicles):
        nf_rows.append(summary_row(simulate("nf", n, seeds, cfg, args.duration, args.dt)))
    cmp_rows = []
    five: dict[str, BatchResult] = {}
    for n in parse_counts(args.compare_vehicles):
        for method in ("nf", "dnf", "fim"):
            res = simulate(method, n, seeds, cfg, args.duration, args.dt, record_every=20)
            cmp_rows.append(summary_row(res))
            if n == 5:
                five[method] = res
    if five:
        figure(five, out / "figures" / "comparison.png", cfg)
    models = model_results(parse_counts(args.model_vehicles), seeds, cfg, args.duration, args.dt)
    unit_runs = (("integrator", "reported"), *MODEL_RUNS)
    before = model_results(
        parse_counts(args.unit_vehicles), seeds, unit_law(cfg), args.duration, args.dt, unit_runs
    )
    wall = time.perf_counter() - started
    text = (
        "# Results (generated by `.venv/bin/python -m sitl.compare --out docs`)\n\n"
        f"Seeds {args.seeds}, duration {args.duration:g} s, dt {args.dt:g} s, b2 = "
        f"{cfg.radius_m:g} m, delta_1 = {cfg.collision_radius_m:g} m, v_max = "
        f"{cfg.max_speed_m_s:g} m/s, starts uniform in a {6 * cfg.radius_m:g} m square, "
        f"pairs >= {2 * cfg.collision_radius_m:g} m apart. Generated in {wall:.0f} s on "
        f"{platform.machine()} (Python {platform.python_version()}).\n\n"
        "## NF sweep\n\n"
        + markdown_table(nf_rows)
        + "\n## NF vs B0 vs B1, same starts\n\n"
        + markdown_table(cmp_rows)
        + "\n![comparison](figures/comparison.png)\n"
        + "\n## NF on the vehicle models fitted to real firmware\n\n"
        + MODEL_NOTE
        + model_table(models)
        + "\n## The first (unit) law on the same starts, for comparison\n\n"
        + UNIT_NOTE
        + model_table(before)
    )
    old = out / "results.md"
    if old.exists() and ESTIMATE_BEGIN in old.read_text():
        # Keep the target-estimate section that sitl.estimate_report writes.
        text += "\n" + ESTIMATE_BEGIN + old.read_text().split(ESTIMATE_BEGIN, 1)[1]
    (out / "results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
