"""MAVLink 2 message signing: the key, the timestamp, and what one link accepts.

Key (shared by ``nf-bridge --signing-key FILE`` and ``mock-autopilot --signing-key KEY``):
64 hex digits are the 32-byte key itself; any other text is a passphrase whose SHA-256
is the key, as MAVProxy's ``signing setup`` does. A key *file* must not be readable by
group or others (``mode & 0o077 == 0``), like an ssh private key.

Timestamp: 10 us units since 2015-01-01 00:00:00 UTC (the MAVLink epoch), from the wall
clock. Outgoing frames carry ``max(last + 1, wall clock)``, so a sender that has been up
for a while still looks current to a receiver that has just started (the receiver takes
a *new* stream only if it is at most 60 s older than its own timestamp).

Input (:class:`LinkSigning`), judged by pymavlink's own code (``MAVLink.check_signature``
and ``decode``) with one correction: pymavlink records a frame's timestamp for its stream
*before* it compares the signature, so a single forged frame (no key needed) with a
timestamp far in the future would make every later genuine frame of that stream look
like a replay. Here the signature is compared first; only a genuine frame moves the
stream's timestamp. Rules:

* a signed frame whose signature does not match the key: ``bad_signature``;
* a genuine frame whose timestamp is not above the last one of its stream (link id,
  system id, component id), or, for a stream not heard yet, more than 60 s behind our
  own timestamp (the MAVLink 2 rule, which pymavlink implements): ``replay``;
* an unsigned frame (MAVLink 1 included), unless the link admits unsigned input or the
  message id is in ``unsigned_allowed`` (RADIO_STATUS and RADIO, as ArduPilot does):
  ``unsigned``.

Every codec of one link (one per remote address) shares one :class:`LinkSigning`, so the
replay table covers the link: a recording replayed from another source address is still
a replay.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import stat
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.errors import ConfigError

__all__ = [
    "LINK_ID_AUTOPILOT",
    "LINK_ID_PEERS",
    "MAVLINK_EPOCH_UNIX_S",
    "REJECT_KINDS",
    "LinkSigning",
    "RejectionReporter",
    "parse_signing_key",
    "parse_summary_line",
    "read_signing_key_file",
    "signing_timestamp_10us",
    "summary_line",
]

#: 2015-01-01 00:00:00 UTC, the origin of MAVLink 2 signing timestamps.
MAVLINK_EPOCH_UNIX_S = 1420070400
#: Link ids in our signatures: the autopilot link and the peer network.
LINK_ID_AUTOPILOT = 1
LINK_ID_PEERS = 2
#: Kinds of rejected input, in the order they are reported.
REJECT_KINDS = ("unsigned", "bad_signature", "replay")
#: Accepted unsigned on a signed link, as ArduPilot does (RADIO_STATUS, RADIO).
RADIO_MSG_IDS = frozenset({109, 166})


def signing_timestamp_10us(unix_s: float) -> int:
    """MAVLink 2 signing timestamp: 10 us units since 2015-01-01 00:00:00 UTC."""
    return max(0, int((unix_s - MAVLINK_EPOCH_UNIX_S) * 1e5))


def parse_signing_key(text: str, field_name: str = "signing_key") -> bytes:
    """The 32-byte key from 64 hex digits, else the SHA-256 of ``text`` (a passphrase).

    Errors never quote the text: it is a secret."""
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise ConfigError(field_name, "(empty)", "empty", "give 64 hex digits or a passphrase")
    return hashlib.sha256(text.encode()).digest()


def read_signing_key_file(path: Path, field_name: str = "signing_key_file") -> bytes:
    """The key in ``path`` (see :func:`parse_signing_key`; surrounding whitespace and the
    final newline are not part of it). Refused when group or others may read the file."""
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError as exc:
        raise ConfigError(field_name, str(path), f"cannot read: {exc.strerror}") from None
    if mode & 0o077:
        raise ConfigError(
            field_name,
            str(path),
            f"is readable by group/others (mode {mode:04o})",
            f"chmod 600 {path}",
        )
    try:
        text = path.read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) else "not text"
        raise ConfigError(field_name, str(path), f"cannot read: {why}") from None
    if not text:
        raise ConfigError(
            field_name, str(path), "is empty", "write 64 hex digits or a passphrase into it"
        )
    return parse_signing_key(text, field_name)


class LinkSigning:
    """Signing state of one link: key, link id, replay table, rejection counters.

    ``wall_clock()`` returns Unix seconds (``time.time`` at the edge, a fake in tests);
    it is read before each signed frame is sent. ``accept_unsigned`` admits unsigned input
    (PX4's link, or ArduPilot's before it has the key); it can change during the flight.
    """

    def __init__(
        self,
        secret_key: bytes,
        link_id: int,
        wall_clock: Callable[[], float],
        *,
        accept_unsigned: bool = False,
        unsigned_allowed: frozenset[int] = RADIO_MSG_IDS,
    ) -> None:
        if len(secret_key) != 32:
            raise ValueError(f"secret_key: {len(secret_key)} bytes, need 32")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id={link_id!r}: must be 0..255")
        self.state: Any = mavlink2.MAVLinkSigning()
        self.state.secret_key = secret_key
        self.state.link_id = link_id
        self.state.sign_outgoing = True
        self.state.allow_unsigned_callback = self._allow_unsigned
        self.state.timestamp = signing_timestamp_10us(wall_clock())
        self._wall_clock = wall_clock
        self.accept_unsigned = accept_unsigned
        self.unsigned_allowed = unsigned_allowed
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_KINDS, 0)
        self.accepted_unsigned = 0
        self._failed: str | None = None  # verdict on the signed frame being decoded

    @property
    def link_id(self) -> int:
        return int(self.state.link_id)

    def attach(self, mav: Any) -> None:
        """Make pymavlink ``mav`` sign with this state and judge input by it."""
        mav.signing = self.state
        replay_check = mav.check_signature  # pymavlink's: stream timestamps, 60 s rule

        def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
            if not self.signature_matches(msgbuf):
                self._failed = "bad_signature"
                return False
            if not replay_check(msgbuf, src_system, src_component):
                self._failed = "replay"
                return False
            return True

        mav.check_signature = check_signature

    def signature_matches(self, frame: bytes | bytearray) -> bool:
        """True if the last 6 bytes of signed ``frame`` are its signature under our key."""
        digest = hashlib.sha256(self.state.secret_key + bytes(frame[:-6])).digest()[:6]
        return hmac.compare_digest(digest, bytes(frame[-6:]))

    def before_send(self) -> None:
        """Bring the outgoing timestamp up to the wall clock (it never goes back)."""
        now = signing_timestamp_10us(self._wall_clock())
        if now > self.state.timestamp:
            self.state.timestamp = now

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        # pymavlink asks this for unsigned frames and for signed ones that failed.
        if self._failed is not None:
            kind, self._failed = self._failed, None
            self.rejected[kind] += 1
            return False
        if self.accept_unsigned or msg_id in self.unsigned_allowed:
            self.accepted_unsigned += 1
            return True
        self.rejected["unsigned"] += 1
        return False

    def total_rejected(self) -> int:
        return sum(self.rejected.values())


def describe_rejections(counts: Mapping[str, int]) -> str:
    """``3 unsigned, 0 bad signature, 2 replayed``."""
    names = {"unsigned": "unsigned", "bad_signature": "bad signature", "replay": "replayed"}
    return ", ".join(f"{counts.get(k, 0)} {names[k]}" for k in REJECT_KINDS)


def summary_line(autopilot: LinkSigning, peers: LinkSigning, autopilot_signs: bool) -> str:
    """The bridge's end-of-flight line (an event in its flight log; :func:`parse_summary_line`
    reads it back)."""
    how = "signed" if autopilot_signs else "unsigned accepted"
    return (
        f"signing: autopilot link ({how}) rejected {describe_rejections(autopilot.rejected)}; "
        f"peer network rejected {describe_rejections(peers.rejected)}"
    )


_COUNTS = r"(\d+) unsigned, (\d+) bad signature, (\d+) replayed"
_SUMMARY = re.compile(
    rf"signing: autopilot link \(([^)]*)\) rejected {_COUNTS}; peer network rejected {_COUNTS}"
)


def parse_summary_line(text: str) -> dict[str, dict[str, int]] | None:
    """``{"autopilot": {kind: n}, "peers": {kind: n}}`` from :func:`summary_line`'s text,
    or None if ``text`` is not one."""
    m = _SUMMARY.search(text)
    if m is None:
        return None
    n = [int(g) for g in m.groups()[1:]]
    return {
        "autopilot": dict(zip(REJECT_KINDS, n[:3], strict=True)),
        "peers": dict(zip(REJECT_KINDS, n[3:], strict=True)),
    }


class RejectionReporter:
    """When to report a link's rejections (pure; time is passed in).

    The first rejection is reported at once; later ones at most every ``every_s``, as
    one line with the counts since the last report and the totals, so a flood of forged
    input costs one log line per period.
    """

    def __init__(self, link_name: str, every_s: float = 10.0) -> None:
        self.link_name = link_name
        self.every_s = every_s
        self._reported: dict[str, int] = dict.fromkeys(REJECT_KINDS, 0)
        self._at_s: float | None = None

    def report(self, counts: Mapping[str, int], now_s: float) -> str | None:
        """A line to log now, or None (nothing new, or too soon after the last line)."""
        new = {k: counts.get(k, 0) - self._reported[k] for k in REJECT_KINDS}
        if not any(new.values()):
            return None
        if self._at_s is not None and now_s - self._at_s < self.every_s:
            return None
        first = self._at_s is None
        self._at_s = now_s
        self._reported = {k: counts.get(k, 0) for k in REJECT_KINDS}
        if first:
            return f"signing: {self.link_name} rejected input: {describe_rejections(new)}"
        return (
            f"signing: {self.link_name} rejected {describe_rejections(new)} more "
            f"(total {describe_rejections(counts)})"
        )
