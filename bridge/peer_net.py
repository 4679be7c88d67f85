"""UDP peer exchange: the own vehicle's state out, the others' in (the I/O edge).

Wire format: a standard common-dialect ``GLOBAL_POSITION_INT`` (MAVLink 2) whose header
system id is the *vehicle's* (component 191, onboard computer), so any MAVLink tool can
read the mesh. Unicast to a list of ``HOST:PORT`` and/or broadcast to
``BROADCAST_ADDR:PORT``; received on the ``--peer-listen`` socket and/or the broadcast
port (bound with SO_REUSEADDR/SO_REUSEPORT so several bridges on one host can share it).
One decoder per remote address (sequence numbers, split frames). With a signing key
(``signing``) every report is signed and only genuine, fresh ones are taken: all the
decoders share one :class:`~bridge.mavlink.signing.LinkSigning` (one replay table for
the whole peer network, link id ``LINK_ID_PEERS``), which counts what it rejects.

Reading: the sockets are not watched by the event loop. The guidance needs the peers only
at its own step, so the daemon calls :meth:`PeerExchange.drain` there (and on its tick),
and each drain reads everything queued since. A team of N used to wake every bridge up
to 10 (N - 1) times a second, one datagram at a time; on this project's 2-core virtual
machine a wake-up costs 50 to 250 us of CPU before any work (docs/benchmarks.md). Each
datagram keeps the kernel's receive time (SO_TIMESTAMPNS), and :meth:`drain` hands its
age with it, so a report read late is still carried forward from when it arrived
(:meth:`bridge.peers.PeerTable.positions_ne_m`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import sys
import time
from collections.abc import Callable, Collection
from typing import Any

from bridge.config import HostPort
from bridge.mavlink.codec import MAVLINK2_MAGIC, MavlinkCodec
from bridge.mavlink.link import LinkError
from bridge.mavlink.signing import LinkSigning

log = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = 191


#: GLOBAL_POSITION_INT's id (33) as the 3 bytes of a MAVLink 2 header
_GPI_MSGID = bytes((33, 0, 0))
#: at most this many datagrams per socket in one drain: a flood cannot hold the loop
DRAIN_MAX = 4096
#: the receive buffer asked for: 100 ms of a 250-vehicle team's reports at 10 Hz
RCVBUF_BYTES = 1 << 21
_ANCILLARY = socket.CMSG_SPACE(16)  # struct timespec
# Linux's SO_TIMESTAMPNS (asm-generic value: x86, arm, riscv), which the socket module
# does not name; its control message (SCM_TIMESTAMPNS, the same number) is a timespec of
# CLOCK_REALTIME. Elsewhere a report is stamped when it is drained.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform == "linux" else None)


class PeerExchange:
    """Send GLOBAL_POSITION_INT to peers; on :meth:`drain`, hand received ones to
    ``on_peer(msg, age_s)`` (``age_s``: wall seconds since the kernel received it), and
    range reports (DEBUG_FLOAT_ARRAY, ``bridge.mavlink.ranges``) to ``on_range(msg)``."""

    def __init__(
        self,
        on_peer: Callable[[Any, float], None],
        listen: HostPort | None,
        peers: tuple[HostPort, ...],
        broadcast_port: int | None = None,
        broadcast_addr: str = "255.255.255.255",
        label: str = "",
        on_range: Callable[[Any], None] | None = None,
        signing: LinkSigning | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.signing = signing
        self._clock = clock  # wall seconds: when a far peer's report is due
        self._on_peer = on_peer
        self._on_range = on_range
        self._listen = listen
        self._peers = peers
        self._bport = broadcast_port
        self._baddr = broadcast_addr
        self._label = label
        self._rx: dict[tuple[str, int], MavlinkCodec] = {}
        self._tx: MavlinkCodec | None = None
        self._unicast: socket.socket | None = None
        self._bcast: socket.socket | None = None
        self.listen_port: int | None = None
        self.sent = 0
        self.send_errors = 0
        self.received = 0
        self.skipped = 0  # far peers' position reports left undecoded
        self._far: frozenset[int] = frozenset()
        self._far_every_s = 0.0
        self._far_next: dict[int, float] = {}

    async def start(self) -> None:
        try:
            if self._listen is not None or self._peers:
                addr = self._listen.as_tuple() if self._listen else ("0.0.0.0", 0)
                self._unicast = _socket()
                self._unicast.bind(addr)
                self.listen_port = int(self._unicast.getsockname()[1])
            if self._bport is not None:
                self._bcast = sock = _socket()
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                if hasattr(socket, "SO_REUSEPORT"):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                sock.bind(("", self._bport))
        except OSError as exc:
            await self.close()
            raise LinkError(f"peer sockets: {exc.strerror or exc}") from exc

    def drain(self) -> int:
        """Read every datagram queued on the peer sockets (at most ``DRAIN_MAX`` each) and
        hand on what they carry. Returns how many datagrams were read."""
        n = 0
        for sock in (self._unicast, self._bcast):
            if sock is None:
                continue
            for _ in range(DRAIN_MAX):
                try:
                    data, anc, _flags, addr = sock.recvmsg(65535, _ANCILLARY)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:  # an ICMP error of an earlier send: not fatal
                    log.debug("peer udp: %s", exc)
                    continue
                n += 1
                if self._far and self._skip(data):
                    continue
                self._received(data, (str(addr[0]), int(addr[1])), _age_s(anc))
        return n

    def read_far_peers(self, sysids: Collection[int], every_wall_s: float) -> None:
        """Of the peers ``sysids``, decode one position report each ``every_wall_s`` and
        drop the others by their header: peers beyond the law's reach (the daemon says
        which, ``bridge.guidance.shaping.reach_m``), whose reports only keep them counted
        and tell when they come near. Every other message is read as before."""
        self._far = frozenset(sysids)
        self._far_every_s = every_wall_s

    @property
    def far_peers(self) -> frozenset[int]:
        """The peers read once in a while (``read_far_peers``)."""
        return self._far

    def _skip(self, data: bytes) -> bool:
        """Whether ``data`` is one far peer's position report, due for nothing yet."""
        n = len(data)
        if n < 12 or data[0] != MAVLINK2_MAGIC or data[7:10] != _GPI_MSGID:
            return False
        if n != 12 + data[1] + (13 if data[2] & 0x01 else 0):
            return False  # not exactly one frame: read it whole
        sysid = data[5]
        if sysid not in self._far:
            return False
        t = self._clock()
        if t < self._far_next.get(sysid, -math.inf):
            self.skipped += 1
            return True
        self._far_next[sysid] = t + self._far_every_s
        return False

    def set_identity(self, vehicle_sysid: int) -> None:
        self._tx = MavlinkCodec(vehicle_sysid, MAV_COMP_ID_ONBOARD_COMPUTER)
        self._tx.use_signing(self.signing)

    def _received(self, data: bytes, addr: tuple[str, int], age_s: float = 0.0) -> None:
        codec = self._rx.get(addr)
        if codec is None:
            if len(self._rx) > 256:  # a noisy network must not grow this without bound
                self._rx.clear()
            codec = self._rx[addr] = MavlinkCodec(255, 0)
            codec.use_signing(self.signing)
        for msg in codec.parse_buffer(data):
            kind = msg.get_type()
            if kind == "GLOBAL_POSITION_INT":
                self.received += 1
                self._on_peer(msg, age_s)
            elif kind == "DEBUG_FLOAT_ARRAY" and self._on_range is not None:
                self.received += 1
                self._on_range(msg)

    def send_position(self, gpi: Any) -> None:
        """Re-send the own GLOBAL_POSITION_INT fields under the vehicle's system id."""
        if self._tx is None:
            return
        msg = self._tx.mav.global_position_int_encode(
            gpi.time_boot_ms, gpi.lat, gpi.lon, gpi.alt, gpi.relative_alt,
            gpi.vx, gpi.vy, gpi.vz, gpi.hdg,
        )  # fmt: skip
        self._send(self._tx.encode(msg))

    def send_message(self, build: Callable[[Any], Any]) -> None:
        """Send ``build(mav)`` (a pymavlink message) under the vehicle's system id."""
        if self._tx is not None:
            self._send(self._tx.encode(build(self._tx.mav)))

    def _send(self, data: bytes) -> None:
        if self._unicast is not None:
            for p in self._peers:
                self._sendto(self._unicast, data, p.as_tuple())
        if self._bcast is not None and self._bport is not None:
            self._sendto(self._bcast, data, (self._baddr, self._bport))

    def _sendto(self, sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        """A report that cannot leave now is dropped, not queued: the next one is newer."""
        try:
            sock.sendto(data, addr)
            self.sent += 1
        except OSError as exc:  # a full buffer, an unreachable peer's ICMP error
            self.send_errors += 1
            log.debug("peer udp send to %s:%d: %s", addr[0], addr[1], exc)

    async def close(self) -> None:
        for sock in (self._unicast, self._bcast):
            if sock is not None:
                sock.close()
        self._unicast = self._bcast = None


def _socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    with contextlib.suppress(OSError):  # capped by net.core.rmem_max
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
    if _SO_TIMESTAMPNS is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    return sock


def _age_s(ancillary: list[tuple[int, int, bytes]]) -> float:
    """Wall seconds since the kernel received the datagram (0 when it did not say)."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack("qq", data[:16])
            age = (time.time_ns() - (sec * 1_000_000_000 + nsec)) / 1e9
            return min(max(age, 0.0), 1.0)  # a realtime clock step must not throw it far
    return 0.0
