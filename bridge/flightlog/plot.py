"""Flight figure (matplotlib Agg canvas; no display needed).

Left: trajectories in the mission frame (east right, north up) with start/end markers, the
target (and the path of a moving one) and the sweet-spot circle. Right: eta_D, radial
error, minimum pairwise distance (with the collision radius) and horizontal speed of each
vehicle over time. A log with target estimates adds each vehicle's final estimate to the
map and a bottom-right panel: the estimate error |x_hat - x| of each vehicle and the
PCRLB over time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bridge.flightlog.analysis import FlightAnalysis


def _fmt(v: object) -> str:
    return "n/a" if not isinstance(v, (int, float)) or not np.isfinite(v) else f"{v:.3g}"


def _draw_estimate(ax: Any, est: Any, ellipses: int = 5) -> None:
    """One bridge's estimate on the map: its path from the prior and 2-sigma ellipses at
    a few times, spaced evenly in log time, shrinking as the ranges come in."""
    from matplotlib.patches import Ellipse

    ne = est.ne_m
    ax.plot(ne[:, 1], ne[:, 0], "k-", lw=0.7, alpha=0.6, label=f"estimate ({est.sysid})")
    t = est.t_s - est.t_s[0] + 1.0
    picks = np.unique(np.searchsorted(t, np.geomspace(1.0, t[-1], ellipses)).clip(0, t.size - 1))
    for k in picks:
        # The NE covariance drawn on east (x), north (y) axes.
        c = est.cov_ne_m2[k][::-1, ::-1]
        w, v = np.linalg.eigh(c)
        angle = float(np.degrees(np.arctan2(v[1, 1], v[0, 1])))
        width, height = 4.0 * np.sqrt(np.maximum(w[::-1], 0.0))
        ax.add_patch(Ellipse((ne[k, 1], ne[k, 0]), width, height, angle=angle,
                             fill=False, color="k", lw=0.8, alpha=0.7))  # fmt: skip


def plot_analysis(a: FlightAnalysis, path: str | Path, title: str = "") -> Path:
    """Write the figure of ``a`` to ``path`` (PNG by extension); returns the path."""
    # A bare Figure on an Agg canvas: no pyplot global state, works without a display.
    trk = a.tracking
    rows = 2 if trk is None else 3
    fig = Figure(figsize=(13, 7 if trk is None else 10), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(rows, 3, width_ratios=[1.4, 1, 1])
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
    if a.truth_ne_m is not None:
        ax_xy.plot(a.truth_ne_m[:, 1], a.truth_ne_m[:, 0], "r:", lw=1, label="target path")
    for j, sysid in enumerate(a.sysids):
        (line,) = ax_xy.plot(a.q_ne_m[:, j, 1], a.q_ne_m[:, j, 0], lw=1.2, label=f"vehicle {sysid}")
        ax_xy.plot(a.q_ne_m[0, j, 1], a.q_ne_m[0, j, 0], "o", color=line.get_color(), mfc="none")
        ax_xy.plot(a.q_ne_m[-1, j, 1], a.q_ne_m[-1, j, 0], "o", color=line.get_color())
        if trk is not None and sysid in trk.estimates:
            x_hat = trk.estimates[sysid].ne_m[-1]
            ax_xy.plot(x_hat[1], x_hat[0], "x", color=line.get_color(), ms=9, mew=2)
    if trk is not None and trk.estimates:
        _draw_estimate(ax_xy, next(iter(trk.estimates.values())))
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("east [m]")
    ax_xy.set_ylabel("north [m]")
    ax_xy.set_title(
        "trajectories (o start, ● end, x final estimate)"
        if trk is None
        else "trajectories; one bridge's estimate, 2-sigma ellipses"
    )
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
    panels = [ax_eta, ax_rad, ax_min, ax_spd]
    m = a.metrics
    summary = (
        f"eta_D {m['eta_d']:.4f}   radial err {m['radial_error']:.4f}   "
        f"spacing err {m['spacing_error_deg']:.2f} deg   min dist {m['min_distance_m']:.1f} m   "
        f"collisions {m['collisions']}   success {m['success']}"
    )
    if trk is not None:
        ax_est = fig.add_subplot(grid[2, 1:])
        for sysid, err in trk.error_m.items():
            ax_est.semilogy(
                trk.estimates[sysid].t_s, np.maximum(err, 1e-4), lw=0.9, label=str(sysid)
            )
        if trk.pcrlb_m.size:
            ax_est.semilogy(trk.pcrlb_t_s, trk.pcrlb_m, "k--", lw=1.2, label="PCRLB")
        ax_est.set_title("target estimate error |x_hat - x| [m]")
        ax_est.legend(fontsize=7, title="sysid", title_fontsize=7, ncol=3)
        panels.append(ax_est)
        summary += (
            f"\ntarget error {_fmt(m.get('target_error_m'))} m   "
            f"PCRLB {_fmt(m.get('pcrlb_m'))} m   NEES {_fmt(m.get('nees'))}   "
            f"spread {_fmt(m.get('estimate_spread_m'))} m"
        )
    for ax in panels:
        ax.set_xlabel("time since mission start [s]")
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"{title}\n{summary}" if title else summary, fontsize=10)
    out = Path(path)
    fig.savefig(out, dpi=110)
    return out
