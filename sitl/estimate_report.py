"""Measure the target-estimate batch figures and write them into docs/results.md.

    .venv/bin/python -m sitl.estimate_report --targets 1,2,3 [--seeds 0:100] [--out docs]

Target 1: fixed target, truth from a 30 m prior, N in {2,3,4,5,8,12}, 600 s.
Target 2: the paper's premise, NF vs B0 (dnf) vs B1 (fim), N in {3,5,8}, 300 s: the time
until the target error stays below 1 m and the error at 300 s; docs/figures/estimate_premise.png.
Target 3: moving target, N in {3,5,8}, 600 s: 1 and 3 m/s in a random direction, and 2 m/s
turning at 3 deg/s; docs/figures/estimate_moving.png.

Each target's aggregates are cached as JSON in ``--cache`` (so targets can be run one at a
time, sequentially, on a shared machine); the markdown between the ESTIMATE markers of
results.md is rewritten from every cached target.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from bridge.guidance import MissionConfig
from sitl.batch import parse_counts, parse_seeds, simulate
from sitl.tracking import EstimateSpec, TargetMotion, pooled

BEGIN = "<!-- ESTIMATE:BEGIN (sitl.estimate_report) -->"
END = "<!-- ESTIMATE:END -->"

# Target 3 scenarios: (label, speed m/s, turn deg/s). One filter for all three: the
# defaults of EstimateSpec (coordinated turn).
MOVING = (
    ("1 m/s", 1.0, 0.0),
    ("3 m/s", 3.0, 0.0),
    ("2 m/s, 3 deg/s turn", 2.0, 3.0),
)


def _stats(values: list[float | None]) -> dict[str, Any]:
    got = [v for v in values if v is not None]
    return {
        "count": len(got),
        "median": float(np.median(got)) if got else math.nan,
        "p90": float(np.percentile(got, 90)) if got else math.nan,
        "max": float(max(got)) if got else math.nan,
    }


def target1(seeds: list[int], cfg: MissionConfig, counts: list[int]) -> dict[str, Any]:
    rows = []
    for n in counts:
        t0 = time.perf_counter()
        res = simulate("nf", n, seeds, cfg, 600.0, 0.05, tracking=EstimateSpec())
        recs = res.records()
        row = {"n": n, "runs": len(recs), "success": sum(r["success"] for r in recs)}
        row |= pooled(res)
        row["t_decided_s"] = res.tracking.t_decided_s if res.tracking else None
        row["reseeds"] = sum(r["reseeds"] for r in recs)
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
    return {"rows": rows}


def target2(
    seeds: list[int], cfg: MissionConfig, counts: list[int], fig_path: Path
) -> dict[str, Any]:
    rows = []
    series: dict[str, Any] = {}
    for n in counts:
        for method in ("nf", "dnf", "fim"):
            res = simulate(method, n, seeds, cfg, 300.0, 0.05, tracking=EstimateSpec())
            recs = res.records()
            at = [r["target_error_m"] for r in recs]  # the run ends at 300 s
            row = {
                "method": method,
                "n": n,
                "runs": len(recs),
                "success": sum(r["success"] for r in recs),
                "t_below_1m": _stats([r["t_error_below_1m_s"] for r in recs]),
                "error_300s_rms_m": float(np.sqrt(np.mean(np.square(at)))),
                "error_300s_median_m": float(np.median(at)),
                "pcrlb_300s_rms_m": float(np.sqrt(np.mean([r["pcrlb_m"] ** 2 for r in recs]))),
                "eta_d_median": float(np.median([r["eta_d"] for r in recs])),
            }
            rows.append(row)
            if n == 5 and res.tracking is not None:
                series[method] = (res.tracking.t_s, res.tracking.error_m, res.tracking.pcrlb_m)
    if series:
        premise_figure(series, fig_path)
    return {"rows": rows}


LABELS = {"nf": "NF (this project)", "dnf": "B0: DNF, no spacing", "fim": "B1: ascent on log det"}


def premise_figure(series: dict[str, Any], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    for method, (t, err, bnd) in series.items():
        med = np.median(err, axis=0)
        lo, hi = np.percentile(err, [10, 90], axis=0)
        (line,) = axes[0].semilogy(t, med, label=LABELS[method])
        axes[0].fill_between(t, lo, hi, alpha=0.15, color=line.get_color())
        axes[1].semilogy(t, np.median(bnd, axis=0), color=line.get_color(), label=LABELS[method])
    axes[0].axhline(1.0, color="k", lw=0.8, ls="--")
    axes[0].set_title("target error |x_hat - x|, N = 5 (median, 10-90 % band)")
    axes[1].set_title("PCRLB sqrt(trace), N = 5 (median)")
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.set_ylabel("m")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def target3(
    seeds: list[int], cfg: MissionConfig, counts: list[int], fig_path: Path
) -> dict[str, Any]:
    rows = []
    series: dict[str, Any] = {}
    for label, speed, turn in MOVING:
        for n in counts:
            spec = EstimateSpec(
                motion=TargetMotion((speed, 0.0), math.radians(turn), random_direction=True)
            )
            res = simulate("nf", n, seeds, cfg, 600.0, 0.05, tracking=spec)
            recs = res.records()
            fr = [r["met_fraction"] for r in recs]
            row = {"case": label, "model": spec.motion_model, "n": n, "runs": len(recs)}
            row["reseeds"] = sum(r["reseeds"] for r in recs)
            row |= pooled(res)
            row["success"] = sum(r["success"] for r in recs)
            row["converged"] = sum(r["t_first_met_s"] is not None for r in recs)
            row["met_fraction_median"] = float(np.median(fr))
            row["runs_met_90"] = sum(f >= 0.9 for f in fr)
            rows.append(row)
            if n == 5 and res.tracking is not None:
                tr = res.tracking
                series[label] = (tr.t_s, tr.error_m, tr.pcrlb_m, tr.met)
    if series:
        moving_figure(series, fig_path)
    return {"rows": rows}


def moving_figure(series: dict[str, Any], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    for label, (t, err, bnd, met) in series.items():
        (line,) = axes[0].semilogy(t, np.sqrt(np.mean(err**2, axis=0)), label=f"{label}: RMSE")
        axes[0].semilogy(
            t, np.sqrt(np.mean(bnd**2, axis=0)), ls="--", color=line.get_color(), label="PCRLB"
        )
        axes[1].plot(t, np.mean(met, axis=0), color=line.get_color(), label=label)
    axes[0].set_title("moving target, N = 5: position RMSE over runs and the PCRLB")
    axes[0].set_ylabel("m")
    axes[0].set_ylim(0.05, 50)
    axes[1].set_title("fraction of runs meeting the criteria about the true target")
    axes[1].set_ylim(0, 1.02)
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _f(v: Any, d: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.{d}f}" if isinstance(v, float) else str(v)


def markdown(results: dict[str, Any], seeds: str) -> str:
    out = [BEGIN, "", "## Target estimate from ranges (batch)", ""]
    out.append(
        f"Generated by `.venv/bin/python -m sitl.estimate_report --seeds {seeds}`. Truth drawn "
        "from N(0, 30^2 I) per seed, starts as in the sweep (around the prior mean), 10 Hz "
        "slant ranges from 20 m altitude, dt 0.05 s. Every figure is about the TRUE target."
    )
    if "1" in results:
        out += [
            "",
            "### Target 1: fixed target, 600 s",
            "",
            "| N | success | RMS target_error_m | RMS pcrlb_m | ratio (<= 1.25) | mean NEES "
            "([1.62, 2.42]) | bank decided at (s) | re-seeds |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in results["1"]["rows"]:
            out.append(
                f"| {r['n']} | {r['success']}/{r['runs']} | {_f(r['target_error_rms_m'], 4)} | "
                f"{_f(r['pcrlb_rms_m'], 4)} | {_f(r['error_over_pcrlb'])} | "
                f"{_f(r['nees_mean'], 2)} | {_f(r['t_decided_s'], 1)} | {r['reseeds']} |"
            )
    if "2" in results:
        out += [
            "",
            "### Target 2: the paper's premise, same starts and estimator, 300 s",
            "",
            "| method | N | time until error stays < 1 m: median / p90 / max (s) | runs below "
            "1 m at 300 s | error at 300 s RMS / median (m) | PCRLB at 300 s RMS (m) | "
            "eta_D median |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in results["2"]["rows"]:
            t = r["t_below_1m"]
            out.append(
                f"| {r['method']} | {r['n']} | {_f(t['median'], 1)} / {_f(t['p90'], 1)} / "
                f"{_f(t['max'], 1)} | {t['count']}/{r['runs']} | "
                f"{_f(r['error_300s_rms_m'], 4)} / {_f(r['error_300s_median_m'], 4)} | "
                f"{_f(r['pcrlb_300s_rms_m'], 4)} | {_f(r['eta_d_median'], 4)} |"
            )
        out += ["", "![target error over time](figures/estimate_premise.png)"]
    if "3" in results:
        out += [
            "",
            "### Target 3: moving target, 600 s",
            "",
            "After the first time the mission criteria hold about the true target: the fraction "
            "of samples they hold (target >= 0.9), and the position RMSE against the RMS PCRLB "
            "over the same samples (target ratio <= 1.3). One filter for every case: "
            "coordinated turn, q_a = 1e-4 m^2/s^3, q_w = 1e-8 rad^2/s^3.",
            "",
            "| case | N | converged | criteria held: mean / median / min | runs "
            ">= 90 % | RMSE / PCRLB after convergence (m) | ratio | final NEES mean | "
            "success at the end | re-seeds |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in results["3"]["rows"]:
            ratio = (
                r["rmse_after_m"] / r["pcrlb_rms_after_m"] if r["pcrlb_rms_after_m"] else math.nan
            )
            out.append(
                f"| {r['case']} | {r['n']} | {r['converged']}/{r['runs']} | "
                f"{_f(r['met_fraction_mean'])} / {_f(r['met_fraction_median'])} / "
                f"{_f(r['met_fraction_min'])} | {r['runs_met_90']}/{r['runs']} | "
                f"{_f(r['rmse_after_m'], 4)} / {_f(r['pcrlb_rms_after_m'], 4)} | {_f(ratio)} | "
                f"{_f(r['nees_mean'], 2)} | {r['success']}/{r['runs']} | {r['reseeds']} |"
            )
        out += ["", "![moving target](figures/estimate_moving.png)"]
    out += ["", END, ""]
    return "\n".join(out)


def write_section(results_md: Path, section: str) -> None:
    """Replace the marked section of results.md (append it if absent)."""
    text = results_md.read_text() if results_md.exists() else ""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1].lstrip("\n")
        text = head + section + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section
    results_md.write_text(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--targets", default="1,2,3")
    p.add_argument("--seeds", default="0:100")
    p.add_argument("--out", default="docs")
    p.add_argument("--cache", default="docs/estimate_results.json")
    args = p.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    cfg = MissionConfig()
    out = Path(args.out)
    cache = Path(args.cache)
    results: dict[str, Any] = json.loads(cache.read_text()) if cache.exists() else {}
    for target in parse_counts(args.targets):
        t0 = time.perf_counter()
        if target == 1:
            results["1"] = target1(seeds, cfg, [2, 3, 4, 5, 8, 12])
        elif target == 2:
            results["2"] = target2(seeds, cfg, [3, 5, 8], out / "figures" / "estimate_premise.png")
        elif target == 3:
            results["3"] = target3(seeds, cfg, [3, 5, 8], out / "figures" / "estimate_moving.png")
        results[str(target)]["wall_s"] = time.perf_counter() - t0
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(results, indent=1))
        print(f"target {target}: {results[str(target)]['wall_s']:.0f} s", flush=True)
    section = markdown(results, args.seeds)
    write_section(out / "results.md", section)
    print(section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
