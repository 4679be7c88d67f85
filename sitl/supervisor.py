"""Run a flight plan's processes: start, prefix and keep their output, stop them all.

Stopping is terminate (SIGTERM), wait, then kill: every process started here is gone
when ``Supervisor.stop`` returns, whatever state it was in.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from bridge.errors import BridgeError
from sitl.plan import ProcessSpec

log = logging.getLogger(__name__)


class ProcessError(BridgeError, RuntimeError):
    """A process of the flight could not be started or died early."""

    def __init__(self, name: str, message: str) -> None:
        self.name = name
        super().__init__(f"{name}: {message}")


@dataclass
class Running:
    spec: ProcessSpec
    proc: asyncio.subprocess.Process
    output: Path
    pump: asyncio.Task[None] | None = None
    tail: list[str] = field(default_factory=list)


class Supervisor:
    """Owns the processes of one flight.

    Output of each goes to ``run_dir/<name>.log``; with ``echo`` set it is also copied
    to ``echo`` prefixed with ``[name]``. The last lines are kept for error messages.
    """

    def __init__(self, run_dir: Path, echo: TextIO | None = None) -> None:
        self.run_dir = run_dir
        self.echo = echo
        self.running: list[Running] = []

    async def start(self, spec: ProcessSpec) -> Running:
        env = {**os.environ, **spec.env, "PYTHONUNBUFFERED": "1"}
        out_path = self.run_dir / f"{spec.name}.log"
        if spec.cwd is not None:
            spec.cwd.mkdir(parents=True, exist_ok=True)
        try:
            proc = await asyncio.create_subprocess_exec(
                *spec.argv,
                cwd=spec.cwd,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.STDOUT,
                env=env,
                start_new_session=True,  # a Ctrl-C in the terminal reaches only us
            )
        except OSError as exc:
            raise ProcessError(spec.name, f"cannot start {spec.argv[0]}: {exc}") from None
        r = Running(spec, proc, out_path)
        r.pump = asyncio.create_task(self._pump(r), name=f"pump-{spec.name}")
        self.running.append(r)
        return r

    async def _pump(self, r: Running) -> None:
        assert r.proc.stdout is not None
        with r.output.open("w") as f:
            while True:
                line = await r.proc.stdout.readline()
                if not line:
                    return
                text = line.decode(errors="replace").rstrip("\n")
                f.write(text + "\n")
                f.flush()
                r.tail.append(text)
                del r.tail[:-20]
                if self.echo is not None:
                    print(f"[{r.spec.name}] {text}", file=self.echo, flush=True)

    def exited(self) -> Running | None:
        """The first process that has exited on its own, or None while all run."""
        return next((r for r in self.running if r.proc.returncode is not None), None)

    async def stop(
        self, names: Sequence[str] | None = None, grace_s: float = 5.0, kill_s: float = 2.0
    ) -> dict[str, int | None]:
        """SIGTERM the named processes (default all), wait ``grace_s``, then SIGKILL."""
        targets = [r for r in self.running if names is None or r.spec.name in names]
        for r in targets:
            if r.proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    r.proc.send_signal(signal.SIGTERM)
        codes: dict[str, int | None] = {}
        for r in targets:
            try:
                async with asyncio.timeout(grace_s):
                    await r.proc.wait()
            except TimeoutError:
                log.warning("%s did not stop within %.1f s; killing it", r.spec.name, grace_s)
                with contextlib.suppress(ProcessLookupError):
                    r.proc.kill()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(kill_s):
                        await r.proc.wait()
            if r.pump is not None:
                with contextlib.suppress(TimeoutError, asyncio.CancelledError):
                    async with asyncio.timeout(kill_s):
                        await r.pump
            codes[r.spec.name] = r.proc.returncode
        return codes

    async def __aenter__(self) -> Supervisor:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


def describe_exit(r: Running) -> str:
    """``exited early with status -9 (SIGKILL)`` and the last lines it printed."""
    code = r.proc.returncode
    why = f"status {code}"
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            why += f" ({signal.Signals(-code).name})"
    tail = "\n  ".join(r.tail[-5:]) or "(no output)"
    return f"exited early with {why}:\n  {tail}"


def stderr_echo(enabled: bool) -> TextIO | None:
    return sys.stderr if enabled else None
