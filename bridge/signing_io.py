"""The daemon's signing and link-lock shell (docs/bridge.md, "Signing").

The codecs do the cryptography (``bridge.mavlink.signing``); this holds what the daemon
decides around them, with time passed in:

- one :class:`~bridge.mavlink.signing.LinkSigning` per link: the autopilot link takes
  unsigned input until the autopilot is seen signing with our key (after SETUP_SIGNING
  on ArduPilot; never on PX4 v1.16, which has no signing); the peer network is signed
  from the start;
- a ``udpin`` autopilot link locks to the autopilot's address on its first own frame,
  so that another local socket can neither pose as the autopilot nor take its replies;
- :meth:`SigningShell.step` (once per tick): SETUP_SIGNING once a second while the
  vehicle is disarmed and does not sign yet, the one warning when it cannot take the key,
  and rejected or foreign input reported (the first at once, then at most every 10 s).

It sends and logs through the two callables it is given.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from bridge.mavlink.codec import MavlinkCodec, is_signed
from bridge.mavlink.link import UdpLink
from bridge.mavlink.signing import (
    LINK_ID_AUTOPILOT,
    LINK_ID_PEERS,
    LinkSigning,
    RejectionReporter,
    summary_line,
)

#: ``event(level, text)``: the daemon's event log
Event = Callable[[str, str], None]


class SigningShell:
    """Signing state of one daemon. Without a key only the link lock is active."""

    def __init__(self, key: bytes | None, link: Any, event: Event) -> None:
        self.link = link
        self.event = event
        self.autopilot = (
            LinkSigning(key, LINK_ID_AUTOPILOT, time.time, accept_unsigned=True) if key else None
        )
        self.peers = LinkSigning(key, LINK_ID_PEERS, time.time) if key else None
        self._reports = (
            (RejectionReporter("autopilot link"), self.autopilot),
            (RejectionReporter("peer network"), self.peers),
        )
        self.autopilot_signs = False
        self.cannot_sign = False  # the autopilot cannot take the key (PX4; armed ArduPilot)
        self._setup_at_s = -math.inf
        self._foreign_reported = 0
        self._foreign_at_s = -math.inf

    @property
    def link_secured(self) -> bool:
        """Start-up may go on: no key, the autopilot signs, or it never will."""
        return self.autopilot is None or self.autopilot_signs or self.cannot_sign

    def codec(self, sysid: int, compid: int, **kw: Any) -> MavlinkCodec:
        """A codec for the autopilot link, signing with our key when we have one."""
        codec = MavlinkCodec(sysid, compid, **kw)
        codec.use_signing(self.autopilot)
        return codec

    def heard_autopilot(self, msg: Any, addr: tuple[str, int], udpin: bool) -> None:
        """A frame of the autopilot itself: lock a udpin link to its address; with a key,
        a signed one (verified, or it would not have been decoded) proves it signs."""
        if udpin and isinstance(self.link, UdpLink) and not self.link.locked:
            self.link.lock(addr)
            self.event(
                "info",
                f"autopilot link: locked to {addr[0]}:{addr[1]}; datagrams from other "
                "addresses are ignored and counted",
            )
        if self.autopilot is not None and not self.autopilot_signs and is_signed(msg):
            self.autopilot_signs = True
            self.autopilot.accept_unsigned = False
            self.event(
                "info",
                "signing: the autopilot signs with our key; unsigned input on the "
                "autopilot link is rejected from now on",
            )

    def step(
        self,
        now: float,
        *,
        known: bool,
        is_px4: bool,
        armed: bool,
        send_setup: Callable[[LinkSigning], None],
    ) -> None:
        """Reports, and the key for ArduPilot. ``known``: the autopilot's kind and system
        id are known; ``send_setup(signing)`` sends SETUP_SIGNING with its key."""
        for reporter, signing in self._reports:
            if signing is not None:
                text = reporter.report(signing.rejected, now)
                if text is not None:
                    self.event("warning", text)
        foreign = getattr(self.link, "foreign_datagrams", 0)
        if foreign > self._foreign_reported and now - self._foreign_at_s >= 10.0:
            self.event(
                "warning",
                f"autopilot link: {foreign - self._foreign_reported} datagrams from other "
                f"addresses ignored (total {foreign})",
            )
            self._foreign_reported, self._foreign_at_s = foreign, now
        if self.autopilot is None or not known or self.autopilot_signs or self.cannot_sign:
            return
        if is_px4:
            self.cannot_sign = True
            self.event(
                "warning",
                "signing: PX4 v1.16 has no MAVLink signing: the autopilot link accepts "
                "unsigned input; what the bridge sends is signed and the peer network "
                "stays signed",
            )
        elif armed:
            self.cannot_sign = True
            self.event(
                "warning",
                "signing: the autopilot is armed and does not sign: ArduPilot refuses "
                "SETUP_SIGNING while armed (disarm, or install the key beforehand); "
                "the autopilot link accepts unsigned input",
            )
        elif now - self._setup_at_s >= 1.0:
            if self._setup_at_s == -math.inf:
                self.event("info", "signing: sending SETUP_SIGNING to the autopilot")
            self._setup_at_s = now
            send_setup(self.autopilot)

    def summaries(self) -> list[str]:
        """End-of-flight lines: what each link rejected, what the lock ignored."""
        out = []
        if self.autopilot is not None and self.peers is not None:
            out.append(summary_line(self.autopilot, self.peers, self.autopilot_signs))
        n = getattr(self.link, "foreign_datagrams", 0)
        if n:
            out.append(
                f"autopilot link: ignored {n} datagrams from addresses other than the autopilot"
            )
        return out
