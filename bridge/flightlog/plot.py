"""Flight figure (matplotlib Agg canvas; no display needed).

Left: trajectories in the mission frame (east right, north up) with start/end markers, the
target and the sweet-spot circle. Right: eta_D, radial error, minimum pairwise distance
(with the collision radius) and horizontal speed of each vehicle over time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bridge.flightlog.analysis import FlightAnalysis


def plot_analysis(a: FlightAnalysis, path: str | Path, title: str = "") -> Path:
    """Write the figure of ``a`` to ``path`` (PNG by extension); returns the path."""
    # A bare Figure on an Agg canvas: no pyplot global state, works without a display.
    fig = Figure(figsize=(13, 7), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 3, width_ratios=[1.4, 1, 1])
    ax_xy = fig.add_subplot(grid[:, 0])
    ax_eta = fig.add_subplot(grid[0, 1])
    ax_rad = fig.add_subplot(grid[0, 2])
    ax_min = fig.add_subplot(grid[1, 1])
    ax_spd = fig.add_subplot(grid[1, 2])

    tn, te = float(a.target_ne_m[0]), float(a.target_ne_m[1])
    ang = np.linspace(0.0, 2.0 * np.pi, 361)
    b2 = a.cfg.radius_m
    ax_xy.plot(te + b2 * np.sin(ang), tn + b2 * np.cos(ang), "g--", lw=1, label="sweet spot")
    ax_xy.plot([te], [tn], "r*", ms=14, label="target")
    for j, sysid in enumerate(a.sysids):
        (line,) = ax_xy.plot(a.q_ne_m[:, j, 1], a.q_ne_m[:, j, 0], lw=1.2, label=f"vehicle {sysid}")
        ax_xy.plot(a.q_ne_m[0, j, 1], a.q_ne_m[0, j, 0], "o", color=line.get_color(), mfc="none")
        ax_xy.plot(a.q_ne_m[-1, j, 1], a.q_ne_m[-1, j, 0], "o", color=line.get_color())
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("east [m]")
    ax_xy.set_ylabel("north [m]")
    ax_xy.set_title("trajectories (o start, ● end)")
    ax_xy.grid(True, alpha=0.3)
    ax_xy.legend(fontsize=8, loc="best")

    t = a.t_s
    ax_eta.plot(t, a.series["eta_d"])
    ax_eta.axhline(0.999, color="k", ls=":", lw=0.8)
    ax_eta.set_ylim(-0.02, 1.02)
    ax_eta.set_title("bearing efficiency eta_D")
    ax_rad.semilogy(t, np.maximum(a.series["radial_error"], 1e-6))
    ax_rad.axhline(0.01, color="k", ls=":", lw=0.8)
    ax_rad.set_title("radial error max|r-b2|/b2")
    if a.q_ne_m.shape[1] > 1:
        ax_min.plot(t, a.series["min_distance_m"])
    ax_min.axhline(a.cfg.collision_radius_m, color="r", ls="--", lw=0.8, label="collision radius")
    ax_min.set_title("min pairwise distance [m]")
    ax_min.legend(fontsize=8)
    for j, sysid in enumerate(a.sysids):
        ax_spd.plot(t, a.speed_m_s[:, j], lw=0.8, label=str(sysid))
    ax_spd.axhline(a.cfg.max_speed_m_s, color="k", ls=":", lw=0.8)
    ax_spd.set_title("horizontal speed [m/s]")
    ax_spd.legend(fontsize=7, title="sysid", title_fontsize=7, ncol=2)
    for ax in (ax_eta, ax_rad, ax_min, ax_spd):
        ax.set_xlabel("time since mission start [s]")
        ax.grid(True, alpha=0.3)
    m = a.metrics
    summary = (
        f"eta_D {m['eta_d']:.4f}   radial err {m['radial_error']:.4f}   "
        f"spacing err {m['spacing_error_deg']:.2f} deg   min dist {m['min_distance_m']:.1f} m   "
        f"collisions {m['collisions']}   success {m['success']}"
    )
    fig.suptitle(f"{title}\n{summary}" if title else summary, fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=110)
    return out
