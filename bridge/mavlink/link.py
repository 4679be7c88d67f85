"""Transports for the autopilot link, from pymavlink-style URLs (the I/O edge).

``udpin:HOST:PORT``
    Bind and listen; replies go to whoever sent the last datagram (the autopilot). This is
    how PX4 SITL and the mock are reached: they send to the port, we answer the source.
``udpout:HOST:PORT``
    Send to a fixed address from an ephemeral port; the far end learns us from our first
    datagram (the daemon sends a HEARTBEAT every second).
``tcp:HOST:PORT``
    Connect as a client (ArduPilot SITL serves TCP 5760 + 10 * instance); reconnects after
    the far end closes, every ``reconnect_s``.
``serial:DEVICE[:BAUD]`` or ``/dev/...[,BAUD]``
    Not built in: run a router (mavlink-router, MAVProxy) that exposes the serial port as
    UDP and connect to that; the URL is rejected with that advice.

A link delivers raw bytes to ``on_data(data)``: one call per datagram on UDP, arbitrary
chunks on TCP (``is_stream``). It owns its socket and never decodes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass

from bridge.errors import BridgeError, ConfigError

log = logging.getLogger(__name__)


class LinkError(BridgeError):
    """The link cannot be opened (address in use, unknown host...)."""


@dataclass(frozen=True)
class LinkSpec:
    kind: str  # "udpin" | "udpout" | "tcp"
    host: str
    port: int

    @property
    def is_stream(self) -> bool:
        return self.kind == "tcp"

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_url(url: str) -> LinkSpec:
    """Parse a pymavlink-style connection URL (see module docstring)."""
    text = url.strip()
    if text.startswith("/dev/") or text.startswith("serial:") or text.upper().startswith("COM"):
        raise ConfigError(
            "connect",
            url,
            "serial links are not built in",
            "expose the port as UDP with mavlink-router or MAVProxy and use udpin:HOST:PORT",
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


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self._link = link

    def datagram_received(self, data: bytes, addr: tuple[str | bytes, int]) -> None:
        self._link._received(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while the far end is not up yet: expected, not fatal.
        log.debug("udp error: %s", exc)


class UdpLink:
    """``udpin`` / ``udpout`` over one asyncio datagram endpoint."""

    is_stream = False

    def __init__(self, spec: LinkSpec, on_data: Callable[[bytes, tuple[str, int]], None]) -> None:
        self.spec = spec
        self._on_data = on_data
        self._transport: asyncio.DatagramTransport | None = None
        self.remote: tuple[str, int] | None = (
            (spec.host, spec.port) if spec.kind == "udpout" else None
        )
        self.local_port: int | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            if self.spec.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=(self.spec.host, self.spec.port)
                )
            else:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=("0.0.0.0", 0)
                )
        except OSError as exc:
            raise LinkError(f"cannot open {self.spec}: {exc.strerror or exc}") from exc
        self._transport = transport
        self.local_port = int(transport.get_extra_info("sockname")[1])

    def _received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.spec.kind == "udpin":
            self.remote = addr
        self._on_data(data, addr)

    def send(self, data: bytes) -> bool:
        """Send one datagram; False if no far end is known yet (udpin before any input)."""
        if self._transport is None or self.remote is None:
            return False
        self._transport.sendto(data, self.remote)
        return True

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class TcpLink:
    """``tcp`` client that reconnects; bytes from the stream go to ``on_data``."""

    is_stream = True

    def __init__(
        self,
        spec: LinkSpec,
        on_data: Callable[[bytes, tuple[str, int]], None],
        reconnect_s: float = 1.0,
    ) -> None:
        self.spec = spec
        self._on_data = on_data
        self._reconnect_s = reconnect_s
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None
        self.remote = (spec.host, spec.port)
        self.connected = asyncio.Event()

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
                while data := await reader.read(65536):
                    self._on_data(data, self.remote)
            except OSError as exc:
                log.debug("tcp read %s: %s", self.spec, exc)
            finally:
                self.connected.clear()
                self._writer = None
                writer.close()
            await asyncio.sleep(self._reconnect_s)

    def send(self, data: bytes) -> bool:
        if self._writer is None or self._writer.is_closing():
            return False
        self._writer.write(data)
        return True

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._writer is not None:
            self._writer.close()


def open_link(
    spec: LinkSpec, on_data: Callable[[bytes, tuple[str, int]], None]
) -> UdpLink | TcpLink:
    """The transport for ``spec`` (call ``await link.start()`` next)."""
    if spec.kind == "tcp":
        return TcpLink(spec, on_data)
    return UdpLink(spec, on_data)
