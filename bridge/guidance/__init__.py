"""Pure guidance: navigation function, Fisher information, baselines, metrics.

Imports numpy (and scipy for assignment) only: no sockets, clocks, asyncio or MAVLink.
"""

from bridge.guidance.config import MissionConfig, slot_angle_rad, slot_chord_m
from bridge.guidance.nf import NFStep, nf_step

__all__ = ["MissionConfig", "NFStep", "nf_step", "slot_angle_rad", "slot_chord_m"]
