"""The same flight under two control laws, side by side: one row per firmware, one column
per law (``--columns`` names them), each panel the horizontal trajectories from guidance
start with every reversal (system.md, "Smoothness metrics") marked, and the figures of
the flight in its title.

    .venv/bin/python -m sitl.before_after --out docs/figures/before_after.png \\
        "PX4 SIH" logs/px4-unit.mcap logs/px4-shaped.mcap \\
        "ArduCopter SITL" logs/ap-unit.mcap logs/ap-shaped.mcap
    .venv/bin/python -m sitl.before_after --out docs/figures/spacing_push.png \
        --columns "chord push (before)" "along the circle (after)" "PX4 SIH" A.mcap B.mcap

The logs are ``nf-sitl fly`` flight logs (docs/guidance.md, "Shaped command", says which
commands made the figure in the docs).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bridge.flightlog.analysis import FlightAnalysis, analyze_log
from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.reader import read_log
from bridge.guidance.smoothness import reversal_mask

COLUMNS = ("unit law (before)", "shaped law (after)")


def reversal_points(a: FlightAnalysis) -> tuple[np.ndarray, np.ndarray]:
    """(K,) vehicle indices and (K,) sample indices of the reversals' first samples."""
    samples, vehicles = np.nonzero(reversal_mask(a.t_s, a.vel_ne_m_s))
    return vehicles, samples


def _panel(ax: object, a: FlightAnalysis, title: str) -> None:
    m = a.metrics
    t0 = m.get("guidance_start_s") or 0.0
    keep = a.t_s >= t0
    tn, te = float(a.target_ne_m[0]), float(a.target_ne_m[1])
    ang = np.linspace(0.0, 2.0 * np.pi, 361)
    b2 = a.cfg.radius_m
    ax.plot(te + b2 * np.sin(ang), tn + b2 * np.cos(ang), "g--", lw=0.8)  # type: ignore[attr-defined]
    ax.plot([te], [tn], "r*", ms=10)  # type: ignore[attr-defined]
    for j in range(len(a.sysids)):
        q = a.q_ne_m[keep, j]
        (line,) = ax.plot(q[:, 1], q[:, 0], lw=1.0)  # type: ignore[attr-defined]
        ax.plot(q[0, 1], q[0, 0], "o", mfc="none", color=line.get_color())  # type: ignore[attr-defined]
        ax.plot(q[-1, 1], q[-1, 0], "o", color=line.get_color())  # type: ignore[attr-defined]
    veh, idx = reversal_points(a)
    sel = a.t_s[idx] >= t0
    if np.any(sel):
        p = a.q_ne_m[idx[sel], veh[sel]]
        ax.plot(p[:, 1], p[:, 0], "kx", ms=5, label="reversal")  # type: ignore[attr-defined]
        ax.legend(fontsize=7, loc="lower right")  # type: ignore[attr-defined]
    t_conv = m.get("t_conv_s")
    ratio = "never" if t_conv is None else f"{(t_conv - t0) / m['t_lb_s']:.2f}"
    held = m.get("held_speed_m_s")
    held_s = "-" if held is None else f"{held:.2f}"
    ax.set_title(  # type: ignore[attr-defined]
        f"{title}\nreversals {m['reversals']}, path {m['path_ratio']:.2f}, T/T_lb {ratio},\n"
        f"held {held_s} m/s, settled {m['settled']}, min {m['min_distance_m']:.1f} m",
        fontsize=9,
    )
    ax.set_aspect("equal", adjustable="datalim")  # type: ignore[attr-defined]
    ax.grid(True, alpha=0.3)  # type: ignore[attr-defined]


def figure(
    rows: Sequence[tuple[str, FlightAnalysis, FlightAnalysis]],
    columns: Sequence[str] = COLUMNS,
) -> Figure:
    """One row per (name, before, after), the two columns titled by ``columns``."""
    fig = Figure(figsize=(10, 5.0 * len(rows)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), 2, squeeze=False)
    for r, (name, before, after) in enumerate(rows):
        for c, a in enumerate((before, after)):
            _panel(axes[r][c], a, f"{name}: {columns[c]}")
            axes[r][c].set_xlabel("east [m]")
            axes[r][c].set_ylabel("north [m]")
    return fig


def plot(
    rows: Sequence[tuple[str, FlightAnalysis, FlightAnalysis]],
    out: Path,
    columns: Sequence[str] = COLUMNS,
) -> Path:
    figure(rows, columns).savefig(out, dpi=110)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sitl.before_after",
        description="Side-by-side trajectories of the same flight under two laws (by "
        "default the unit law and the shaped law), one row per firmware, reversals "
        "marked (docs/guidance.md).",
    )
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument(
        "--columns", nargs=2, metavar=("BEFORE", "AFTER"), default=list(COLUMNS),
        help=f"the two columns' titles (default {COLUMNS[0]!r}, {COLUMNS[1]!r})",
    )  # fmt: skip
    p.add_argument(
        "rows", nargs="+", metavar="NAME BEFORE.mcap AFTER.mcap",
        help="one or more triples: a row label, the before log, the after log",
    )  # fmt: skip
    args = p.parse_args(argv)
    if len(args.rows) % 3:
        print(
            f"before_after: error: rows come in triples NAME BEFORE.mcap AFTER.mcap; "
            f"got {len(args.rows)} values",
            file=sys.stderr,
        )
        return 2
    rows = []
    try:
        for i in range(0, len(args.rows), 3):
            name, before, after = args.rows[i : i + 3]
            rows.append((name, analyze_log(read_log(before)), analyze_log(read_log(after))))
    except (OSError, LogFormatError) as exc:
        print(f"before_after: error: {exc}", file=sys.stderr)
        return 2
    print(plot(rows, args.out, args.columns))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
