"""Plan a flight: a pure function from a scenario and its ports to process specs.

Nothing here starts a process or opens a socket; ``sitl.supervisor`` runs the plan,
``nf-sitl fly --dry-run`` prints it so a user can run the same commands by hand (or on
several machines, changing the addresses).
"""

from __future__ import annotations

import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import tomli_w

from sitl.batch import Drift, model_drift
from sitl.scenario import Scenario, SimSpec

if TYPE_CHECKING:
    from sitl.firmware import FirmwareVehicle

# Peer exchange ports sit this far above the vehicles' offboard ports.
PEER_PORT_OFFSET = 1000


@dataclass(frozen=True)
class Ports:
    """Every port one flight uses. ``base`` is instance 0's offboard port (the mock sends
    to base+i from base+40+i, base+250+i above 40 vehicles), ``gcs`` the harness's
    listening port, ``peer_base`` the first bridge's peer port."""

    base: int
    gcs: int
    peer_base: int


@dataclass(frozen=True)
class Signing:
    """One flight's MAVLink 2 signing key: the file the bridges read (mode 600) and the
    same key as hex for the mock, which takes it as text."""

    key_file: Path
    key_hex: str = field(repr=False)


@dataclass(frozen=True)
class ProcessSpec:
    """One OS process of the flight."""

    name: str
    argv: tuple[str, ...]
    env: dict[str, str] = field(default_factory=dict)
    cwd: Path | None = None  # created before the start when given

    def shell(self) -> str:
        """The command line a user can paste into a terminal."""
        env = " ".join(f"{k}={shlex.quote(v)}" for k, v in sorted(self.env.items()))
        cmd = shlex.join(self.argv)
        line = f"{env} {cmd}" if env else cmd
        if self.cwd is None:
            return line
        cwd = shlex.quote(str(self.cwd))
        return f"mkdir -p {cwd} && cd {cwd} && {line}"


@dataclass(frozen=True)
class FlightPlan:
    """The processes of one flight: the autopilots (one mock for the whole team, or one
    firmware instance per vehicle), then one bridge per vehicle."""

    autopilots: tuple[ProcessSpec, ...]
    bridges: tuple[ProcessSpec, ...]
    scenario_toml: str
    scenario_path: Path
    vehicle_logs: tuple[Path, ...]

    @property
    def mock(self) -> ProcessSpec:
        """The mock autopilot of a mock flight."""
        if len(self.autopilots) != 1 or self.autopilots[0].name != "mock":
            raise ValueError("not a mock flight")
        return self.autopilots[0]

    @property
    def processes(self) -> tuple[ProcessSpec, ...]:
        return (*self.autopilots, *self.bridges)


# Watchdogs whose simulated value the harness scales with the speed factor F (unless
# strict): on a shared machine a process that stalls for 0.2 s of wall time stalls for
# 2 s of simulated time at F = 10, which trips a 1 s watchdog although nothing is wrong
# with the guidance under test. Scaling keeps each watchdog's *wall-clock* tolerance what
# it is at real time. (mock parameter or bridge flag, its real-time value in seconds)
MOCK_WATCHDOGS = {"px4": ("COM_OF_LOSS_T", 1.0), "ardupilot": ("GUID_TIMEOUT", 3.0)}
BRIDGE_WATCHDOGS = (
    ("--heartbeat-wait", 30.0),
    ("--link-timeout", 3.0),
    ("--peer-timeout", 2.0),
    ("--position-timeout", 1.0),
)


def watchdog_args(personality: str, speed: float) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(mock args, bridge args) that scale the watchdogs by ``speed``; empty at <= 1."""
    if speed <= 1.0:
        return (), ()
    name, value = MOCK_WATCHDOGS[personality]
    mock = ("--param", f"{name}={value * speed:g}")
    bridge: tuple[str, ...] = ()
    for flag, seconds in BRIDGE_WATCHDOGS:
        bridge += (flag, f"{seconds * speed:g}")
    return mock, bridge


def _script(name: str) -> str:
    """The console script next to the running interpreter (the venv's), else by name."""
    candidate = Path(sys.executable).with_name(name)
    return str(candidate) if candidate.exists() else name


def autopilot_connects(
    scenario: Scenario, ports: Ports, firmware: Sequence[FirmwareVehicle] = ()
) -> list[str]:
    """Each bridge's autopilot URL: the firmware's, or the mock's offboard ports."""
    if firmware:
        return [fw.connect for fw in firmware]
    return [f"udpin:127.0.0.1:{ports.base + i}" for i in range(scenario.n)]


def peer_listens(n: int, ports: Ports) -> list[str]:
    """Each bridge's peer socket, ``HOST:PORT``."""
    return [f"127.0.0.1:{ports.peer_base + i}" for i in range(n)]


def broadcast_peer_port(n: int, ports: Ports) -> int:
    """The one port every bridge binds (SO_REUSEPORT) when peers broadcast."""
    return ports.peer_base + n


def peers_broadcast_by_default(scenario: Scenario, impaired_peers: bool) -> bool:
    """Whether the harness makes the peer network broadcast: unless the scenario chose
    its peer transport itself, or the peers are impaired (a proxy sits in front of each
    bridge's unicast socket)."""
    chosen = {"unicast", "broadcast_port", "broadcast_addr"} & set(scenario.peers)
    return not chosen and not impaired_peers


def sim_drift(sim: SimSpec) -> Drift | None:
    """The drift compensation the bridges fly with on ``sim`` unless the scenario's
    [bridge] table sets ``drift_compensation``: the vehicle model's (``sitl.batch.MODEL_DRIFT``)
    on real PX4 SIH and on the mock flying PX4 SIH's model, none elsewhere."""
    if sim.simulator == "px4":
        return model_drift("px4-sih")
    if sim.simulator == "mock":
        return model_drift(sim.dynamics)
    return None


def bridge_scenario(
    scenario: Scenario,
    ports: Ports,
    run_dir: Path,
    connects: Sequence[str] | None = None,
    range_ports: Sequence[int] = (),
    signing: Signing | None = None,
    peer_broadcast: bool = False,
) -> dict[str, Any]:
    """The resolved scenario the bridges read: the mission tables plus [[vehicles]]
    (and [security] with the key file when ``signing``).

    ``connects``: each bridge's autopilot URL (default: the mock's ports).
    ``peer_broadcast``: peers send one broadcast datagram per report to
    ``127.255.255.255:broadcast_peer_port(...)`` instead of one unicast datagram to each
    of the N - 1 others' listen ports (docs/sitl.md, "Peer network")."""
    if connects is None:
        connects = autopilot_connects(scenario, ports)
    listens = peer_listens(scenario.n, ports)
    vehicles: list[dict[str, Any]] = [
        {"connect": connects[i], "log": str(run_dir / f"vehicle-{i}.mcap")}
        for i in range(scenario.n)
    ]
    if not peer_broadcast:
        for v, listen in zip(vehicles, listens, strict=True):
            v["peer_listen"] = listen
    for v, port in zip(vehicles, range_ports, strict=False):
        v["range_source"] = f"udpin:127.0.0.1:{port}"
    doc: dict[str, Any] = {"name": scenario.name, "mission": dict(scenario.mission)}
    for key in ("guidance", "peers", "bridge"):
        table = getattr(scenario, key)
        if table:
            doc[key] = dict(table)
    drift = sim_drift(scenario.sim)
    if drift is not None and "drift_compensation" not in doc.get("bridge", {}):
        doc["bridge"] = {
            **doc.get("bridge", {}),
            "drift_compensation": True,
            "drift_source": drift.source,
        }
    if peer_broadcast:
        doc["peers"] = {
            **doc.get("peers", {}),
            "unicast": False,
            "broadcast_port": broadcast_peer_port(scenario.n, ports),
            "broadcast_addr": "127.255.255.255",
        }
    if signing is not None:
        doc["security"] = {"signing_key_file": str(signing.key_file)}
    doc["vehicles"] = vehicles
    return doc


def plan_flight(
    scenario: Scenario,
    ports: Ports,
    run_dir: Path,
    start_unix_ns: int,
    strict_timeouts: bool = False,
    firmware: Sequence[FirmwareVehicle] = (),
    range_ports: Sequence[int] = (),
    signing: Signing | None = None,
    connects: Sequence[str] | None = None,
    bridge_args: Sequence[Sequence[str]] = (),
    peer_broadcast: bool = False,
) -> FlightPlan:
    """Process specs for the autopilots and one nf-bridge per vehicle.

    The autopilots are one mock for the team, or ``firmware`` (one real SITL instance
    per vehicle, planned by ``sitl.firmware``), whose URLs the bridges connect to.
    Above real time the watchdogs are scaled (``watchdog_args``) unless
    ``strict_timeouts`` (a real PX4 scales its own, from PX4_SIM_SPEED_FACTOR); the
    scenario's own ``extra_args`` (mock only) come last and win. ``signing``: every
    bridge signs with that key, and so does the mock (real ArduPilot gets it from its
    bridge, SETUP_SIGNING; PX4 v1.16 has no signing). ``connects`` replaces the bridges'
    autopilot URLs and ``bridge_args[i]`` is appended to bridge i's command
    (``sitl.fly_impair`` puts proxies in between that way). ``peer_broadcast``: see
    ``bridge_scenario``.
    """
    sim = scenario.sim
    mock_wd, bridge_wd = ((), ()) if strict_timeouts else watchdog_args(sim.personality, sim.speed)
    lat, lon, alt = sim.home
    mock_argv = (
        _script("mock-autopilot"),
        "--vehicles", str(sim.vehicles),
        "--personality", sim.personality,
        "--base-port", str(ports.base),
        "--gcs-port", str(ports.gcs),
        "--speed", f"{sim.speed:g}",
        "--home", f"{lat:.7f},{lon:.7f},{alt:.2f}",
        "--spacing-m", f"{sim.spacing_m:g}",
        "--dynamics", sim.dynamics,
        *(("--tau-s", f"{sim.tau_s:g}") if sim.tau_s is not None else ()),
        "--seed", str(sim.seed),
        "--bind-host", "127.0.0.1",
        *(("--signing-key", signing.key_hex) if signing is not None else ()),
        *mock_wd,
        *sim.extra_args,
    )  # fmt: skip
    if firmware:
        autopilots = tuple(fw.spec for fw in firmware)
    else:
        autopilots = (ProcessSpec(name="mock", argv=mock_argv),)
    if connects is None:
        connects = autopilot_connects(scenario, ports, firmware)
    scenario_path = run_dir / "scenario.toml"
    doc = bridge_scenario(scenario, ports, run_dir, connects, range_ports, signing, peer_broadcast)
    bridges = tuple(
        ProcessSpec(
            name=f"bridge{i}",
            argv=(
                _script("nf-bridge"),
                *("--scenario", str(scenario_path), "--vehicle", str(i)),
                *("--time-scale", f"{sim.speed:g}", "--log-start-ns", str(start_unix_ns)),
                *bridge_wd,
                *(bridge_args[i] if i < len(bridge_args) else ()),
            ),
        )
        for i in range(scenario.n)
    )
    return FlightPlan(
        autopilots=autopilots,
        bridges=bridges,
        scenario_toml=tomli_w.dumps(doc),
        scenario_path=scenario_path,
        vehicle_logs=tuple(Path(v["log"]) for v in doc["vehicles"]),
    )
