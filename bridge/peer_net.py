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
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Callable
from typing import Any

from bridge.config import HostPort
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.link import LinkError
from bridge.mavlink.signing import LinkSigning

log = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = 191


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, owner: PeerExchange) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | bytes, int]) -> None:
        self._owner._received(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        log.debug("peer udp: %s", exc)


class PeerExchange:
    """Send GLOBAL_POSITION_INT to peers; hand received ones to ``on_peer(msg)``, and
    range reports (DEBUG_FLOAT_ARRAY, ``bridge.mavlink.ranges``) to ``on_range(msg)``."""

    def __init__(
        self,
        on_peer: Callable[[Any], None],
        listen: HostPort | None,
        peers: tuple[HostPort, ...],
        broadcast_port: int | None = None,
        broadcast_addr: str = "255.255.255.255",
        label: str = "",
        on_range: Callable[[Any], None] | None = None,
        signing: LinkSigning | None = None,
    ) -> None:
        self.signing = signing
        self._on_peer = on_peer
        self._on_range = on_range
        self._listen = listen
        self._peers = peers
        self._bport = broadcast_port
        self._baddr = broadcast_addr
        self._label = label
        self._rx: dict[tuple[str, int], MavlinkCodec] = {}
        self._tx: MavlinkCodec | None = None
        self._unicast: asyncio.DatagramTransport | None = None
        self._bcast: asyncio.DatagramTransport | None = None
        self.listen_port: int | None = None
        self.sent = 0
        self.received = 0

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            if self._listen is not None or self._peers:
                addr = self._listen.as_tuple() if self._listen else ("0.0.0.0", 0)
                t, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), local_addr=addr)
                self._unicast = t
                self.listen_port = int(t.get_extra_info("sockname")[1])
            if self._bport is not None:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                if hasattr(socket, "SO_REUSEPORT"):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                sock.bind(("", self._bport))
                t, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=sock)
                self._bcast = t
        except OSError as exc:
            await self.close()
            raise LinkError(f"peer sockets: {exc.strerror or exc}") from exc

    def set_identity(self, vehicle_sysid: int) -> None:
        self._tx = MavlinkCodec(vehicle_sysid, MAV_COMP_ID_ONBOARD_COMPUTER)
        self._tx.use_signing(self.signing)

    def _received(self, data: bytes, addr: tuple[str, int]) -> None:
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
                self._on_peer(msg)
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
                self._unicast.sendto(data, p.as_tuple())
                self.sent += 1
        if self._bcast is not None and self._bport is not None:
            self._bcast.sendto(data, (self._baddr, self._bport))
            self.sent += 1

    async def close(self) -> None:
        for t in (self._unicast, self._bcast):
            if t is not None:
                t.close()
        self._unicast = self._bcast = None
