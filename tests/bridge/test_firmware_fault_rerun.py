"""The extra runs a test flying PX4 gets: for PX4's own fault, and nothing else."""

from __future__ import annotations

import re
from pathlib import Path

from sitl_team import RERUN_ON_FIRMWARE_FAULT

from sitl.firmware import px4_fault

LOST = (Path(__file__).parents[1] / "sitl" / "data" / "px4_sensors_lost_at_arming.log").read_text()


def _reruns(error: str) -> bool:
    """Whether pytest-rerunfailures would run a test again that failed with ``error``:
    it searches each pattern in ``TYPE: message``."""
    patterns = RERUN_ON_FIRMWARE_FAULT.kwargs["only_rerun"]
    return any(re.search(p, f"AssertionError: {error}") for p in patterns)


def test_a_failure_that_names_the_fault_is_run_again() -> None:
    fault = px4_fault("px4-0", LOST)
    assert fault is not None
    why = f"timed out after 150 s waiting for v0 flying under control\n{fault}\n== vehicle 0"
    assert _reruns(why) and RERUN_ON_FIRMWARE_FAULT.kwargs["reruns"] == 2


def test_any_other_failure_is_not() -> None:
    for why in (
        "timed out after 150 s waiting for v0 flying under control\n== vehicle 0 (sysid 80)",
        "4.269478610424505\nassert 4.269478610424505 > 5.0",
        # PX4's words alone, heard before arming or printed by something else, are not it
        "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0",
    ):
        assert not _reruns(why), why
