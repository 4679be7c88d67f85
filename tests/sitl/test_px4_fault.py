"""sitl.firmware: telling PX4's own fault at arming from a flight that failed otherwise.

The two logs in data/ are real PX4 v1.16 SIH console output, of the two instances of
one team started with their threads at SCHED_OTHER in a 0.6-core CPU group
(benchmarks/bench_px4_starved_arming.py's conditions): instance 0 lost its simulated
sensors as it armed, instance 1 armed and flew until the test ended it.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.firmware import (
    PX4_FAULT,
    FirmwareVehicle,
    px4_fault,
    px4_faults,
    px4_sensors_lost,
    realtime_threads,
)
from sitl.plan import ProcessSpec

DATA = Path(__file__).parent / "data"
LOST = (DATA / "px4_sensors_lost_at_arming.log").read_text()
FLEW = (DATA / "px4_armed_and_flew.log").read_text()


def test_the_fault_is_found_in_the_log_of_the_instance_that_had_it() -> None:
    line = px4_sensors_lost(LOST)
    assert line == "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0"
    said = px4_fault("px4-0", LOST)
    assert said is not None and said.startswith(f"{PX4_FAULT}: px4-0 ")
    assert "No valid data from Baro 0" in said


def test_an_instance_that_armed_and_flew_shows_none() -> None:
    # It also said "Arming denied" before it was ready, and lost its bridge at the end.
    assert "Arming denied" in FLEW and "Connection to mission computer lost" in FLEW
    assert px4_sensors_lost(FLEW) is None and px4_fault("px4-1", FLEW) is None


def test_only_what_is_said_after_arming_counts() -> None:
    """Sensors that are not up yet at boot are PX4's pre-flight checks doing their work."""
    before = "\n".join(ln for ln in LOST.splitlines() if "No valid data" in ln)
    assert before and px4_sensors_lost(before + "\n" + FLEW) is None
    assert px4_sensors_lost(LOST.replace("Armed by external command", "Armed")) is None


def _vehicle(name: str) -> FirmwareVehicle:
    spec = ProcessSpec(name=name, argv=("px4",))
    return FirmwareVehicle(0, 1, 0, spec, "udpin:127.0.0.1:1", None)


def test_a_run_names_each_px4_that_had_it_and_no_other(tmp_path: Path) -> None:
    (tmp_path / "px4-0.log").write_text(FLEW)
    (tmp_path / "px4-1.log").write_text(LOST)
    (tmp_path / "ardupilot-2.log").write_text(LOST)  # not a PX4: its words mean otherwise
    vehicles = [_vehicle("px4-0"), _vehicle("px4-1"), _vehicle("ardupilot-2"), _vehicle("px4-3")]
    faults = px4_faults(tmp_path, vehicles)  # px4-3 never wrote a log: no fault to name
    assert len(faults) == 1 and faults[0].startswith(f"{PX4_FAULT}: px4-1 lost its simulated")


def test_real_time_threads_are_counted_and_a_gone_process_has_none() -> None:
    rt, n = realtime_threads(os.getpid())
    assert n >= 1 and rt == 0  # pytest asks for no real-time policy
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert realtime_threads(child.pid) == (0, 0)


def test_a_thread_at_sched_fifo_is_counted() -> None:
    def fifo() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))

    try:
        child = subprocess.Popen(
            [sys.executable, "-c", "import time; time.sleep(30)"], preexec_fn=fifo
        )
    except subprocess.SubprocessError as exc:  # no right to real-time here (not root)
        pytest.skip(f"cannot start a SCHED_FIFO process here: {exc}")
    try:
        rt, n = realtime_threads(child.pid)
        assert n >= 1 and rt == n
    finally:
        child.kill()
        child.wait()


def test_a_px4_recording_with_the_fault_is_named_invalid(tmp_path: Path) -> None:
    """The calibration recording reads the same console: its error carries PX4_FAULT,
    which is what lets its test run again (and nothing else does)."""
    from sitl.calibrate import recording_fault

    log = tmp_path / "nf-calib-px4-9-x" / "firmware.log"
    log.parent.mkdir()
    log.write_text(LOST)
    said = recording_fault("px4", log)
    assert said is not None and said.startswith(PX4_FAULT) and "nf-calib-px4-9-x" in said
    log.write_text(FLEW)
    assert recording_fault("px4", log) is None
    log.write_text(LOST)
    assert recording_fault("ardupilot", log) is None  # only PX4 has this fault
    assert recording_fault("px4", tmp_path / "missing.log") is None
