"""Calibration of the mock's vehicle models against recorded firmware traces.

Input: the traces ``nf-sitl calibrate`` wrote (docs/calibration/*.json, format
``sitl.calibrate.TRACE_FORMAT``). Everything here runs without firmware:

* ``replay(model, trace)``: the trace's command schedule flown by the mock's own physics
  (``mock_autopilot.physics.advance`` with the model), sampled at the trace's times;
* ``errors(trace, vel)``: per manoeuvre (step_up, turn, step_down), the RMS over the
  segment of the horizontal velocity error |v_model - v_real|, as a fraction of the
  step size STEP_M_S (the acceptance bound is ACCEPT = 15 %);
* ``hover_noise(trace)``: the spread of the reported position at hover;
* ``fit(trace)``: the model parameters that minimise the errors (what PRESETS hold);
* ``python -m sitl.calibration report``: the table and docs/figures/calibration.png.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mock_autopilot import physics
from mock_autopilot.dynamics import PRESETS, Dynamics, Wander, XYState, wander_ne

Array = NDArray[np.float64]

MANOEUVRES = ("step_up", "turn", "step_down")
STEP_M_S = 3.0
ACCEPT = 0.15
#: Hover statistics skip the first seconds of the hover segment (the climb settling).
HOVER_SKIP_S = 5.0
CAL_DIR = Path(__file__).resolve().parent.parent / "docs" / "calibration"
#: preset name -> the recorded firmware flights it is fitted to (the first is the one
#: drawn in the figure); each is a separate boot of the firmware.
TRACES = {
    "px4-sih": ("px4-sih.json", "px4-sih-2.json", "px4-sih-3.json", "px4-sih-long-hover.json"),
    "arducopter-sitl": ("arducopter-sitl.json", "arducopter-sitl-2.json"),
}


def firmware_traces(name: str, cal_dir: Path | None = None) -> list[Trace]:
    """The committed firmware flights of preset ``name`` that are present."""
    d = CAL_DIR if cal_dir is None else cal_dir
    return [load(d / f) for f in TRACES[name] if (d / f).exists()]


@dataclass(frozen=True)
class Trace:
    """A recorded flight: segments and samples (K,) / (K, 2) in the vehicle's clock."""

    sim: str
    dynamics: str
    segments: tuple[dict[str, Any], ...]
    t_s: Array
    pos_ne_m: Array
    vel_ne_m_s: Array

    def segment(self, name: str) -> dict[str, Any]:
        for seg in self.segments:
            if seg["name"] == name:
                return seg
        raise KeyError(name)

    def window(self, name: str, skip_s: float = 0.0) -> NDArray[np.bool_]:
        seg = self.segment(name)
        t0 = float(seg["t0_s"])
        return (self.t_s >= t0 + skip_s) & (self.t_s < t0 + float(seg["duration_s"]))


def load(path: str | Path) -> Trace:
    doc = json.loads(Path(path).read_text())
    s = doc["samples"]
    return Trace(
        sim=doc["sim"],
        dynamics=doc["dynamics"],
        segments=tuple(doc["segments"]),
        t_s=np.asarray(s["t_s"], dtype=np.float64),
        pos_ne_m=np.column_stack([s["north_m"], s["east_m"]]).astype(np.float64),
        vel_ne_m_s=np.column_stack([s["vn_m_s"], s["ve_m_s"]]).astype(np.float64),
    )


def replay(model: Dynamics, trace: Trace) -> Array:
    """Velocity (K, 2) the mock's physics gives under the trace's commands.

    Starts in the air at the first sample's measured velocity (steady), then flies each
    segment's command from its start time; sampled at ``trace.t_s``.
    """
    v0 = trace.vel_ne_m_s[0]
    st = XYState.steady(model, v0)
    state = physics.VehicleState(
        down_m=-10.0, vn_m_s=float(v0[0]), ve_m_s=float(v0[1]), on_ground=False,
        ref_n_m_s=float(st.ref[0]), ref_e_m_s=float(st.ref[1]),
        slow_n_m_s=float(st.slow[0]), slow_e_m_s=float(st.slow[1]),
    )  # fmt: skip
    starts = [float(seg["t0_s"]) for seg in trace.segments]
    cmds = [tuple(seg["vel_ne_m_s"]) for seg in trace.segments]
    out = np.empty((trace.t_s.size, 2))
    t = float(trace.t_s[0])
    for k, t_next in enumerate(trace.t_s):
        while t < t_next:
            i = max(0, int(np.searchsorted(starts, t, side="right")) - 1)
            boundary = starts[i + 1] if i + 1 < len(starts) else math.inf
            t_end = min(float(t_next), boundary)
            cmd = physics.Command(vn_m_s=cmds[i][0], ve_m_s=cmds[i][1])
            physics.advance(state, cmd, t_end - t, model=model)
            t = t_end
        out[k] = (state.vn_m_s, state.ve_m_s)
    return out


def errors(trace: Trace, vel_ne_m_s: Array) -> dict[str, float]:
    """RMS of |v - v_real| over each manoeuvre's segment, as a fraction of STEP_M_S."""
    err = np.linalg.norm(vel_ne_m_s - trace.vel_ne_m_s, axis=1)
    return {
        name: float(np.sqrt(np.mean(err[trace.window(name)] ** 2)) / STEP_M_S)
        for name in MANOEUVRES
    }


def resample(other: Trace, trace: Trace) -> Array:
    """``other``'s velocity at ``trace``'s times, segment by segment (aligned at each
    segment's start, since two flights' clocks differ)."""
    out = np.full((trace.t_s.size, 2), np.nan)
    for seg in trace.segments:
        mine = trace.window(seg["name"])
        theirs = other.window(seg["name"])
        rel = trace.t_s[mine] - float(seg["t0_s"])
        rel_o = other.t_s[theirs] - float(other.segment(seg["name"])["t0_s"])
        for axis in (0, 1):
            out[mine, axis] = np.interp(rel, rel_o, other.vel_ne_m_s[theirs, axis])
    return out


def hover_noise(t_s: Array, pos_ne_m: Array) -> dict[str, float]:
    """Spread of a hover position record (K,), (K, 2): ``std_m``, the RMS over both axes
    of the deviation from the window mean; ``white_m``, the same after removing a 1 s
    moving average (the fast, report-to-report part)."""
    dev = pos_ne_m - pos_ne_m.mean(axis=0)
    rate = (t_s.size - 1) / max(float(t_s[-1] - t_s[0]), 1e-9)
    width = max(1, round(rate))
    kernel = np.ones(width) / width
    smooth = np.column_stack([np.convolve(pos_ne_m[:, a], kernel, mode="same") for a in (0, 1)])
    half = width // 2 + 1
    fast = (pos_ne_m - smooth)[half:-half] if t_s.size > 2 * half + 2 else dev
    return {
        "std_m": float(np.sqrt(np.mean(dev**2))),
        "white_m": float(np.sqrt(np.mean(fast**2))),
    }


def trace_hover_noise(trace: Trace) -> dict[str, float]:
    w = trace.window("hover", HOVER_SKIP_S)
    return hover_noise(trace.t_s[w], trace.pos_ne_m[w])


def model_hover_std(model: Dynamics, trace: Trace, instances: int = 200) -> float:
    """Mean over ``instances`` vehicles of ``std_m`` of the model's reported hover
    position (wander only; the white part is a few mm) over the trace's hover window."""
    w = trace.window("hover", HOVER_SKIP_S)
    t = trace.t_s[w]
    if model.wander_m == 0.0:
        return 0.0
    wander = Wander(model, [0], instances)
    # (instances, 2, terms, samples) -> (instances, samples, 2)
    phase = wander.omega[0, ..., None] * t + wander.phase[0, ..., None]
    p = wander.amp * np.cos(phase).sum(axis=2).transpose(0, 2, 1)
    return float(np.mean([hover_noise(t, p[i])["std_m"] for i in range(instances)]))


# ---------------------------------------------------------------------- fitting
_FREE = ("accel_max_m_s2", "tau_s", "fast_gain", "tau_slow_s")


def fit(traces: Sequence[Trace], start: Dynamics, max_iter: int = 400) -> Dynamics:
    """Least squares (Nelder-Mead on log-parameters) of the manoeuvre errors of all
    ``traces`` together."""
    from scipy.optimize import minimize

    def build(x: Array) -> Dynamics:
        a, tau, g, tau_slow = np.exp(x)
        return replace(
            start, accel_max_m_s2=float(a), tau_s=float(tau),
            fast_gain=float(min(g, 1.0)), tau_slow_s=float(max(tau_slow, 0.1)),
        )  # fmt: skip

    def cost(x: Array) -> float:
        model = build(x)
        return float(sum(e * e for tr in traces for e in errors(tr, replay(model, tr)).values()))

    x0 = np.log([getattr(start, f) for f in _FREE])
    res = minimize(cost, x0, method="Nelder-Mead", options={"maxiter": max_iter, "xatol": 1e-3})
    return build(res.x)


# ---------------------------------------------------------------------- report
def report_rows(cal_dir: Path = CAL_DIR) -> list[dict[str, Any]]:
    """One row per (preset, manoeuvre): RMS error of the preset's physics against each
    firmware flight, of the mock flown over MAVLink (if its trace is there) against the
    first flight, and of the integrator against the first flight."""
    rows = []
    for name in TRACES:
        flights = firmware_traces(name, cal_dir)
        model = PRESETS[name]
        e_model = [errors(tr, replay(model, tr)) for tr in flights]
        e_int = errors(flights[0], replay(PRESETS["integrator"], flights[0]))
        mock_path = cal_dir / f"mock-{name}.json"
        e_mock = (
            errors(flights[0], resample(load(mock_path), flights[0]))
            if mock_path.exists()
            else None
        )
        for m in MANOEUVRES:
            rows.append(
                {
                    "preset": name,
                    "manoeuvre": m,
                    "rms_preset": [e[m] for e in e_model],
                    "rms_mock_mavlink": None if e_mock is None else e_mock[m],
                    "rms_integrator": e_int[m],
                }
            )
    return rows


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    lines = [
        "| preset | manoeuvre | preset's physics vs each firmware flight | "
        "mock over MAVLink vs flight 1 | integrator vs flight 1 |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        each = " / ".join(_pct(v) for v in r["rms_preset"])
        lines.append(
            f"| {r['preset']} | {r['manoeuvre']} | {each} | "
            f"{_pct(r['rms_mock_mavlink'])} | {_pct(r['rms_integrator'])} |"
        )
    return "\n".join(lines)


STEP_TIMES_S = (0.5, 1.0, 2.0, 5.0, 9.95)


def speed_after(trace: Trace, vel: Array, manoeuvre: str, axis: int) -> list[float]:
    """Velocity component ``axis`` at STEP_TIMES_S after the start of ``manoeuvre``."""
    seg = trace.segment(manoeuvre)
    out = []
    for dt in STEP_TIMES_S:
        k = int(np.searchsorted(trace.t_s, float(seg["t0_s"]) + dt))
        out.append(float(vel[min(k, len(vel) - 1), axis]))
    return out


def step_table(cal_dir: Path = CAL_DIR) -> str:
    """Speed along the command after 0.5, 1, 2, 5 and 10 s of each step, per firmware
    flight and for the preset (replayed on flight 1's commands)."""
    lines = [
        "| vehicle | manoeuvre | 0.5 s | 1 s | 2 s | 5 s | 10 s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in TRACES:
        flights = firmware_traces(name, cal_dir)
        series = [(f"{tr.sim} flight {i + 1}", tr, tr.vel_ne_m_s) for i, tr in enumerate(flights)]
        series.append((f"preset {name}", flights[0], replay(PRESETS[name], flights[0])))
        for m, axis in (("step_up", 0), ("step_down", 1)):
            for label, tr, vel in series:
                cells = " | ".join(f"{v:.2f}" for v in speed_after(tr, vel, m, axis))
                lines.append(f"| {label} | {m} ({'north' if axis == 0 else 'east'}) | {cells} |")
    return "\n".join(lines)


def noise_table(cal_dir: Path = CAL_DIR) -> str:
    lines = [
        "| vehicle | hover position std per flight | its fast part | preset (mean of 200) |",
        "|---|---|---|---|",
    ]
    for name in TRACES:
        flights = firmware_traces(name, cal_dir)
        noise = [trace_hover_noise(tr) for tr in flights]
        std = " / ".join(f"{n['std_m']:.3f} m" for n in noise)
        fast = " / ".join(f"{n['white_m']:.3f} m" for n in noise)
        model = f"{model_hover_std(PRESETS[name], flights[0]):.3f} m"
        lines.append(f"| {flights[0].sim} / {name} | {std} | {fast} | {model} |")
    return "\n".join(lines)


def figure(path: Path, cal_dir: Path = CAL_DIR) -> None:
    """Real vs preset (and the mock over MAVLink) for each manoeuvre, both stacks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(TRACES), 4, figsize=(17, 4.3 * len(TRACES)), squeeze=False)
    for row, name in enumerate(TRACES):
        flights = firmware_traces(name, cal_dir)
        real = flights[0]
        sim = replay(PRESETS[name], real)
        mock_path = cal_dir / f"mock-{name}.json"
        mock = resample(load(mock_path), real) if mock_path.exists() else None
        others = [resample(tr, real) for tr in flights[1:]]
        for col, m in enumerate(MANOEUVRES):
            ax = axes[row][col]
            w = real.window(m)
            t = real.t_s[w] - float(real.segment(m)["t0_s"])
            for k, o in enumerate(others):
                for axis in (0, 1):
                    label = "other flights" if axis == 0 and k == 0 else None
                    ax.plot(t, o[w, axis], color="0.75", lw=0.8, label=label)
            for axis, label, colour in ((0, "v north", "tab:blue"), (1, "v east", "tab:red")):
                ax.plot(t, real.vel_ne_m_s[w, axis], color=colour, lw=1.6,
                        label=f"{label}, {real.sim}")  # fmt: skip
                ax.plot(t, sim[w, axis], color=colour, ls="--", lw=1.4,
                        label=f"{label}, preset")  # fmt: skip
                if mock is not None:
                    ax.plot(t, mock[w, axis], color="k", ls=":", lw=1.0,
                            label="mock over MAVLink" if axis == 0 else None)  # fmt: skip
            e = errors(real, sim)[m]
            ax.set_title(f"{real.sim} vs {name}: {m}, RMS {100 * e:.1f} % of 3 m/s", fontsize=10)
            ax.set_xlabel("s after the command")
            ax.set_ylabel("m/s")
            ax.set_ylim(-0.5, 3.5)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.legend(fontsize=7, loc="center right")
        ax = axes[row][3]
        # The longest hover of the preset's flights (PX4: the 180 s one).
        hover = max(flights, key=lambda tr: float(tr.segment("hover")["duration_s"]))
        w = hover.window("hover", HOVER_SKIP_S)
        t = hover.t_s[w]
        dev = hover.pos_ne_m[w] - hover.pos_ne_m[w].mean(axis=0)
        model = PRESETS[name]
        wand = np.stack([wander_ne(model, 0, 0, float(tt)) for tt in t])
        wand -= wand.mean(axis=0)
        ax.plot(t - t[0], dev[:, 0], color="tab:blue", label=f"north, {real.sim}")
        ax.plot(t - t[0], dev[:, 1], color="tab:red", label=f"east, {real.sim}")
        ax.plot(t - t[0], wand[:, 0], color="tab:blue", ls="--", label="north, preset (seed 0)")
        ax.plot(t - t[0], wand[:, 1], color="tab:red", ls="--", label="east, preset (seed 0)")
        noise = trace_hover_noise(hover)
        ax.set_title(
            f"{real.sim}: position at hover, {t[-1] - t[0]:.0f} s, std {noise['std_m']:.3f} m",
            fontsize=10,
        )
        ax.set_xlabel("s")
        ax.set_ylabel("m about the mean")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.calibration", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit", help="fit a preset's parameters to its firmware flights")
    f.add_argument("preset", choices=sorted(TRACES))
    r = sub.add_parser("report", help="print the tables and write the figure")
    r.add_argument("--figure", default="docs/figures/calibration.png")
    args = p.parse_args(argv)
    if args.cmd == "fit":
        flights = firmware_traces(args.preset)
        start = PRESETS[args.preset]
        if start.fast_gain >= 1.0:
            start = replace(start, fast_gain=0.95, tau_slow_s=5.0)
        best = fit(flights, start)
        print({f: round(getattr(best, f), 3) for f in _FREE})
        for tr in flights:
            print({k: round(v, 4) for k, v in errors(tr, replay(best, tr)).items()})
        noise = [trace_hover_noise(tr)["std_m"] for tr in flights]
        unit = model_hover_std(replace(best, wander_m=1.0), flights[0])
        print({"hover_std_m": noise, "wander_m": round(float(np.mean(noise)) / unit, 3)})
        return 0
    print(markdown_table(report_rows()))
    print()
    print(step_table())
    print()
    print(noise_table())
    figure(Path(args.figure))
    return 0


if __name__ == "__main__":
    sys.exit(main())
