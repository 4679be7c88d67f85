"""The asyncio UDP shell around the pure :class:`~mock_autopilot.vehicle.Vehicle` cores.

One process serves all N vehicles: one event loop, one UDP socket per vehicle (bound to
``base_port + 40 + i``, or ``+ 250 + i`` above 40 vehicles), one scheduler that wakes at
the earliest telemetry deadline of any vehicle. Each socket is drained whenever it is
readable (up to MAX_DRAIN datagrams per wake-up), not read one datagram per loop
iteration as asyncio's datagram transport does: when the machine is short of CPU that
transport let setpoints queue in the kernel for seconds of simulated time, and the
vehicles flew on stale commands (docs/sitl.md).
A single loop keeps every vehicle on the same simulation clock and costs one process
instead of N, which is what lets 32 vehicles at 50 Hz keep real time on two shared cores
(docs/mock_autopilot.md has the figures).

Addressing: a vehicle streams to ``target_host:(base_port + i)`` and, when enabled, to
``target_host:gcs_port``. When a valid MAVLink 2 message that is not addressed to another
system arrives from some address, that address becomes a peer and is streamed to as
well, for as long as it keeps talking (PEER_TIMEOUT_S); up to MAX_LIVE_PEERS peers at
once, so a second tool talking to a vehicle does not take the stream away from the first
or from a passive listener on ``base_port + i``. Each peer address gets its own codec
(parser buffer, outgoing sequence numbers).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import signal
import socket
import time
from collections.abc import Callable, Iterable
from typing import Any

from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.signing import LinkSigning
from mock_autopilot.clock import SimClock
from mock_autopilot.config import MockConfig
from mock_autopilot.errors import PortInUseError
from mock_autopilot.vehicle import Vehicle

__all__ = ["MockServer", "run"]

log = logging.getLogger(__name__)

Addr = tuple[str, int]
#: Messages of one step are packed into datagrams up to this size.
MAX_DATAGRAM = 1400
#: The scheduler never sleeps longer than this (wall s), so stop requests are prompt.
MAX_SLEEP_S = 0.05
#: Peer codecs kept per vehicle before the oldest is dropped (bounded under floods).
MAX_PEERS = 16
#: Datagrams read per socket per wake-up at most, so a flood cannot starve the scheduler.
MAX_DRAIN = 1000
#: A peer is streamed to while it was heard within this many wall seconds...
PEER_TIMEOUT_S = 5.0
#: ...and at most this many peers at once (the most recently heard).
MAX_LIVE_PEERS = 4


class UdpSocket:
    """A bound, non-blocking UDP socket with the part of a datagram transport we use.

    The event loop calls :meth:`drain` when it is readable; a send that would block is
    dropped (UDP semantics) and counted, never queued.
    """

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.dropped_tx = 0
        self._closed = False

    def sendto(self, data: bytes, addr: Addr) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:  # EAGAIN, or ICMP unreachable reported on a later call
            self.dropped_tx += 1

    def drain(self, endpoint: VehicleEndpoint) -> None:
        for _ in range(MAX_DRAIN):
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                return
            except OSError as exc:  # e.g. ICMP port unreachable from a closed peer
                endpoint.error_received(exc)
                continue
            endpoint.datagram_received(data, addr)

    def is_closing(self) -> bool:
        return self._closed

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.sock.close()


class VehicleEndpoint:
    """One vehicle's socket: decode inbound, feed the core, encode and send outbound."""

    def __init__(
        self,
        vehicle: Vehicle,
        now_s: Callable[[], float],
        offboard_addr: Addr,
        gcs_addr: Addr | None,
        signing: tuple[bytes, bool] | None = None,
    ) -> None:
        self.vehicle = vehicle
        #: one signing state for every peer of this vehicle (one replay table)
        self.signing: LinkSigning | None = None
        if signing is not None:
            self.signing = self._link_signing(*signing)
        self.now_s = now_s
        self.default_addr = offboard_addr
        self.gcs_addr = gcs_addr
        #: peers that spoke valid MAVLink for us -> wall time last heard (monotonic s)
        self.peers: dict[Addr, float] = {}
        self.transport: UdpSocket | None = None
        self._codecs: dict[Addr, MavlinkCodec] = {}
        self.rx_datagrams = 0
        self.rx_errors = 0
        self.handler_errors = 0

    def connection_made(self, transport: UdpSocket) -> None:
        self.transport = transport

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from a peer that is not listening yet: expected.
        log.debug("vehicle %d: socket error %s", self.vehicle.cfg.sysid, exc)

    def _codec(self, addr: Addr) -> MavlinkCodec:
        codec = self._codecs.get(addr)
        if codec is None:
            if len(self._codecs) >= MAX_PEERS:
                oldest = next(iter(self._codecs))
                if oldest not in self.peers and oldest not in (self.default_addr, self.gcs_addr):
                    del self._codecs[oldest]
            v = self.vehicle.cfg
            codec = MavlinkCodec(v.sysid, v.compid, accept_mavlink1=False)
            codec.use_signing(self.signing)
            self._codecs[addr] = codec
        return codec

    def _link_signing(self, key: bytes, accept_unsigned: bool) -> LinkSigning:
        return LinkSigning(
            key, self.vehicle.cfg.instance & 0xFF, time.time, accept_unsigned=accept_unsigned
        )

    def _apply_signing_setup(self) -> None:
        """SETUP_SIGNING accepted by the core (ArduPilot personality): from now on sign
        with that key and require it on input; an all-zero key with timestamp 0 turns
        signing off. The outgoing timestamp starts 60 s past the one given, as
        ArduPilot's load_signing_key does."""
        setup, self.vehicle.signing_setup = self.vehicle.signing_setup, None
        assert setup is not None
        key, timestamp_10us = setup
        if timestamp_10us == 0 and not any(key):
            self.signing = None
        else:
            self.signing = self._link_signing(key, accept_unsigned=False)
            self.signing.state.timestamp = max(
                self.signing.state.timestamp, timestamp_10us + 60 * 100_000
            )
        for codec in self._codecs.values():
            codec.use_signing(self.signing)
        log.info(
            "vehicle %d: SETUP_SIGNING: signing %s",
            self.vehicle.cfg.sysid, "off" if self.signing is None else "on",
        )  # fmt: skip

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.rx_datagrams += 1
        peer: Addr = (str(addr[0]), int(addr[1]))
        codec = self._codec(peer)
        before = codec.rx_errors
        msgs = codec.parse_buffer(data)
        self.rx_errors += codec.rx_errors - before
        if not msgs:
            return
        out: list[Any] = []
        me = self.vehicle.cfg
        now = self.now_s()
        for msg in msgs:
            if msg.get_srcSystem() == me.sysid and msg.get_srcComponent() == me.compid:
                continue  # our own echo (e.g. a loopback) or a clash; never act on it
            target = getattr(msg, "target_system", 0)
            if target in (0, me.sysid) and peer != self.gcs_addr:
                if peer not in self.peers:
                    log.info("vehicle %d: streaming to peer %s:%d", me.sysid, *peer)
                self.peers[peer] = time.monotonic()
            try:
                out.extend(self.vehicle.handle(msg, now))
            except Exception:  # a peer must never take the vehicle down; keep serving
                self.handler_errors += 1
                if self.handler_errors == 1:
                    log.exception("vehicle %d: error handling %s", me.sysid, msg.get_type())
            if self.vehicle.signing_setup is not None:
                self._apply_signing_setup()
        if out:
            self.send(out, extra=peer)

    def destinations(self) -> list[Addr]:
        """The contract's ``base_port + i``, the live peers (heard within PEER_TIMEOUT_S,
        newest MAX_LIVE_PEERS) and the GCS port, without duplicates."""
        if self.peers:
            now = time.monotonic()
            for addr in [a for a, t in self.peers.items() if now - t > PEER_TIMEOUT_S]:
                del self.peers[addr]
            if len(self.peers) > MAX_LIVE_PEERS:
                newest = sorted(self.peers, key=self.peers.__getitem__)[-MAX_LIVE_PEERS:]
                self.peers = {a: self.peers[a] for a in newest}
        dests = [self.default_addr]
        dests += [a for a in self.peers if a != self.default_addr]
        if self.gcs_addr is not None and self.gcs_addr not in dests:
            dests.append(self.gcs_addr)
        return dests

    def send(self, msgs: Iterable[Any], extra: Addr | None = None) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        msgs = list(msgs)
        dests = self.destinations()
        if extra is not None and extra not in dests:
            dests.append(extra)
        for dest in dests:
            codec = self._codec(dest)
            chunk = bytearray()
            for msg in msgs:
                frame = codec.encode(msg)
                if chunk and len(chunk) + len(frame) > MAX_DATAGRAM:
                    self.transport.sendto(bytes(chunk), dest)
                    chunk = bytearray()
                chunk += frame
            if chunk:
                self.transport.sendto(bytes(chunk), dest)


class MockServer:
    """Owns the vehicles, their endpoints and the simulation clock."""

    def __init__(self, cfg: MockConfig, wall0_s: float | None = None) -> None:
        self.cfg = cfg
        self.clock = SimClock(time.monotonic() if wall0_s is None else wall0_s, cfg.speed)
        unix_us = int(time.time() * 1e6)
        self.vehicles = [
            Vehicle(cfg.vehicle_config(i, unix_start_us=unix_us), now_s=0.0)
            for i in range(cfg.vehicles)
        ]
        self.endpoints: list[VehicleEndpoint] = []

    def now_s(self) -> float:
        return self.clock.sim(time.monotonic())

    async def open(self) -> None:
        """Bind every vehicle's socket; :class:`PortInUseError` (all closed) if one fails."""
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        gcs = (cfg.target_host, cfg.gcs_port) if cfg.gcs_port else None
        try:
            for i, vehicle in enumerate(self.vehicles):
                port = cfg.local_port(i)
                signing = (cfg.signing_key, cfg.allow_unsigned) if cfg.signing_key else None
                ep = VehicleEndpoint(
                    vehicle, self.now_s, (cfg.target_host, cfg.offboard_port(i)), gcs, signing
                )
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.setblocking(False)
                    sock.bind((cfg.bind_host, port))
                except OSError as exc:
                    sock.close()
                    reason = "address already in use" if exc.errno == errno.EADDRINUSE else str(exc)
                    raise PortInUseError(cfg.bind_host, port, i, reason) from exc
                udp = UdpSocket(sock)
                ep.connection_made(udp)
                self.endpoints.append(ep)
                loop.add_reader(sock.fileno(), udp.drain, ep)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for ep in self.endpoints:
            if ep.transport is not None and not ep.transport.is_closing():
                with contextlib.suppress(RuntimeError, ValueError):  # loop gone / fd closed
                    asyncio.get_running_loop().remove_reader(ep.transport.sock.fileno())
                ep.transport.close()
        self.endpoints.clear()

    def tick(self) -> float:
        """Step every vehicle to now, send what is due; return the wall sleep until next."""
        now = self.now_s()
        deadline = float("inf")
        for ep in self.endpoints:
            out = ep.vehicle.step(now)
            if out:
                ep.send(out)
            deadline = min(deadline, ep.vehicle.next_deadline())
        wait = self.clock.wall(deadline) - time.monotonic()
        return min(max(wait, 0.0), MAX_SLEEP_S)

    async def serve(self, stop: asyncio.Event) -> None:
        """Run until ``stop`` is set or the simulated ``duration_s`` has passed."""
        end = self.cfg.duration_s
        while not stop.is_set():
            wait = self.tick()
            if end is not None and self.now_s() >= end:
                break
            # A plain sleep (<= MAX_SLEEP_S) is cheaper than waiting on the event with a
            # timeout, and still notices a stop request within 50 ms.
            await asyncio.sleep(wait)


async def run(cfg: MockConfig, ready: Callable[[MockServer], None] | None = None) -> None:
    """Open, serve until SIGINT/SIGTERM (or ``duration_s``), close. Raises on bind errors."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError):  # not the main thread
            pass
    server = MockServer(cfg)
    try:
        await server.open()
        if ready is not None:
            ready(server)
        await server.serve(stop)
    finally:
        server.close()
        for sig in installed:
            loop.remove_signal_handler(sig)
