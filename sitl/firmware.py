"""Real flight stacks in the harness: PX4 SITL (SIH) and ArduCopter SITL instances.

Finding a build (``locate``), laying out its per-run files (``prepare_px4``) and planning
one process per vehicle (``plan_px4``, ``plan_ardupilot``: pure, ports and instance
numbers passed in). ``sitl.supervisor`` runs the specs; ``sitl.fly`` judges the flight
from the firmware's own GCS streams.

PX4 (``px4 -i I -d -w DIR etc``):
    The instance number names the lock files (``/tmp/px4_lock-I``, ``/tmp/px4-sock-I``),
    so it must be unique on the machine, and gives the system id, I + 1 (setting
    MAV_SYS_ID later in the start-up was tried: PX4 then shows the new id in its
    HEARTBEAT but never engages OFFBOARD, some module keeps the old one). So the harness
    picks a free block of instances and the vehicles' system ids follow from it. The
    MAVLink ports come from ``px4-rc.mavlink``, which the start-up script sources
    through PATH: the harness puts its own in front, with this run's ports from the
    environment, so two runs never collide. It keeps PX4's two links that matter: the
    GCS link (normal mode, to the harness's port) and the onboard link (to the bridge).
    A build copied without its symbolic links (the ``px4-*`` module commands become
    3-byte files naming ``px4``) is repaired in the run's own ``bin/``.
    Speed: ``PX4_SIM_SPEED_FACTOR``; the firmware's rcS scales its own link-loss
    timeouts (COM_OF_LOSS_T...) by it.

ArduCopter (``run_instance.sh I SYSID LAT,LON,ALT,HDG`` in the foreground):
    SERIAL0 is TCP 5760 + 10 I (the bridge: ArduPilot waits for this client before it
    runs), SERIAL1 TCP 5762 + 10 I (the harness's judge). ``SPEEDUP`` sets the speed.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from bridge.errors import ConfigError
from bridge.frames import MissionFrame
from sitl.plan import ProcessSpec

ENV_VARS = {"px4": "NF_PX4_SITL", "ardupilot": "NF_ARDUPILOT_SITL"}
FLAGS = {"px4": "--px4-sitl", "ardupilot": "--ardupilot-sitl"}

BUILD_HELP = {
    "px4": (
        "build PX4 v1.16 SITL with SIH: git clone --recursive -b v1.16.0 "
        "https://github.com/PX4/PX4-Autopilot && cd PX4-Autopilot && "
        "make px4_sitl_default, then point at build/px4_sitl_default (docs/sitl.md)"
    ),
    "ardupilot": (
        "build ArduCopter SITL: git clone --recursive https://github.com/ArduPilot/ardupilot "
        "&& cd ardupilot && ./waf configure --board sitl && ./waf copter, and a "
        "run_instance.sh beside the binary (docs/sitl.md)"
    ),
}

# ArduPilot SITL's TCP serial ports for instance I.
ARDUPILOT_SERIAL0 = 5760
ARDUPILOT_SERIAL1 = 5762
ARDUPILOT_PORT_STRIDE = 10


def locate(sim: str, given: str | None, env: Mapping[str, str] | None = None) -> Path:
    """The build folder of ``sim`` from its flag or environment variable.

    Raises ``ConfigError`` naming the flag and the variable, and how to build one."""
    env = os.environ if env is None else env
    flag, var = FLAGS[sim], ENV_VARS[sim]
    raw = given or env.get(var)
    if not raw:
        raise ConfigError(
            f"{flag} / {var}", "not set", f"no {sim} SITL build given",
            f"pass {flag} DIR or set {var}; " + BUILD_HELP[sim],
        )  # fmt: skip
    root = Path(raw).expanduser().resolve()
    wanted = ("bin/px4", "etc") if sim == "px4" else ("run_instance.sh",)
    missing = [w for w in wanted if not (root / w).exists()]
    if missing:
        source = flag if given else var
        raise ConfigError(
            source, str(root), f"is not a {sim} SITL build (no {', '.join(missing)})",
            BUILD_HELP[sim],
        )  # fmt: skip
    return root


@dataclass(frozen=True)
class FirmwareVehicle:
    """One firmware instance: its process, where the bridge connects, where to judge."""

    index: int
    sysid: int
    instance: int
    spec: ProcessSpec
    connect: str  # the bridge's --connect URL
    judge: str | None  # a second client's URL (ArduPilot SERIAL1); None: the GCS UDP port


def homes(
    home_lla: tuple[float, float, float], n: int, spacing_m: float
) -> list[tuple[float, float, float]]:
    """Instance i's home, ``i * spacing_m`` east of instance 0's (the mock's line)."""
    frame = MissionFrame(*home_lla)
    return [frame.to_geodetic(0.0, i * spacing_m, 0.0) for i in range(n)]


# -- PX4 -----------------------------------------------------------------------------------

PX4_RC_MAVLINK = """\
#!/bin/sh
# Written by nf-sitl for one run: replaces etc/init.d-posix/px4-rc.mavlink (sourced
# through PATH by rcS). Ports come from the instance's environment.
# GCS link (normal mode) to the harness.
mavlink start -x -u $NF_GCS_LOCAL_PORT -o $NF_GCS_REMOTE_PORT -r 4000000 -f
mavlink stream -r 10 -s GLOBAL_POSITION_INT -u $NF_GCS_LOCAL_PORT
# Onboard (offboard API) link to the bridge.
mavlink start -x -u $NF_OFFBOARD_LOCAL_PORT -o $NF_OFFBOARD_REMOTE_PORT -r 4000000 -f -m onboard
"""


# The link-loss timeouts PX4's rcS multiplies by PX4_SIM_SPEED_FACTOR (their defaults).
PX4_SCALED_TIMEOUTS = {
    "COM_DL_LOSS_T": 10.0,
    "COM_RC_LOSS_T": 1.0,
    "COM_OF_LOSS_T": 1.0,
    "COM_OBC_LOSS_T": 5.0,
}


def _copied_link(entry: Path) -> bool:
    """A ``px4-<module>`` link that a copy turned into a small file saying ``px4``."""
    if entry.is_symlink() or not entry.name.startswith("px4-") or entry.stat().st_size > 16:
        return False
    return entry.read_bytes().strip() == b"px4"


def prepare_px4(build: Path, run_dir: Path) -> Path:
    """Lay out ``run_dir/px4-bin`` (PX4's commands, links repaired) and our
    ``px4-rc.mavlink`` in ``run_dir/px4-rc``; return the PATH prefix to use."""
    bin_dir = run_dir / "px4-bin"
    rc_dir = run_dir / "px4-rc"
    bin_dir.mkdir(parents=True, exist_ok=True)
    rc_dir.mkdir(parents=True, exist_ok=True)
    px4 = build / "bin" / "px4"
    for entry in (build / "bin").iterdir():
        dest = bin_dir / entry.name
        if dest.is_symlink() or dest.exists():
            continue
        if _copied_link(entry):
            dest.symlink_to(px4)  # a link copied as a file holding its target's name
        else:
            dest.symlink_to(entry.resolve())
    (rc_dir / "px4-rc.mavlink").write_text(PX4_RC_MAVLINK)
    return rc_dir


def plan_px4(
    build: Path,
    run_dir: Path,
    rc_dir: Path,
    instances: Sequence[int],
    offboard_ports: Sequence[int],
    gcs_port: int,
    home_lla: tuple[float, float, float],
    spacing_m: float,
    speed: float,
    params: Mapping[str, str] | None = None,
) -> tuple[FirmwareVehicle, ...]:
    """One PX4 SIH process per vehicle.

    Vehicle i: instance ``instances[i]``, system id that + 1, sends its onboard link to
    127.0.0.1:``offboard_ports[i]`` (the bridge listens there) from ``offboard_ports[i]
    + 1``, its GCS link to 127.0.0.1:``gcs_port`` from ``offboard_ports[i] + 2``; its
    working directory is ``run_dir/px4-<i>``. ``params`` become ``PX4_PARAM_*``."""
    out = []
    bin_dir = run_dir / "px4-bin"
    path = f"{rc_dir}:{bin_dir}:{os.environ.get('PATH', '/usr/bin:/bin')}"
    for i, (inst, port, home) in enumerate(
        zip(instances, offboard_ports, homes(home_lla, len(instances), spacing_m), strict=True)
    ):
        work = run_dir / f"px4-{i}"
        env = {
            "PATH": path,
            "PX4_SIMULATOR": "sihsim",
            "PX4_SIM_MODEL": "sihsim_quadx",
            "PX4_HOME_LAT": f"{home[0]:.8f}",
            "PX4_HOME_LON": f"{home[1]:.8f}",
            "PX4_HOME_ALT": f"{home[2]:.2f}",
            "NF_OFFBOARD_REMOTE_PORT": str(port),
            "NF_OFFBOARD_LOCAL_PORT": str(port + 1),
            "NF_GCS_LOCAL_PORT": str(port + 2),
            "NF_GCS_REMOTE_PORT": str(gcs_port),
        }
        if speed != 1.0:
            env["PX4_SIM_SPEED_FACTOR"] = f"{speed:g}"
            # rcS scales these with `bc`; set them too, so that a machine without bc
            # (rcS then fails to set them) gets the same values.
            for name, seconds in PX4_SCALED_TIMEOUTS.items():
                env[f"PX4_PARAM_{name}"] = f"{seconds * speed:g}"
        for name, value in (params or {}).items():
            env[f"PX4_PARAM_{name}"] = value
        argv = (str(bin_dir / "px4"), "-i", str(inst), "-d", "-w", str(work), str(build / "etc"))
        out.append(
            FirmwareVehicle(
                index=i,
                sysid=inst + 1,
                instance=inst,
                spec=ProcessSpec(name=f"px4-{i}", argv=argv, env=env, cwd=work),
                connect=f"udpin:127.0.0.1:{port}",
                judge=None,
            )
        )
    return tuple(out)


# PX4 v1.16 SIH, run with its threads at the ordinary time-sharing policy (any user
# without real-time rights, or root in a control group without a real-time budget),
# sometimes stops every timer-driven module at the moment it arms: the simulated baro,
# magnetometer, GPS and battery go silent for good, the estimator loses its position and
# the commander falls back to ALTCTL, then STABILIZED (docs/sitl.md, "PX4 SIH without
# real-time priority"). These are the words it then prints, each heard only after arming.
PX4_ARMED = "Armed by external command"
PX4_SENSORS_LOST = ("No valid data from Baro", "No valid data from Compass")
PX4_FAULT = "PX4 firmware fault"


def px4_sensors_lost(output: str) -> str | None:
    """The first line of PX4's console ``output`` that says its simulated sensors went
    silent after it armed (the fault above), or None."""
    armed = output.find(PX4_ARMED)
    if armed < 0:
        return None
    for line in output[armed:].splitlines():
        if any(words in line for words in PX4_SENSORS_LOST):
            return line.strip()
    return None


def px4_fault(name: str, output: str) -> str | None:
    """``PX4_FAULT``, naming process ``name`` and the line it said, if its console
    ``output`` shows the fault above; else None."""
    said = px4_sensors_lost(output)
    if said is None:
        return None
    return f"{PX4_FAULT}: {name} lost its simulated sensors after arming ({said!r})"


def px4_faults(run_dir: Path, vehicles: Sequence[FirmwareVehicle]) -> list[str]:
    """``px4_fault`` of each PX4 vehicle's console log, ``run_dir/<name>.log`` (as the
    harness's supervisor writes them), for those that show it."""
    out = []
    for v in vehicles:
        log = run_dir / f"{v.spec.name}.log"
        if v.spec.name.startswith("px4-") and log.exists():
            fault = px4_fault(v.spec.name, log.read_text(errors="replace"))
            if fault is not None:
                out.append(fault)
    return out


def realtime_threads(pid: int) -> tuple[int, int]:
    """(threads with a real-time policy, all threads) of process ``pid`` now; (0, 0) if
    it is gone. PX4 asks SCHED_FIFO for its work queues and falls back silently."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return (0, 0)
    rt = 0
    for tid in tids:
        try:
            rt += os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR)
        except OSError:
            continue
    return (rt, len(tids))


# -- ArduPilot -----------------------------------------------------------------------------


def ardupilot_ports(instance: int) -> tuple[int, int]:
    """(SERIAL0, SERIAL1) TCP ports of ArduPilot SITL instance ``instance``."""
    base = ARDUPILOT_PORT_STRIDE * instance
    return ARDUPILOT_SERIAL0 + base, ARDUPILOT_SERIAL1 + base


def plan_ardupilot(
    build: Path,
    run_dir: Path,
    instances: Sequence[int],
    home_lla: tuple[float, float, float],
    spacing_m: float,
    speed: float,
) -> tuple[FirmwareVehicle, ...]:
    """One ArduCopter SITL process per vehicle (``run_instance.sh`` in the foreground,
    so that the supervisor owns the arducopter process itself: the script execs it).
    Vehicle i: system id i+1, working directory ``run_dir/ardupilot/run-<instance>``."""
    out = []
    for i, (inst, home) in enumerate(
        zip(instances, homes(home_lla, len(instances), spacing_m), strict=True)
    ):
        serial0, serial1 = ardupilot_ports(inst)
        env = {"SITL_WORKDIR": str(run_dir / "ardupilot"), "SPEEDUP": f"{speed:g}", "BG": "0"}
        home_arg = f"{home[0]:.8f},{home[1]:.8f},{home[2]:.2f},0"
        argv = ("bash", str(build / "run_instance.sh"), str(inst), str(i + 1), home_arg)
        out.append(
            FirmwareVehicle(
                index=i,
                sysid=i + 1,
                instance=inst,
                spec=ProcessSpec(name=f"ardupilot-{i}", argv=argv, env=env),
                connect=f"tcp:127.0.0.1:{serial0}",
                judge=f"tcp:127.0.0.1:{serial1}",
            )
        )
    return tuple(out)
