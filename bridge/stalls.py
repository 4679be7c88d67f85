"""The bridge's own stalls, and what it may do after one (pure: every clock is an argument).

A stall is this process not running when it should: SIGSTOP, a starved CPU, a swapped-out
page. Meanwhile nothing it sends goes out, the autopilot's offboard-loss failsafe may act,
and the socket queues what the autopilot says. Four rules keep the thawed bridge from
commanding out of its pre-stall state (docs/bridge.md, "Safety rules"):

1. **Judged on the wall clock.** The tick loop says when it is due to wake
   (:meth:`StallGuard.wait_until`); whoever runs first after that instant plus
   :data:`STALL_REPORT_S` (the tick itself, or a link read) reports the stall, once.
2. **Backlog first.** After a stall nothing is commanded until a read leaves the link
   empty, or :data:`CATCH_UP_READS` reads have gone by (:meth:`StallGuard.read`): the
   oldest datagrams come first, and acting on them would command from the past.
3. **Decisions expire.** Each unit of work (a link read, a tick) notes when it began
   (:meth:`StallGuard.begin`). A setpoint that reaches the socket more than
   :data:`STALL_REPORT_S` of wall time after its unit began was decided before a stall,
   and is not sent (:meth:`StallGuard.send_deadline`, checked by the link the instant
   before its system call). The tick's unit begins at the very clock reading its stall
   check used, so a stop anywhere is caught by one or the other, except in the
   interpreter's microsecond between the link's check and the system call; sends that
   a stall interrupted are counted (:meth:`StallGuard.sent`).
4. **Lost datagrams hide the mode.** When the kernel dropped autopilot datagrams soon
   after a stall (the receive buffer was full), the dropped ones are the newest, so the
   mode the bridge knows may be stale. It sends no setpoint until a HEARTBEAT queued
   after that backlog is read (:meth:`StallGuard.hold_until_drain`,
   :meth:`StallGuard.heard_heartbeat`). The link counts its *drains* (reads that left it
   empty): a datagram read once the count passes its value at some instant was queued
   after that instant's backlog.

``wall_s`` arguments are a monotonic wall clock (s); ``now_s`` ones are the bridge's own
clock, which runs at the autopilot's rate (simulated seconds).
"""

from __future__ import annotations

import math

#: a tick that wakes this much later than asked (wall seconds) is reported as a stall
STALL_REPORT_S = 0.25
#: after a stall, reads of the link (each up to MAX_DATAGRAMS_PER_WAKE) before acting
#: regardless: more than the 4 MiB receive buffer holds of small datagrams
CATCH_UP_READS = 16
#: kernel drops this soon after a stall (own clock, s) hold setpoints until a fresh HEARTBEAT
DROPS_AFTER_STALL_S = 1.0


class StallGuard:
    """Stall detection, catch-up and the stale-decision and unknown-mode holds."""

    def __init__(self, wall_s: float) -> None:
        self.stalls = 0
        self.stalled_at_s: float | None = None  # when the last stall was judged (own clock)
        self.stall_s = 0.0  # how long it lasted (own clock)
        self.stale_setpoints = 0  # setpoints not sent: decided before a stall
        self.sent_across = 0  # setpoints whose send a stall interrupted (they may be late)
        self._due_wall_s = math.inf  # when the tick loop is due to wake
        self._began_wall_s = wall_s  # when the unit of work now running began
        self._reads: int | None = None  # reads since a stall while catching up, or None
        self._fresh_after_drain: int | None = None  # drains a HEARTBEAT must come after

    # -- the tick loop's wait ---------------------------------------------------------------
    def wait_until(self, due_wall_s: float) -> None:
        """The tick loop sleeps until ``due_wall_s``: later than that, and we stalled."""
        self._due_wall_s = due_wall_s

    def stop_waiting(self) -> None:
        """The tick loop is awake: nobody is late."""
        self._due_wall_s = math.inf

    def judge(self, wall_s: float, now_s: float, time_rate: float) -> float | None:
        """A stall's wall-clock length if one has just ended (reported once), else None.
        Starts the catch-up (rule 2)."""
        late_s = wall_s - self._due_wall_s
        if late_s <= STALL_REPORT_S:
            return None
        self._due_wall_s = math.inf
        self.stalls += 1
        self.stalled_at_s, self.stall_s = now_s, late_s * time_rate
        self._reads = 0
        return late_s

    # -- rule 2: the backlog first ------------------------------------------------------------
    @property
    def catching_up(self) -> bool:
        return self._reads is not None

    def read(self, drained: bool) -> bool:
        """One read of the link is done (``drained``: it left the link empty). True when
        the bridge may act on what it has read."""
        if self._reads is None:
            return True
        self._reads += 1
        if not drained and self._reads < CATCH_UP_READS:
            return False
        self._reads = None
        return True

    def caught_up(self) -> None:
        """Nothing is queued after all (a silent link): end the catch-up."""
        self._reads = None

    # -- rule 3: decisions expire -----------------------------------------------------------
    def begin(self, wall_s: float) -> None:
        """A unit of work (a link read, a tick) begins: what it decides dates from now."""
        self._began_wall_s = wall_s

    def send_deadline(self) -> float:
        """The wall time after which a setpoint of the unit now running is not sent: the
        link compares it with the clock the instant before its system call."""
        return self._began_wall_s + STALL_REPORT_S

    def dropped_stale(self) -> None:
        """The link dropped a setpoint past its :meth:`send_deadline`."""
        self.stale_setpoints += 1

    def sent(self, after_wall_s: float) -> bool:
        """A setpoint passed the link's deadline check and was sent; True (and counted)
        when the clock read after the send is later than the deadline by more than a
        stall: one fell between the check and here, mostly inside the system call (the
        datagram left before it), else in the interpreter's microsecond before it (the
        datagram left after it). This counts both."""
        if after_wall_s - self.send_deadline() <= STALL_REPORT_S:
            return False
        self.sent_across += 1
        return True

    # -- rule 4: lost datagrams hide the mode -------------------------------------------------
    def stalled_recently(self, now_s: float) -> bool:
        at = self.stalled_at_s
        return at is not None and now_s - at <= DROPS_AFTER_STALL_S

    def hold_until_drain(self, drains: int, drained: bool) -> None:
        """The kernel dropped datagrams: no setpoints until a HEARTBEAT read after the
        backlog now queued (after this read's drain, or the next one)."""
        self._fresh_after_drain = drains + (0 if drained else 1)

    def heard_heartbeat(self, drains: int) -> None:
        """A HEARTBEAT was read while the link had drained ``drains`` times."""
        if self._fresh_after_drain is not None and drains >= self._fresh_after_drain:
            self._fresh_after_drain = None

    @property
    def mode_known(self) -> bool:
        """False while rule 4 holds setpoints back."""
        return self._fresh_after_drain is None
