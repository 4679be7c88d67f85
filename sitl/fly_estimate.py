"""``nf-sitl fly --estimate``: a flight whose team must find the target from ranges.

The harness alone knows the truth. It hands the simulated sensor the true target (the
mock's ``--target``; for real firmware :class:`RangeSimulator`, fed the firmware's
reported positions) and the bridges only a prior: a mean drawn from N(truth, sigma^2 I)
with the flight's seed, and sigma. It journals the truth on ``/target/state`` and judges
the formation about the truth at every instant (``FlightTracker.target_at``).
"""

from __future__ import annotations

import math
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.errors import ConfigError
from bridge.estimation.ranging import slant_range_m
from bridge.estimation.target import TargetMotion
from bridge.frames import MissionFrame
from bridge.guidance.config import MissionConfig
from bridge.guidance.fisher import range_variance_m2
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.ranges import encode_range
from sitl.ports import free_udp_ports
from sitl.tracking import parse_velocity

Array = NDArray[np.float64]

_PRIOR_STREAM = 0x9C  # the prior's draw: default_rng([seed, _PRIOR_STREAM])
_NOISE_STREAM = 0x5E


@dataclass(frozen=True)
class FlyEstimate:
    """What ``--estimate`` configures for a flight."""

    prior_sigma_m: float = 30.0
    velocity_ne_m_s: tuple[float, float] = (0.0, 0.0)
    turn_rate_deg_s: float = 0.0
    range_rate_hz: float = 10.0

    def __post_init__(self) -> None:
        names = (("prior_sigma_m", "--target-prior-sigma"), ("range_rate_hz", "range_rate_hz"))
        for name, flag in names:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(flag, v, "must be > 0")
        if not all(math.isfinite(v) for v in (*self.velocity_ne_m_s, self.turn_rate_deg_s)):
            raise ConfigError("--target-velocity", self.velocity_ne_m_s, "must be finite")

    @property
    def motion(self) -> TargetMotion:
        return TargetMotion(self.velocity_ne_m_s, math.radians(self.turn_rate_deg_s))

    @property
    def target_model(self) -> str:
        """The bridges' filter: fixed, constant velocity, or turning."""
        if not self.motion.moving:
            return "static"
        return "cv" if self.turn_rate_deg_s == 0.0 else "ct"


def prior_mean(frame: MissionFrame, truth_ne_m: Array, sigma_m: float, seed: int) -> Array:
    """The prior's mean the bridges get: the truth displaced by N(0, sigma^2 I)."""
    g = np.random.default_rng([int(seed), _PRIOR_STREAM])
    return np.asarray(truth_ne_m + sigma_m * g.standard_normal(2))


def mock_args(
    est: FlyEstimate, truth_lat_lon: tuple[float, float], cfg: MissionConfig, seed: int
) -> tuple[str, ...]:
    """The mock's flags: it simulates the target and the range sensors."""
    vn, ve = est.velocity_ne_m_s
    return (
        "--target", f"{truth_lat_lon[0]:.7f},{truth_lat_lon[1]:.7f}",
        "--target-velocity", f"{vn:g},{ve:g}",
        "--target-turn-rate", f"{est.turn_rate_deg_s:g}",
        "--range-rate", f"{est.range_rate_hz:g}",
        "--range-model", f"{cfg.radius_m:g},{cfg.b1:g},{cfg.sigma0_m2:g}",
        "--range-seed", str(seed),
    )  # fmt: skip


def bridge_table(est: FlyEstimate) -> dict[str, Any]:
    """The [bridge] keys every bridge gets."""
    return {
        "estimate": True,
        "target_prior_sigma_m": est.prior_sigma_m,
        "target_model": est.target_model,
    }


class RangeSimulator:
    """Ranges for real firmware: on each reported position of vehicle ``sysid`` (the first
    in each 1 / ``range_rate_hz`` of its boot clock), the slant range to the true target
    with eq. 4's noise, as DISTANCE_SENSOR to that vehicle's bridge (``--range-source``).

    The noise of slot k of vehicle ``sysid`` is the draw of
    ``default_rng([seed, _NOISE_STREAM, sysid, boot, k])`` (``boot`` counts the vehicle's
    reboots), as the mock's sensor draws its k-th measurement from a stream of its own:
    the flight's noise does not depend on the order in which the harness hears the
    vehicles, nor on which slots were lost. With one shared stream, drawn in arrival
    order, every flight of one seed had different noise, and one real ArduCopter flight
    in 26 drew a tail (two vehicles' residuals 2.4 and 2.95 standard errors off over its
    last 20 s) and ended with NEES 14.8 against the end-to-end test's 13.8.

    The truth moves on the first vehicle's boot clock (the flight's time line)."""

    def __init__(
        self,
        est: FlyEstimate,
        frame: MissionFrame,
        cfg: MissionConfig,
        destinations: dict[int, tuple[str, int]],
        seed: int,
        target_at: Callable[[float], Array],
    ) -> None:
        self.est, self.frame, self.cfg = est, frame, cfg
        self.dest = destinations
        self.target_at = target_at
        self._seed = int(seed)
        self._slot: dict[int, int] = {}
        self._boots: dict[int, int] = {}
        self._codec = MavlinkCodec(1, 158)  # the sensor: MAV_COMP_ID_PERIPHERAL
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        #: per vehicle: positions heard, ranges sent (the summary's ``range_simulator``)
        self.heard: dict[int, int] = {}
        self.sent_to: dict[int, int] = {}

    def on_message(self, msg: Any, time_s: float | None = None) -> None:
        if msg.get_type() != "GLOBAL_POSITION_INT" or not (msg.lat or msg.lon):
            return
        sysid = msg.get_srcSystem()
        if sysid not in self.dest:
            return
        self.heard[sysid] = self.heard.get(sysid, 0) + 1
        t = msg.time_boot_ms / 1000.0
        # One range per 1/rate slot of the vehicle's clock: positions at the range rate
        # with jitter still give one each (a minimum spacing would drop those a little
        # early, and the next then comes a whole period late). A repeat, or one up to
        # 1 s back (reordered), is no new slot; a step further back is a reboot.
        rate = self.est.range_rate_hz
        slot = math.floor(t * rate + 1e-6)
        last = self._slot.get(sysid)
        if last is not None and last - rate < slot <= last:
            return
        if last is not None and slot <= last:
            self._boots[sysid] = self._boots.get(sysid, 0) + 1
        self._slot[sysid] = slot
        ned = self.frame.to_ned_m(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt / 1000.0)
        s = float(slant_range_m(np.asarray(ned)[None, :], self.target_at(t))[0])
        z = s + math.sqrt(float(range_variance_m2(np.asarray(s), self.cfg))) * self.noise(
            sysid, slot
        )
        data = self._codec.encode(encode_range(self._codec.mav, msg.time_boot_ms, z))
        try:
            self._sock.sendto(data, self.dest[sysid])
            self.sent_to[sysid] = self.sent_to.get(sysid, 0) + 1
        except OSError:
            pass

    def noise(self, sysid: int, slot: int) -> float:
        """The standard normal of vehicle ``sysid``'s range in ``slot`` (this boot)."""
        key = [self._seed, _NOISE_STREAM, int(sysid), self._boots.get(sysid, 0), int(slot)]
        return float(np.random.default_rng(key).standard_normal())

    def summary(self) -> dict[str, dict[str, int]]:
        """Per system id: the positions it heard of the vehicle, the ranges it sent."""
        heard, sent = self.heard, self.sent_to
        return {
            str(i): {"positions": heard.get(i, 0), "ranges": sent.get(i, 0)}
            for i in sorted(self.dest)
        }

    def close(self) -> None:
        self._sock.close()


class Tee:
    """Feed one message stream to several ``on_message`` consumers."""

    def __init__(self, *consumers: Any) -> None:
        self.consumers = consumers

    def on_message(self, msg: Any, time_s: float | None = None) -> None:
        for c in self.consumers:
            c.on_message(msg, time_s)


def estimate_from_args(args: Any) -> FlyEstimate | None:
    """The flight's ``--estimate`` options, or None; moving-target flags need it."""
    text = getattr(args, "target_velocity", "0,0") or "0,0"
    velocity = parse_velocity(text)
    turn = float(getattr(args, "target_turn_rate", 0.0) or 0.0)
    if not getattr(args, "estimate", False):
        if velocity != (0.0, 0.0) or turn != 0.0:
            raise ConfigError(
                "--target-velocity", text, "a moving target needs --estimate",
                "add --estimate",
            )  # fmt: skip
        return None
    return FlyEstimate(float(args.target_prior_sigma), velocity, turn)


def with_estimate(
    scenario: Any, est: FlyEstimate, cfg: MissionConfig, real_firmware: bool
) -> tuple[Any, list[int]]:
    """The scenario the processes get: the bridges see the prior (its mean as the target
    and as the frame origin), the mock simulates the truth; for real firmware, one
    ``--range-source`` port per bridge for :class:`RangeSimulator`."""
    from dataclasses import replace

    if real_firmware and est.motion.moving:
        raise ConfigError(
            "--target-velocity", est.velocity_ne_m_s,
            "a moving target is simulated by the mock only", "drop it or use --sim mock",
        )  # fmt: skip
    lat, lon = (float(v) for v in scenario.mission["target"])
    alt = float(scenario.sim.home[2])
    truth_frame = MissionFrame(lat, lon, alt)
    mean_ne = prior_mean(truth_frame, np.zeros(2), est.prior_sigma_m, scenario.sim.seed)
    plat, plon, _ = truth_frame.to_geodetic(float(mean_ne[0]), float(mean_ne[1]), 0.0)
    mission = dict(scenario.mission, target=[plat, plon], origin=[plat, plon, alt])
    bridge = dict(scenario.bridge, **bridge_table(est))
    sim = scenario.sim
    if not real_firmware:
        sim = replace(sim, extra_args=(*mock_args(est, (lat, lon), cfg, sim.seed), *sim.extra_args))
    ports = free_udp_ports(scenario.n) if real_firmware else []
    return replace(scenario, mission=mission, bridge=bridge, sim=sim), ports
