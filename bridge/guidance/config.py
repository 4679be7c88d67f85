"""Mission configuration: one frozen dataclass, validated when it is built.

Symbols follow ``shared/design/guidance.md``: b2 is ``radius_m``, delta_1 is
``collision_radius_m``, v_max is ``max_speed_m_s``, R_s is ``sensing_radius_m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from bridge.errors import ConfigError

# Adjacent slots must be at least this many collision radii apart to call a team
# size feasible: at exactly delta_1 the vehicles would touch at the goal, and the
# obstacle term would then fight the spacing term forever.
MIN_CHORD_OVER_COLLISION = 2.0

#: Control laws: "shaped" (bridge/guidance/shaping.py) and "unit", the first law.
LAWS = ("shaped", "unit")

#: How the shaped law takes the spacing term's push (``MissionConfig.spacing_push``):
#: "tangential", along the circle only; "chord", whole, along the chords (the law before);
#: "auto", tangential unless the team is crowded (``MissionConfig.tangential_spacing``).
SPACING_PUSHES = ("auto", "tangential", "chord")


def slot_angle_rad(n: int) -> float:
    """theta_N, the bearing gap between adjacent D-optimal slots (guidance.md Sec. 3).

    2 pi / N for N >= 3; pi / 2 for N = 2 (opposite vehicles carry no information
    about the range-orthogonal axis, so the D-optimal pair is 90 deg apart).
    N = 1 has no neighbour and no gap: returns 2 pi by convention.
    """
    if n < 1:
        raise ConfigError("n", n, "a team has at least one vehicle")
    if n == 2:
        return math.pi / 2.0
    return 2.0 * math.pi / n


def slot_chord_m(n: int, radius_m: float) -> float:
    """d_N = 2 b2 sin(theta_N / 2): straight-line distance between adjacent slots."""
    if n == 1:
        return math.inf
    return 2.0 * radius_m * math.sin(slot_angle_rad(n) / 2.0)


@dataclass(frozen=True)
class MissionConfig:
    """Everything the guidance law needs; immutable once built.

    Sensor model (guidance.md Sec. 2): sigma = b1 (b2 - r)^2 + sigma0.
    Navigation function (Sec. 3): phi = gamma / (gamma^k + G)^(1/k).
    Control law (``law``): ``"shaped"`` (default, ``bridge/guidance/shaping.py``) scales
    the NF's descent direction into metres and flies it with an acceleration-limited,
    closing-speed-limited command; ``"unit"`` is the first law,
    u = -grad phi / |grad phi| * min(v_max, L / tau), kept for comparison.
    ``spacing_linear`` None (default) weighs the spacing hinge like the radial term near
    the goal, eps = (d_N / b2)^2; a number fixes eps (the unit law used 0.1).
    ``accel_m_s2`` bounds the command's acceleration; ``response_s`` is the vehicle's
    velocity lag plus the age of the positions it is flown on, the margin the
    closing-speed limit keeps for it (docs/guidance.md, "Shaped command").
    ``spacing_push`` (shaped law, N >= 3): whether the spacing term pushes a vehicle along
    the circle only or along the chords (``SPACING_PUSHES``, ``tangential_spacing``).
    """

    radius_m: float = 50.0
    collision_radius_m: float = 5.0
    max_speed_m_s: float = 5.0
    sensing_radius_m: float = 15.0
    k: float = 2.0
    kappa: float = 1.0
    spacing_power: float = 3.0
    spacing_linear: float | None = None
    tau_s: float = 0.7
    b1: float = 0.1
    sigma0_m2: float = 1.0
    law: str = "shaped"
    accel_m_s2: float = 1.5
    response_s: float = 2.0
    spacing_push: str = "auto"

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ConfigError(
                "law", self.law, "unknown control law", f"use one of {', '.join(LAWS)}"
            )
        if self.spacing_push not in SPACING_PUSHES:
            raise ConfigError(
                "spacing_push",
                self.spacing_push,
                "unknown",
                f"use one of {', '.join(SPACING_PUSHES)}",
            )
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("law", "spacing_push") or (f.name == "spacing_linear" and value is None):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f.name, value, "must be a number")
            if not math.isfinite(value):
                raise ConfigError(f.name, value, "must be finite")
        positive = (
            "radius_m",
            "collision_radius_m",
            "max_speed_m_s",
            "tau_s",
            "accel_m_s2",
            "b1",
            "sigma0_m2",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(name, getattr(self, name), "must be > 0")
        if self.kappa < 0:
            raise ConfigError("kappa", self.kappa, "must be >= 0 (0 disables the spacing term)")
        if self.spacing_power not in (2.0, 3.0):
            raise ConfigError(
                "spacing_power",
                self.spacing_power,
                "must be 2 or 3 (the one-sided hinge ((d_N^2 - d^2) / d_N^2)^p)",
            )
        if self.spacing_linear is not None and self.spacing_linear < 0:
            raise ConfigError(
                "spacing_linear", self.spacing_linear, "must be >= 0, or None for (d_N / b2)^2"
            )
        if self.response_s < 0:
            raise ConfigError("response_s", self.response_s, "must be >= 0 seconds")
        if self.k <= 1:
            raise ConfigError("k", self.k, "must be > 1", "the usual choice is 2")
        if self.sensing_radius_m <= self.collision_radius_m:
            raise ConfigError(
                "sensing_radius_m",
                self.sensing_radius_m,
                f"must exceed collision_radius_m={self.collision_radius_m}",
                "the obstacle term ramps from 0 at the collision radius to 1 at this radius",
            )
        if self.b1 > 0.5:
            # d alpha / d(r - b2)^2 at the sweet spot is b1 (2 b1 - 1) / sigma0^2: for
            # b1 > 1/2 the information peaks off the circle, not on it.
            raise ConfigError(
                "b1",
                self.b1,
                "must be <= 0.5, otherwise the Fisher information is not maximal at r = b2",
                "use b1 in (0, 0.5]",
            )
        if self.radius_m <= self.collision_radius_m:
            raise ConfigError(
                "radius_m",
                self.radius_m,
                f"must exceed collision_radius_m={self.collision_radius_m}",
            )

    def spacing_eps(self, n: int) -> float:
        """eps of the hinge's square term for a team of n: ``spacing_linear``, or by
        default (d_N / b2)^2, which makes gamma ~ (4 / b2^2) (e_r^2 + kappa sum h^2) near
        the goal (radial and spacing errors in metres weigh the same)."""
        if self.spacing_linear is not None:
            return self.spacing_linear
        if n < 2:
            return 0.0
        return (slot_chord_m(n, self.radius_m) / self.radius_m) ** 2

    def tangential_spacing(self, n: int) -> bool:
        """Whether the shaped law takes only the tangential part of the spacing term's
        push for a team of n (docs/guidance.md, "The spacing push along the circle").

        The hinge measures chords, so a neighbour closer than d_N pushes along the chord;
        its radial share moves a vehicle off the circle, where the goal term pulls it
        back. "auto" drops that share unless the slots are crowded, d_N < R_s + delta_1
        (N >= 16 at b2 = 50 m): there, measured, the outward push on a vehicle squeezed
        between two neighbours is what makes room for it. N = 2's two-sided hinge is
        taken whole (its pull along the chord is what opens the pair to 90 deg)."""
        if n < 3 or self.spacing_push == "chord":
            return False
        if self.spacing_push == "tangential":
            return True
        return slot_chord_m(n, self.radius_m) >= self.sensing_radius_m + self.collision_radius_m

    def max_team_size(self) -> int:
        """Largest N whose adjacent-slot chord is comfortably larger than delta_1."""
        n = 1
        while slot_chord_m(n + 1, self.radius_m) >= (
            MIN_CHORD_OVER_COLLISION * self.collision_radius_m
        ):
            n += 1
        return n

    def check_team(self, n: int) -> None:
        """Raise ``ConfigError`` unless n vehicles fit evenly on the sweet spot."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError("n", n, "team size must be a whole number >= 1")
        chord = slot_chord_m(n, self.radius_m)
        needed = MIN_CHORD_OVER_COLLISION * self.collision_radius_m
        if chord < needed:
            raise ConfigError(
                "n",
                n,
                f"adjacent slots would be {chord:.2f} m apart on a {self.radius_m:g} m circle, "
                f"less than {MIN_CHORD_OVER_COLLISION:g} x collision radius ({needed:g} m)",
                f"the largest team that fits this radius is {self.max_team_size()}, "
                "or increase radius_m",
            )


def unit_law(cfg: MissionConfig) -> MissionConfig:
    """The first control law with its own settings (unit direction, L / tau with
    tau = 1 s, eps = 0.1): the "before" of every before/after comparison."""
    from dataclasses import replace

    return replace(cfg, law="unit", tau_s=1.0, spacing_linear=0.1)
