"""sitl.firmware and sitl.ports: planning real SITL instances (no firmware needed)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge.errors import ConfigError
from bridge.frames import MissionFrame
from sitl.firmware import (
    PX4_RC_MAVLINK,
    ardupilot_ports,
    homes,
    locate,
    plan_ardupilot,
    plan_px4,
    prepare_px4,
)
from sitl.ports import ardupilot_instance_free, find_instances, px4_instance_free

HOME = (47.397742, 8.545594, 488.0)
# Holds a POSIX record lock on argv[1] as PX4 does on /tmp/px4_lock-I, until killed.
LOCK_HOLDER = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o666)
fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
print("locked", flush=True)
time.sleep(60)
"""


class Offer:
    """A stand-in for random.Random that offers the given instance numbers in turn."""

    def __init__(self, values: list[int]) -> None:
        self.values = list(values)

    def randrange(self, *_: int) -> int:
        return self.values.pop(0)


def fake_px4(root: Path) -> Path:
    """A build as it arrives in a copy that lost its links: px4-* are files naming px4."""
    (root / "bin").mkdir(parents=True)
    (root / "etc").mkdir()
    px4 = root / "bin" / "px4"
    px4.write_text("#!/bin/sh\n")
    px4.chmod(0o555)
    for name in ("px4-param", "px4-mavlink"):
        (root / "bin" / name).write_text("px4")
    (root / "bin" / "px4-alias.sh").write_text("# aliases\n")
    return root


def test_locate_names_the_flag_the_variable_and_the_missing_parts(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        locate("px4", None, env={})
    assert "--px4-sitl" in str(e.value) and "NF_PX4_SITL" in str(e.value)
    with pytest.raises(ConfigError) as e:
        locate("ardupilot", None, env={"NF_ARDUPILOT_SITL": str(tmp_path)})
    assert "NF_ARDUPILOT_SITL" in str(e.value) and "run_instance.sh" in str(e.value)
    build = fake_px4(tmp_path / "b")
    assert locate("px4", None, env={"NF_PX4_SITL": str(build)}) == build.resolve()
    assert locate("px4", str(build), env={"NF_PX4_SITL": "/nowhere"}) == build.resolve()


def test_prepare_px4_repairs_the_links_and_writes_our_port_script(tmp_path: Path) -> None:
    build = fake_px4(tmp_path / "b")
    rc = prepare_px4(build, tmp_path / "run")
    bin_dir = tmp_path / "run" / "px4-bin"
    assert (bin_dir / "px4-param").is_symlink()
    assert os.path.realpath(bin_dir / "px4-param") == str((build / "bin" / "px4").resolve())
    assert (bin_dir / "px4-alias.sh").read_text() == "# aliases\n"
    assert (rc / "px4-rc.mavlink").read_text() == PX4_RC_MAVLINK
    prepare_px4(build, tmp_path / "run")  # idempotent


def test_plan_px4_one_process_per_vehicle_with_its_own_ports(tmp_path: Path) -> None:
    build = fake_px4(tmp_path / "b")
    rc = prepare_px4(build, tmp_path)
    fw = plan_px4(build, tmp_path, rc, [40, 41, 42], [30000, 30003, 30006], 31000, HOME, 10.0, 4.0)
    assert [v.sysid for v in fw] == [41, 42, 43]  # PX4: instance + 1
    assert [v.connect for v in fw] == [f"udpin:127.0.0.1:{p}" for p in (30000, 30003, 30006)]
    e = fw[1].spec.env
    assert (e["NF_OFFBOARD_REMOTE_PORT"], e["NF_OFFBOARD_LOCAL_PORT"]) == ("30003", "30004")
    assert (e["NF_GCS_LOCAL_PORT"], e["NF_GCS_REMOTE_PORT"]) == ("30005", "31000")
    assert e["PATH"].split(":")[:2] == [str(rc), str(tmp_path / "px4-bin")]
    assert e["PX4_SIM_SPEED_FACTOR"] == "4" and e["PX4_PARAM_COM_OF_LOSS_T"] == "4"
    assert fw[1].spec.argv[1:3] == ("-i", "41") and fw[1].spec.cwd == tmp_path / "px4-1"
    frame = MissionFrame(*HOME)
    ne = frame.to_ne_m(float(e["PX4_HOME_LAT"]), float(e["PX4_HOME_LON"]))
    assert ne == pytest.approx(np.array([0.0, 10.0]), abs=0.01)  # the mock's line of homes
    real_time = plan_px4(build, tmp_path, rc, [0], [30000], 31000, HOME, 10.0, 1.0)
    assert "PX4_SIM_SPEED_FACTOR" not in real_time[0].spec.env


def test_plan_ardupilot_serial0_for_the_bridge_serial1_for_the_judge(tmp_path: Path) -> None:
    fw = plan_ardupilot(tmp_path, tmp_path / "run", [7, 8], HOME, 12.0, 8.0)
    assert [v.sysid for v in fw] == [1, 2]
    assert fw[1].connect == "tcp:127.0.0.1:5840" and fw[1].judge == "tcp:127.0.0.1:5842"
    assert fw[1].spec.argv[-3:-1] == ("8", "2") and fw[1].spec.env["SPEEDUP"] == "8"
    lat, lon, alt, hdg = (float(x) for x in fw[1].spec.argv[-1].split(","))
    assert MissionFrame(*HOME).to_ne_m(lat, lon) == pytest.approx(np.array([0.0, 12.0]), abs=0.01)
    assert alt == pytest.approx(HOME[2], abs=0.01) and hdg == 0.0
    assert ardupilot_ports(0) == (5760, 5762)
    assert len(homes(HOME, 3, 10.0)) == 3


def test_instances_in_use_are_not_chosen(tmp_path: Path) -> None:
    # Another process holding the lock file as PX4 does (a POSIX record lock, which the
    # process that holds it cannot see), and an ArduPilot listening on its SERIAL0.
    inst = find_instances("px4", 1)[0]
    holder = subprocess.Popen(
        [sys.executable, "-c", LOCK_HOLDER, f"/tmp/px4_lock-{inst}"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        assert not px4_instance_free(inst)
        # The search skips it: offered the held instance first, it takes the next one.
        assert find_instances("px4", 1, Offer([inst, inst + 1])) == [inst + 1]
    finally:
        holder.kill()
        holder.wait(5)
    assert px4_instance_free(inst)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        if (port - 5760) % 10 == 0:
            assert not ardupilot_instance_free((port - 5760) // 10)
    block = find_instances("ardupilot", 4)
    assert block == list(range(block[0], block[0] + 4))
    assert all(ardupilot_instance_free(i) for i in block)
