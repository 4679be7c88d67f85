"""Transports for the autopilot link, from pymavlink-style URLs (the I/O edge).

``udpin:HOST:PORT``
    Bind and listen; replies go to whoever sent the last datagram (the autopilot). This is
    how PX4 SITL and the mock are reached: they send to the port, we answer the source.
    Once the daemon has heard the autopilot it calls :meth:`UdpLink.lock`: from then on
    only that address is heard and answered; datagrams from any other source are dropped
    unread and counted (``foreign_datagrams``), so another local program cannot take
    the replies away or pose as the autopilot.
``udpout:HOST:PORT``
    Send to a fixed address from an ephemeral port; the far end learns us from our first
    datagram (the daemon sends a HEARTBEAT every second).
``tcp:HOST:PORT``
    Connect as a client (ArduPilot SITL serves TCP 5760 + 10 * instance); reconnects after
    the far end closes, every ``reconnect_s``.
``/dev/DEVICE[,BAUD]`` or ``serial:/dev/DEVICE[:BAUD]`` (POSIX only)
    A serial port (USB, telemetry radio) in raw 8N1 mode, default 57600 baud, read with the
    event loop's reader callback (no thread). Writes that would block are dropped and
    counted (a saturated radio must not stall the control loop).

A link delivers raw bytes to ``on_data(data, addr)``: one call per datagram on UDP,
arbitrary chunks on TCP and serial (``is_stream``); then ``on_batch(dropped)`` once per
read, after everything that read brought (on UDP, every queued datagram). It owns its
socket and never decodes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from bridge.errors import BridgeError, ConfigError

log = logging.getLogger(__name__)


#: ``on_data(data, addr)``: raw bytes from the far end (a datagram, or a stream's chunk)
OnData = Callable[[bytes, tuple[str, int]], None]
#: ``on_batch(dropped)``: after everything one read brought (``dropped``: see UdpLink)
OnBatch = Callable[[int], None]


class LinkError(BridgeError):
    """The link cannot be opened (address in use, unknown host...)."""


@dataclass(frozen=True)
class LinkSpec:
    kind: str  # "udpin" | "udpout" | "tcp" | "serial"
    host: str  # the device path for serial
    port: int  # the baud rate for serial

    @property
    def is_stream(self) -> bool:
        return self.kind in ("tcp", "serial")

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_url(url: str) -> LinkSpec:
    """Parse a pymavlink-style connection URL (see module docstring)."""
    text = url.strip()
    if text.startswith("/dev/") or text.startswith("serial:"):
        return _parse_serial(url, text)
    if text.upper().startswith("COM"):
        raise ConfigError(
            "connect",
            url,
            "Windows serial ports are not supported",
            "expose the port as UDP with MAVProxy and use udpin:HOST:PORT",
        )
    kind, sep, rest = text.partition(":")
    kind = kind.lower().replace("://", "")
    rest = rest.lstrip("/")
    if not sep or kind not in ("udpin", "udpout", "udp", "tcp"):
        raise ConfigError(
            "connect",
            url,
            "unknown scheme",
            "use udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT",
        )
    if kind == "udp":
        kind = "udpin"
    host, sep, port_text = rest.rpartition(":")
    if not sep or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError("connect", url, "expected SCHEME:HOST:PORT", "e.g. udpin:0.0.0.0:14540")
    if not host:
        host = "0.0.0.0" if kind == "udpin" else "127.0.0.1"
    return LinkSpec(kind, host, int(port_text))


BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000,
              1500000, 2000000, 3000000)  # fmt: skip


def _parse_serial(url: str, text: str) -> LinkSpec:
    body = text.removeprefix("serial:")
    if "," in body:
        device, _, baud_text = body.partition(",")
    elif body.count(":") == 1:
        device, _, baud_text = body.partition(":")
    else:
        device, baud_text = body, "57600"
    if not baud_text.isdigit() or int(baud_text) not in BAUD_RATES:
        raise ConfigError("connect", url, f"baud rate {baud_text!r} not supported",
                          f"use one of {', '.join(map(str, BAUD_RATES))}")  # fmt: skip
    return LinkSpec("serial", device, int(baud_text))


#: datagrams read per wake-up at most, so that a flood cannot starve the event loop
MAX_DATAGRAMS_PER_WAKE = 1024
#: receive buffer asked for (the kernel caps it at net.core.rmem_max): at the default
#: 208 KiB a busy autopilot stream fills it within a second of a stall of this process,
#: and the kernel then drops the *newest* datagrams, the ones that say what happened.
RECEIVE_BUFFER_BYTES = 4 << 20
#: Linux's SO_MEMINFO: the socket's memory figures, the 9th being the datagrams it
#: dropped for lack of room (one getsockopt per wake-up)
SO_MEMINFO = 55 if sys.platform == "linux" else None
_MEMINFO = struct.Struct("9I")


class UdpLink:
    """``udpin`` / ``udpout`` over one non-blocking UDP socket read by the event loop.

    Each wake-up reads every queued datagram (up to :data:`MAX_DATAGRAMS_PER_WAKE`), in
    order, then calls ``on_batch(dropped)`` once, ``dropped`` being how many datagrams the
    kernel discarded since the last batch because the receive buffer was full (Linux;
    0 elsewhere). So after a
    stall of this process the whole backlog is known before anything acts on it: asyncio's
    datagram transport reads one datagram per loop pass, oldest first, which let the
    daemon command from what it knew before the stall. ``drains`` counts the wake-ups
    that left the socket empty: a datagram read while ``drains`` is greater than its value
    at some instant was queued after that instant's backlog."""

    is_stream = False

    def __init__(
        self,
        spec: LinkSpec,
        on_data: OnData,
        on_batch: OnBatch | None = None,
    ) -> None:
        self.spec = spec
        self._on_data = on_data
        self._on_batch = on_batch
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.remote: tuple[str, int] | None = (
            (spec.host, spec.port) if spec.kind == "udpout" else None
        )
        self.local_port: int | None = None
        self.locked = False
        self.foreign_datagrams = 0
        self.dropped = 0  # by the kernel: receive buffer full
        self.drains = 0
        self.drained = True  # the last wake-up emptied the socket
        self.send_errors = 0
        self.late_drops = 0  # sends past their not_after_s

    def lock(self, addr: tuple[str, int]) -> None:
        """Hear and answer only ``addr`` from now on (``udpin``; ``udpout`` is fixed)."""
        self.remote = addr
        self.locked = True

    async def start(self) -> None:
        udpin = self.spec.kind == "udpin"
        try:
            local = (self.spec.host, self.spec.port) if udpin else ("0.0.0.0", 0)
            family, _, _, _, addr = socket.getaddrinfo(*local, type=socket.SOCK_DGRAM)[0]
            if not udpin:
                far = socket.getaddrinfo(self.spec.host, self.spec.port, family,
                                         socket.SOCK_DGRAM)[0][4]  # fmt: skip
                self.remote = (str(far[0]), int(far[1]))
            sock = socket.socket(family, socket.SOCK_DGRAM)
        except OSError as exc:
            raise LinkError(f"cannot open {self.spec}: {exc.strerror or exc}") from exc
        try:
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.bind(addr)
        except OSError as exc:
            sock.close()
            raise LinkError(f"cannot open {self.spec}: {exc.strerror or exc}") from exc
        self._sock = sock
        self.local_port = int(sock.getsockname()[1])
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        sock = self._sock
        if sock is None:
            return
        self.drained = False
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                self.drained = True
                self.drains += 1
                break
            except OSError as exc:  # ICMP port unreachable while the far end is not up
                log.debug("udp error: %s", exc)
                continue
            self._received(data, (str(addr[0]), int(addr[1])))
            if self._sock is None:
                return  # closed by a handler
        dropped = max(0, self._kernel_drops(sock) - self.dropped)
        self.dropped += dropped
        if self._on_batch is not None:
            self._on_batch(dropped)

    def _kernel_drops(self, sock: socket.socket) -> int:
        if SO_MEMINFO is None:
            return self.dropped
        try:
            return int(_MEMINFO.unpack(sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 36))[8])
        except (OSError, struct.error):
            return self.dropped

    def _received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.locked and addr != self.remote:
            self.foreign_datagrams += 1
            return
        if self.spec.kind == "udpin":
            self.remote = addr
        self._on_data(data, addr)

    def send(self, data: bytes, not_after_s: float = math.inf) -> bool:
        """Send one datagram; False if no far end is known yet (udpin before any input),
        the kernel refused it (counted in ``send_errors``), or the monotonic clock is past
        ``not_after_s`` (counted in ``late_drops``), judged the instant before the system
        call: what was decided before a stall of this process stays unsent."""
        sock, remote = self._sock, self.remote
        if sock is None or remote is None:
            return False
        try:
            if time.monotonic() > not_after_s:
                self.late_drops += 1
                return False
            sock.sendto(data, remote)
        except OSError as exc:  # full send buffer, far end gone (ICMP): a lost datagram
            self.send_errors += 1
            log.debug("udp send: %s", exc)
            return False
        return True

    async def close(self) -> None:
        if self._sock is not None:
            if self._loop is not None:
                self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None


class TcpLink:
    """``tcp`` client that reconnects; bytes from the stream go to ``on_data``."""

    is_stream = True

    def __init__(
        self,
        spec: LinkSpec,
        on_data: OnData,
        on_batch: OnBatch | None = None,
        reconnect_s: float = 1.0,
    ) -> None:
        self.spec = spec
        self._on_data = on_data
        self._on_batch = on_batch
        self._reconnect_s = reconnect_s
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None
        self.remote = (spec.host, spec.port)
        self.connected = asyncio.Event()
        self.send_errors = 0  # never: the stream buffers what it cannot write yet
        self.late_drops = 0

    async def start(self) -> None:
        self._task = asyncio.create_task(self._run(), name=f"tcp {self.spec}")

    async def _run(self) -> None:
        while True:
            try:
                reader, writer = await asyncio.open_connection(self.spec.host, self.spec.port)
            except OSError as exc:
                log.debug("tcp connect %s: %s", self.spec, exc)
                await asyncio.sleep(self._reconnect_s)
                continue
            with contextlib.suppress(OSError):
                writer.get_extra_info("socket").setsockopt(
                    socket.IPPROTO_TCP, socket.TCP_NODELAY, 1
                )
            self._writer = writer
            self.connected.set()
            try:
                while data := await reader.read(1 << 18):
                    self._on_data(data, self.remote)
                    if self._on_batch is not None:
                        self._on_batch(0)
            except OSError as exc:
                log.debug("tcp read %s: %s", self.spec, exc)
            finally:
                self.connected.clear()
                self._writer = None
                writer.close()
            await asyncio.sleep(self._reconnect_s)

    def send(self, data: bytes, not_after_s: float = math.inf) -> bool:
        """As :meth:`UdpLink.send`; the stream buffers what it cannot write yet."""
        writer = self._writer
        if writer is None or writer.is_closing():
            return False
        if time.monotonic() > not_after_s:
            self.late_drops += 1
            return False
        writer.write(data)
        return True

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._writer is not None:
            self._writer.close()


class SerialLink:
    """A raw serial port, read by the event loop (``add_reader``), non-blocking writes."""

    is_stream = True

    def __init__(
        self,
        spec: LinkSpec,
        on_data: OnData,
        on_batch: OnBatch | None = None,
    ) -> None:
        self.spec = spec
        self._on_data = on_data
        self._on_batch = on_batch
        self._fd: int | None = None
        self.remote = (spec.host, spec.port)
        self.send_errors = 0  # writes refused or cut short
        self.late_drops = 0

    async def start(self) -> None:
        import termios
        import tty

        try:
            fd = os.open(self.spec.host, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkError(f"cannot open {self.spec.host}: {exc.strerror or exc}") from exc
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{self.spec.port}")
            attrs[4] = attrs[5] = speed  # ispeed, ospeed
            attrs[2] |= termios.CLOCAL | termios.CREAD
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (termios.error, AttributeError) as exc:
            os.close(fd)
            raise LinkError(f"cannot configure {self.spec.host}: {exc}") from exc
        self._fd = fd
        asyncio.get_running_loop().add_reader(fd, self._readable)

    def _readable(self) -> None:
        assert self._fd is not None
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # device unplugged: stop reading, the link monitor reports it
            log.warning("serial %s: %s", self.spec.host, exc)
            asyncio.get_running_loop().remove_reader(self._fd)
            return
        if data:
            self._on_data(data, self.remote)
            if self._on_batch is not None:
                self._on_batch(0)

    def send(self, data: bytes, not_after_s: float = math.inf) -> bool:
        """As :meth:`UdpLink.send`; a write that would block is dropped and counted."""
        fd = self._fd
        if fd is None:
            return False
        if time.monotonic() > not_after_s:
            self.late_drops += 1
            return False
        try:
            written = os.write(fd, data)
        except (BlockingIOError, OSError):
            written = 0
        if written < len(data):
            self.send_errors += 1  # a partial frame is dropped by the far end's CRC
            return False
        return True

    async def close(self) -> None:
        if self._fd is not None:
            asyncio.get_running_loop().remove_reader(self._fd)
            os.close(self._fd)
            self._fd = None


def open_link(
    spec: LinkSpec,
    on_data: OnData,
    on_batch: OnBatch | None = None,
) -> UdpLink | TcpLink | SerialLink:
    """The transport for ``spec`` (call ``await link.start()`` next)."""
    if spec.kind == "tcp":
        return TcpLink(spec, on_data, on_batch)
    if spec.kind == "serial":
        return SerialLink(spec, on_data, on_batch)
    return UdpLink(spec, on_data, on_batch)
