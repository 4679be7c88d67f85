"""The per-vehicle daemon: the hot path (:mod:`bridge.control_path`), and around it the
periodic work, the end action and the run.

Parts, each its own module:

- :mod:`bridge.control_path`: datagram in -> decode -> vehicle state -> guidance step ->
  setpoint out -> log, paced by the autopilot's own positions;
- :mod:`bridge.authority`: whether and how to command (the start-up machine of
  :mod:`bridge.offboard`, the failsafes of :mod:`bridge.safety`);
- :mod:`bridge.recorder`: events and the flight log.

This module is their I/O shell: the tick loop (own HEARTBEAT, peer expiry, failsafe
timers, signing, the start-up sequence's commands, re-sends), the end action and
:meth:`Daemon.run`. Only it and the hot path read clocks.

Clock: ``now_s`` = simulation seconds at the rate the autopilot's own clock is measured to
run (:class:`bridge.clock.RateClock`; ``time_scale``, the requested speed factor, until it
is measured), so a simulator that does not reach its speed factor does not make timeouts
fire early. Every timeout and rate of the configuration is in that clock. The guidance
itself is paced by the autopilot: each new own GLOBAL_POSITION_INT triggers one step and
one setpoint, so the loop keeps pace at any speed; the re-send timer only fills gaps
(``resend_rate_hz`` in that clock), which keeps the autopilot's offboard watchdog
(counted in simulation time) fed.
Flight-log time is the autopilot's ``time_boot_ms`` (extrapolated between messages by
:class:`bridge.boottime.BootClock`, which never steps back), so logs of vehicles of one
simulator share a time line.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from typing import Any

from bridge.authority import Authority, Outcome
from bridge.autopilot_state import MAV_AUTOPILOT_INVALID, MAV_TYPE_ONBOARD_CONTROLLER
from bridge.config import BridgeConfig
from bridge.control_path import ControlPath
from bridge.errors import BridgeError
from bridge.mavlink.commands import CommandSender
from bridge.mavlink.signing import LinkSigning
from bridge.offboard import MAV_CMD_DO_SET_MODE
from bridge.recorder import Recorder
from bridge.stalls import CATCH_UP_READS

__all__ = ["EXIT_GEOFENCE", "Daemon", "Outcome", "StartupFailed"]

MAV_STATE_ACTIVE = 4

#: The start-up and safety tick (simulation seconds).
TICK_S = 0.1

EXIT_OK = 0
EXIT_STARTUP_FAILED = 1
EXIT_GEOFENCE = 3


class StartupFailed(BridgeError):
    """The start-up sequence could not bring the vehicle under control."""


class Daemon:
    """One vehicle's offboard controller. ``await run(stop)`` until ``stop`` is set."""

    def __init__(self, cfg: BridgeConfig, clock: Callable[[], float] | None = None) -> None:
        self.cfg = cfg
        self.rec = Recorder(cfg)
        self.authority = Authority(cfg, self.event)
        self.path = ControlPath(cfg, clock, self.authority, self.rec)
        self._sender: CommandSender | None = None
        self._tasks: set[asyncio.Task[Any]] = set()

    def event(self, level: str, text: str) -> None:
        self.path.event(level, text)

    @property
    def sender(self) -> CommandSender | None:
        """Commands to the autopilot, once its system is known."""
        path = self.path
        if self._sender is None and path.sysid is not None:
            self._sender = CommandSender(
                path.dispatcher, path.send_msg, path.tx.mav, path.sysid, 1,
                ack_timeout_s=0.5, attempts=3,
            )  # fmt: skip
        return self._sender

    # -- periodic work ------------------------------------------------------------------------
    async def _tick_loop(self) -> None:
        path, authority = self.path, self.authority
        tick_s = TICK_S
        # The tick rides on a guidance step's wake-up: ControlPath.control wakes it once it
        # is due, so a vehicle streaming positions wakes the process once a sample, not once
        # more for the tick (docs/benchmarks.md). Its own timer is the fallback, half a
        # position period later, so that it does not race the sample's datagram.
        fallback_s = tick_s + 0.5 / self.cfg.position_rate_hz
        resend_s = 1.0 / self.cfg.resend_hz
        last_hb = -math.inf
        # Lateness is judged from one wake-up to the next, so that a stall anywhere in the
        # cycle counts (SIGSTOP in a message handler or in this loop's own work too), not
        # only one that falls inside the wait.
        woke_at = time.monotonic()
        path.stall.begin(woke_at)
        while True:
            now = path.now()
            if now - last_hb >= 1.0:
                last_hb = now
                path.send_msg(
                    path.tx.mav.heartbeat_encode(
                        MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                    )
                )
            path.exchange.drain()  # before expiry: a report may be queued
            self._expire_peers(now)
            authority.evaluate(now, path.state, path.target_ne_m, path.stall)
            path.signing.step(
                now,
                known=authority.machine.autopilot is not None and path.sysid is not None,
                is_px4=authority.machine.is_px4,
                armed=path.state.armed,
                send_setup=self._send_setup_signing,
            )
            if authority.starting:
                commands = authority.startup_step(
                    now, path.state, path.signing.link_secured, path.target_ne_m
                )
                for cmd in commands:
                    self._spawn(self._run_command(cmd.label, cmd.command, cmd.params, cmd.attempts))
            if now - path.last_sent_at_s >= resend_s and authority.commanding:
                path.resend(now)
            path.wake.clear()
            path.tick_due_at_s = now + tick_s
            wait_s = fallback_s
            if authority.commanding:
                wait_s = min(wait_s, path.last_sent_at_s + resend_s - path.now())
            woke_at = await self._wait(woke_at, max(wait_s, 0.0005) / path.time_rate())
            path.stall.begin(woke_at)
            if authority.fatal is not None:
                return

    def _expire_peers(self, now: float) -> None:
        for ev in self.path.peers.expire(now):
            if ev.kind == "left":
                self.event(
                    "info",
                    f"peer {ev.sysid} left: team of {ev.n_team}; "
                    "still avoided along the path it may have flown",
                )
            else:
                self.event("info", f"peer {ev.sysid} forgotten: no longer avoided")

    def _send_setup_signing(self, signing: LinkSigning) -> None:
        path = self.path
        assert path.sysid is not None
        msg = path.tx.mav.setup_signing_encode(
            path.sysid, 1, list(signing.state.secret_key), signing.state.timestamp
        )
        path.send_msg(msg, secret=True)

    async def _wait(self, woke_at: float, wait_wall_s: float) -> float:
        """Sleep until woken or ``wait_wall_s`` has passed; after a stall, let the link
        read its backlog first (bridge/stalls.py). Returns the wall time the next unit of
        work begins at: the very reading the stall was judged by, so that a stop between
        the two is not missed (a stop after it is the send check's)."""
        stall = self.path.stall
        stall.wait_until(woke_at + wait_wall_s)
        stalls = stall.stalls
        woke = math.inf
        try:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait_wall_s):
                    await self.path.wake.wait()
        finally:
            # Judged here, or by the first read after the stall (ControlPath.on_link_batch).
            woke = time.monotonic()
            self.path.check_stall(woke)
            stall.stop_waiting()
        if stall.stalls != stalls:
            # The backlog first (each loop pass reads up to 1024 datagrams of it): act
            # on what is true now, not on what was true before the stall.
            for _ in range(CATCH_UP_READS + 1):
                await asyncio.sleep(0)
                if not stall.catching_up:
                    break
            stall.caught_up()  # nothing was queued (a silent link)
            woke = time.monotonic()
        return woke

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _run_command(
        self, label: str, command: int, params: tuple[float, ...], attempts: int = 3
    ) -> None:
        sender = self.sender
        assert sender is not None
        self.rec.log.info("command %s", label)
        result = await sender.send_command(
            command, params, label=label, ack_timeout_s=0.5 / self.path.time_rate(),
            attempts=attempts,
        )  # fmt: skip
        self.authority.machine.on_result(label, result, self.path.now())
        self.path.wake.set()

    # -- end action ---------------------------------------------------------------------------
    async def end_action(self, budget_wall_s: float) -> None:
        """Hand the vehicle to the firmware's hold / land / RTL, within ``budget_wall_s``."""
        deadline = time.monotonic() + budget_wall_s
        authority, path = self.authority, self.path
        ap = authority.machine.autopilot
        flying = path.state.armed and authority.machine.confirmed_mode is not None
        sender = self.sender
        if not authority.commanding or ap is None or sender is None or not flying:
            why = "not commanding" if not authority.commanding else "vehicle not under our control"
            self.event("info", f"end action skipped: {why}")
            authority.commanding = False
            return
        mode = {"hold": ap.hold_mode, "land": ap.land_mode, "rtl": ap.rtl_mode}[self.cfg.end_action]
        authority.ending = True  # keep streaming a hover while the mode changes
        self.event("info", f"end action {self.cfg.end_action}: mode {mode}")
        result = None
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(max(0.05, deadline - time.monotonic() - 0.3)):
                result = await sender.send_command(
                    MAV_CMD_DO_SET_MODE,
                    ap.set_mode_params(mode),
                    label=f"end mode {mode}",
                    ack_timeout_s=min(0.4, budget_wall_s / 4),
                    attempts=2,
                )
        while time.monotonic() < deadline - 0.05 and path.mode_name() != mode:
            await asyncio.sleep(0.02)
        shown = path.mode_name()
        if shown == mode:
            self.event("info", f"end action: HEARTBEAT shows {mode}")
        else:
            self.event(
                "warning", f"end action: {mode} not confirmed (ACK {result}, HEARTBEAT {shown})"
            )
        authority.commanding = False

    # -- run ----------------------------------------------------------------------------------
    def end_summary(self) -> str:
        """The flight's counts of what did not go as sent: one line at the end."""
        path, st = self.path, self.path.stall
        return (
            f"end: {path.setpoints_sent} setpoints sent, {st.stale_setpoints} not sent "
            f"(decided before a stall), {st.sent_across} sent across a stall; "
            f"{st.stalls} stalls; autopilot link: "
            f"{path.link.send_errors} writes refused or cut short, "
            f"{getattr(path.link, 'dropped', 0)} datagrams dropped by the kernel; "
            f"peer link: {path.exchange.send_errors} reports not sent, "
            f"{path.exchange.skipped} of far peers left unread"
        )

    async def run(self, stop: asyncio.Event, log_start_unix_ns: int | None = None) -> Outcome:
        """Fly until ``stop`` is set (then end action) or a fatal condition."""
        self.rec.open(log_start_unix_ns)
        path = self.path
        try:
            await path.link.start()
            await path.exchange.start()
            if path.tracking is not None:
                await path.tracking.open()
            self.event("info", f"listening on {path.spec}; waiting for an autopilot HEARTBEAT")
            tick = asyncio.ensure_future(self._tick_loop())
            stopper = asyncio.ensure_future(stop.wait())
            try:
                await asyncio.wait({tick, stopper}, return_when=asyncio.FIRST_COMPLETED)
                if tick.done() and tick.exception() is not None:
                    raise tick.exception()  # type: ignore[misc]
                if stop.is_set():
                    tick.cancel()
                    await self.end_action(1.6)
                    return Outcome.STOPPED
                if self.authority.fatal is Outcome.GEOFENCE:
                    await self.end_action(3.0)
                    return Outcome.GEOFENCE
                raise StartupFailed(self.authority.machine.failure or "start-up failed")
            finally:
                for t in (tick, stopper, *self._tasks):
                    t.cancel()
                await asyncio.gather(tick, stopper, *self._tasks, return_exceptions=True)
        finally:
            self.event("info", self.end_summary())
            for summary in path.signing.summaries():
                self.event("info", summary)
            if path.tracking is not None:
                self.event("info", path.tracking.summary())
                await path.tracking.close()
            await path.exchange.close()
            await path.link.close()
            self.rec.close()
