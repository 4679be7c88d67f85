"""Whole processes: a mock vehicle and its nf-bridge talking through ``nf-sitl impair``
with 20 % loss and 50 +- 25 ms of delay each way, at --speed 4."""

from __future__ import annotations

import re
import signal
import subprocess
from pathlib import Path

import pytest
from bridge_fleet import BIN, Fleet, free_udp_port, wait_for

pytestmark = pytest.mark.slow

SPEC = "loss=0.2,delay=50ms,jitter=25ms"


def counters(log: str, direction: str) -> dict[str, int]:
    line = [x for x in log.splitlines() if "final " in x][-1]
    part = re.search(rf"{direction}: ([^;]*)", line)
    assert part is not None, line
    return {k: int(v) for k, v in (kv.split("=") for kv in part.group(1).split())}


def test_bridge_takes_control_through_a_lossy_delayed_link(tmp_path: Path) -> None:
    f = Fleet(1, "px4", speed=4.0, tmp=tmp_path)
    bridge_port = free_udp_port()
    log_path = tmp_path / "impair.log"
    try:
        with log_path.open("wb") as out:
            f.procs["impair"] = subprocess.Popen(
                [str(BIN / "nf-sitl"), "impair",
                 "--listen", f"127.0.0.1:{f.base_port}", "--to", f"127.0.0.1:{bridge_port}",
                 "--up", SPEC, "--down", SPEC, "--seed", "12", "--stats-every", "2"],
                stdout=out, stderr=subprocess.STDOUT,
            )  # fmt: skip
        wait_for(lambda: "listening on" in log_path.read_text(), 10, "the proxy to bind")
        f.start_mock()
        f.start_bridge(0, connect_port=bridge_port)
        assert f.gcs is not None

        def in_control() -> bool:
            latest = f.gcs.latest([1]) if f.gcs else None
            return (f.gcs is not None and f.gcs.mode(1, "px4") == "OFFBOARD"
                    and latest is not None and latest[1].rel_alt_m > 8.0)  # fmt: skip

        wait_for(in_control, 20, "OFFBOARD control through the impaired link")
        assert f.alive("bridge0") and f.alive("impair")
        assert f.stop("impair", signal.SIGTERM) == 0
        log = log_path.read_text()
        assert "seed 12" in log
        for direction in ("up", "down"):  # up: vehicle -> bridge, down: bridge -> vehicle
            c = counters(log, direction)
            n = c["received"]
            assert n >= 50, (direction, c)  # enough for the binomial bound to mean something
            # 20 % loss, within 5 binomial standard deviations
            assert abs(c["dropped"] - 0.2 * n) <= 5 * (n * 0.16) ** 0.5, (direction, c)
            assert c["delivered"] + c["pending"] == n - c["dropped"] + c["duplicated"], c
            assert c["duplicated"] == c["corrupted"] == 0
            assert c["reordered"] > 0  # +-25 ms jitter overtakes at these rates
    finally:
        f.close()
