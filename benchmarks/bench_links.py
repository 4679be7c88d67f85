"""Fly the team through lossy, delayed links: a matrix of ``nf-sitl fly`` runs, one table.

Each cell flies ``--runs`` flights (impairment seeds 0..runs-1) of the default scenario
(5 mock PX4 vehicles) with ``--impair-autopilot`` and/or ``--impair-peers`` at one loss
and delay, at ``--speed`` with ``--strict-timeouts`` (every watchdog keeps its simulated
value, so the links meet the timeouts of a real-time flight), one flight at a time.
Every summary goes to ``--out`` (JSON lines) as it comes; the table is printed at the end
(``--table FILE`` reprints it from such a file).

    .venv/bin/python benchmarks/bench_links.py --out logs/links.jsonl   # ~50 flights
    .venv/bin/python benchmarks/bench_links.py --table logs/links.jsonl

Columns: success (criteria held and nf-log's success), T_conv / T_lb counted from
guidance start (median, range, of the successful flights), the closest pair over all
runs against delta_1 (the collision radius), collisions, autopilot failsafes (a vehicle
leaving OFFBOARD on the GCS stream), the bridges' link-loss and stale-position verdicts,
and whether every run kept up.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

DELTA_1_M = 5.0  # the default scenario's collision radius
JITTER_OF = {"0": "0", "100ms": "50ms"}

# (networks, loss, delay): "both" for every loss x delay, each network alone at 20 %.
LOSSES = ("0%", "5%", "20%", "40%")
DELAYS = ("0", "100ms")


def cells(which: str) -> list[tuple[str, str, str]]:
    """The matrix, the cases that matter most first (the table sorts them back)."""
    out: list[tuple[str, str, str]] = []
    if which in ("all", "both"):
        first = [("both", "20%", "100ms"), ("both", "40%", "100ms")]
        out += first + [
            ("both", loss, delay)
            for delay in DELAYS
            for loss in LOSSES
            if ("both", loss, delay) not in first
        ]
    if which in ("all", "alone"):
        out += [(net, "20%", "100ms") for net in ("autopilot", "peers")]
    return out


def parse_cell(text: str) -> tuple[str, str, str]:
    net, _, rest = text.partition(":")
    loss, _, delay = rest.partition(":")
    if net not in ("both", "autopilot", "peers") or loss not in LOSSES or delay not in DELAYS:
        raise SystemExit(
            f"--cell {text}: expected LINKS:LOSS:DELAY with LINKS both|autopilot|peers, "
            f"LOSS one of {', '.join(LOSSES)}, DELAY one of {', '.join(DELAYS)}"
        )
    return net, loss, delay


def _order(k: tuple[str, str, str]) -> tuple[int, int, int]:
    nets = ("both", "autopilot", "peers")
    return (nets.index(k[0]), DELAYS.index(k[2]), LOSSES.index(k[1]))


def spec(loss: str, delay: str) -> str:
    return f"loss={loss},delay={delay},jitter={JITTER_OF[delay]}"


def fly(net: str, loss: str, delay: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    s = spec(loss, delay)
    tmp = Path(tempfile.mkdtemp(prefix="links-", dir=args.logs))
    argv = [
        sys.executable, "-m", "sitl.cli", "fly", "--json", "--strict-timeouts",
        "--speed", str(args.speed), "--duration", str(args.duration),
        "--impair-seed", str(seed), "--out", str(tmp / "flight.mcap"),
    ]  # fmt: skip
    if net in ("both", "autopilot"):
        argv += ["--impair-autopilot", s]
    if net in ("both", "peers"):
        argv += ["--impair-peers", s]
    wall_limit = args.duration / args.speed * 1.5 + 120
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=wall_limit)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        return {"error": proc.stderr[-2000:], "net": net, "loss": loss, "delay": delay}
    d = json.loads(lines[-1])
    safety = d.get("bridge_safety_events", [])
    return {
        "net": net, "loss": loss, "delay": delay, "seed": seed, "spec": s,
        "success": d["success"], "t_conv_s": d.get("t_conv_s"), "t_lb_s": d.get("t_lb_s"),
        "guidance_start_s": d.get("guidance_start_s"),
        "min_distance_m": d.get("min_distance_m"), "collisions": d.get("collisions"),
        "failsafes": d.get("failsafes", []),
        "link_lost": sum("-> link_lost" in e for e in safety),
        "stale": sum("-> stale_position" in e for e in safety),
        "kept_up": d.get("kept_up"), "achieved_speed": d.get("achieved_speed"),
        "sim_time_s": d.get("sim_time_s"), "wall_time_s": d.get("wall_time_s"),
        "link_impairment": d.get("link_impairment"), "log": d.get("log"),
    }  # fmt: skip


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| links | loss | delay (sim) | success | T_conv/T_lb from guidance start, median "
        "(range) | closest pair m "
        "(delta_1 5) | collisions | failsafes | bridge link lost / stale | kept up |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    out = [head]
    keys: list[tuple[str, str, str]] = []
    for r in rows:
        k = (r["net"], r["loss"], r["delay"])
        if k not in keys:
            keys.append(k)
    for k in sorted(keys, key=_order):
        rs = [r for r in rows if (r["net"], r["loss"], r["delay"]) == k and "error" not in r]
        errors = sum(1 for r in rows if (r["net"], r["loss"], r["delay"]) == k and "error" in r)
        ok = [r for r in rs if r["success"]]
        ratios = sorted(
            (r["t_conv_s"] - r["guidance_start_s"]) / r["t_lb_s"]
            for r in ok
            if r["t_conv_s"] and r["t_lb_s"] and r["guidance_start_s"] is not None
        )
        ratio = (
            f"{statistics.median(ratios):.2f} ({ratios[0]:.2f}-{ratios[-1]:.2f})" if ratios else "-"
        )
        dmin = min(
            (r["min_distance_m"] for r in rs if r["min_distance_m"] is not None), default=None
        )
        delay = "0" if k[2] == "0" else f"{k[2]} +- {JITTER_OF[k[2]]}"
        out.append(
            f"| {k[0]} | {k[1]} | {delay} | {len(ok)}/{len(rs) + errors} | {ratio} | "
            f"{'-' if dmin is None else f'{dmin:.2f}'} | {sum(r['collisions'] or 0 for r in rs)} | "
            f"{sum(len(r['failsafes']) for r in rs)} | "
            f"{sum(r['link_lost'] for r in rs)} / {sum(r['stale'] for r in rs)} | "
            f"{'yes' if all(r['kept_up'] for r in rs) else 'no'} |"
        )
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cells", choices=("all", "both", "alone"), default="all")
    p.add_argument(
        "--cell", action="append", metavar="LINKS:LOSS:DELAY",
        help="fly only this cell (repeatable), e.g. both:40%%:100ms; LINKS both, autopilot "
        "or peers, DELAY 0 or 100ms",
    )  # fmt: skip
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--speed", type=float, default=2.0)
    p.add_argument("--duration", type=float, default=300.0, help="simulated s per flight")
    p.add_argument("--out", type=Path, default=Path("logs/links.jsonl"))
    p.add_argument("--logs", default="logs", help="where the flights' logs go")
    p.add_argument("--table", type=Path, help="only print the table of this JSON-lines file")
    args = p.parse_args()
    if args.table is not None:
        rows = [json.loads(ln) for ln in args.table.read_text().splitlines() if ln.strip()]
        print(table(rows))
        return 0
    os.makedirs(args.logs, exist_ok=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    print(f"load before: {os.getloadavg()}", file=sys.stderr)
    todo = cells(args.cells)
    if args.cell:
        todo = [parse_cell(c) for c in args.cell]
    for net, loss, delay in todo:
        for seed in range(args.runs):
            r = fly(net, loss, delay, seed, args)
            rows.append(r)
            with args.out.open("a") as f:
                f.write(json.dumps(r) + "\n")
            print(
                f"{net} {loss} {delay} seed {seed}: "
                + ("ERROR" if "error" in r else f"success={r['success']} t_conv={r['t_conv_s']} "
                   f"min={r['min_distance_m']:.2f} failsafes={len(r['failsafes'])} "
                   f"link_lost={r['link_lost']} stale={r['stale']} kept_up={r['kept_up']} "
                   f"load={os.getloadavg()[0]:.2f}"),
                file=sys.stderr, flush=True,
            )  # fmt: skip
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
