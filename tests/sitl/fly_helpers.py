"""Test helpers: run ``nf-sitl`` and ``nf-log analyze`` as a user does, as processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def nf_sitl(
    *args: str, timeout: float = 150, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``nf-sitl ARGS``. Past ``timeout`` it gets SIGTERM, so that it stops the processes it
    started (SIGKILL would orphan them), and SIGKILL only if that takes over 20 s; then
    ``subprocess.TimeoutExpired`` is raised with what it printed."""
    argv = [sys.executable, "-m", "sitl.cli", *args]
    with subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    ) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                out, err = proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
            raise subprocess.TimeoutExpired(argv, timeout, out, err) from None
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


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


def wait_for_text(path: Path, text: str, timeout_s: float) -> None:
    """Wait until the file ``path`` (a process's output) contains ``text``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        time.sleep(0.1)
    tail = path.read_text(errors="replace")[-2000:] if path.exists() else "(no such file)"
    raise AssertionError(f"{text!r} not in {path} after {timeout_s:g} s:\n{tail}")


def fly_and_kill(victim: str, *args: str, timeout: float = 150) -> subprocess.CompletedProcess[str]:
    """``nf-sitl ARGS`` (with ``--out FILE``), and SIGKILL to the one child process whose
    command line contains ``victim`` once bridge 0 is in control."""
    argv = [sys.executable, "-m", "sitl.cli", *args]
    out = Path(args[args.index("--out") + 1])
    with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as p:
        try:
            wait_for_text(out.with_suffix(".d") / "bridge0.log", "-> control", timeout)
            pids = subprocess.run(
                ["pgrep", "-P", str(p.pid), "-f", victim], capture_output=True, text=True
            ).stdout.split()
            assert len(pids) >= 1, f"no child process matches {victim!r}"
            os.kill(int(pids[0]), signal.SIGKILL)
            stdout, stderr = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.terminate()
                p.communicate(timeout=30)
    return subprocess.CompletedProcess(argv, p.returncode, stdout, stderr)
