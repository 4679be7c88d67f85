"""Test helpers: run ``nf-sitl`` and ``nf-log analyze`` as a user does, as processes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any


def nf_sitl(
    *args: str, timeout: float = 150, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def nf_log_analyze(path: Path) -> dict[str, Any]:
    """``nf-log analyze PATH --json``; asserts it exits 0."""
    a = subprocess.run(
        [sys.executable, "-m", "bridge.flightlog.cli", "analyze", str(path), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert a.returncode == 0, a.stderr
    out: dict[str, Any] = json.loads(a.stdout)
    return out


def no_process_mentions(text: str) -> bool:
    p = subprocess.run(["pgrep", "-f", text], capture_output=True, text=True)
    return p.stdout.strip() == ""
