"""Regression check: feed the recorded guidance inputs through today's ``nf_step``.

Each ``/vehicle/<sysid>/guidance`` message holds the exact inputs the bridge gave
``nf_step`` (own position, the neighbours it heard, the silent peers it still avoids,
the target) and the outputs it got.
JSON stores floats with ``repr``, which round-trips float64 exactly, so an unchanged build
reproduces every recorded command bit for bit: the report's differences are then 0.0.
The configuration is rebuilt from the ``mission`` metadata (every ``MissionConfig`` field
found there).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge.flightlog.analysis import mission_config
from bridge.flightlog.errors import LogFormatError
from bridge.flightlog.reader import FlightLog, bad_message
from bridge.guidance import nf_step

_GUIDANCE_TOPIC = re.compile(r"^/vehicle/(\d+)/guidance$")


@dataclass(frozen=True)
class RerunReport:
    """Differences between recomputed and recorded commands (norm of the velocity
    difference, m/s) and navigation-function values, over ``steps`` recorded steps."""

    steps: int
    vehicles: list[int]
    max_vel_diff_m_s: float
    mean_vel_diff_m_s: float
    max_phi_diff: float
    worst_sysid: int | None
    worst_t_s: float | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "vehicles": self.vehicles,
            "max_vel_diff_m_s": self.max_vel_diff_m_s,
            "mean_vel_diff_m_s": self.mean_vel_diff_m_s,
            "max_phi_diff": self.max_phi_diff,
            "worst_sysid": self.worst_sysid,
            "worst_t_s": self.worst_t_s,
        }


def rerun(log: FlightLog, overrides: Mapping[str, Any] | None = None) -> RerunReport:
    """Recompute every recorded guidance step; see module docstring."""
    cfg = mission_config(log.mission, overrides)
    diffs: list[float] = []
    phi_diffs: list[float] = []
    where: list[tuple[int, float]] = []
    for m in log.messages:
        match = _GUIDANCE_TOPIC.match(m.topic)
        if match is None:
            continue
        d = m.data
        try:
            own = np.asarray(d["own_ne_m"], dtype=np.float64).reshape(2)
            nbrs = np.asarray(d["neighbours_ne_m"], dtype=np.float64).reshape(-1, 2)
            # Logs written before silent peers were kept as obstacles have none.
            obstacles = np.asarray(d.get("obstacles_ne_m", []), dtype=np.float64).reshape(-1, 2)
            target = np.asarray(d["target_ne_m"], dtype=np.float64).reshape(2)
            recorded = np.asarray(d["vel_ne_m_s"], dtype=np.float64).reshape(2)
            recorded_phi = float(d["phi"])
        except (KeyError, TypeError, ValueError) as exc:
            raise bad_message(m, exc) from exc
        step = nf_step(own, nbrs, target, cfg, obstacles)
        diffs.append(float(np.linalg.norm(np.asarray(step.vel_ne_m_s) - recorded)))
        phi_diffs.append(abs(float(step.phi) - recorded_phi))
        where.append((int(match.group(1)), log.t_s(m)))
    if not diffs:
        raise LogFormatError("no /vehicle/<sysid>/guidance messages to rerun")
    a = np.asarray(diffs)
    worst = int(np.argmax(a))
    return RerunReport(
        steps=len(diffs),
        vehicles=sorted({s for s, _ in where}),
        max_vel_diff_m_s=float(a.max()),
        mean_vel_diff_m_s=float(a.mean()),
        max_phi_diff=float(max(phi_diffs)),
        worst_sysid=where[worst][0],
        worst_t_s=where[worst][1],
    )
