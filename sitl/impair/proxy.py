"""The asyncio UDP shell around two :class:`~sitl.impair.model.Impairment` directions.

Topology (one proxy per link)::

    far side A  --up-->   [listen socket L] -> impair up   -> [socket U] -->  --to T
    far side A  <--down-- [listen socket L] <- impair down <- [socket U] <--  T

- Every datagram arriving on L (from any source) goes up to T, sent from U (an
  OS-assigned port, or ``upstream_bind``).
- The far side A is the source of the first datagram on L, like a ``udpin`` link:
  datagrams from T to U go down to A, sent from L, so A sees replies from the address it
  sends to. Down datagrams before A is known cannot be routed and are counted in
  ``unroutable``; datagrams on U from anyone but T are counted in ``foreign`` and
  dropped. A is kept for the proxy's life (a later sender cannot take the return path
  over); restart the proxy if the far side moves.
- Time is the event loop's clock (wall, monotonic); delays are wall seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass

from bridge.errors import BridgeError
from sitl.impair.config import ImpairConfig
from sitl.impair.model import Counters, Impairment

log = logging.getLogger(__name__)

Addr = tuple[str, int]


def resolve(host: str, port: int) -> Addr:
    """An IPv4 (address, port) for ``host``."""
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise BridgeError(f"cannot resolve {host}: {exc}") from None
    ip, p = info[0][4][:2]
    return str(ip), int(p)


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, on_data: Callable[[bytes, Addr], None]) -> None:
        self._on_data = on_data

    def datagram_received(self, data: bytes, addr: tuple[str | bytes, int]) -> None:
        self._on_data(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        # e.g. ECONNREFUSED from an ICMP port-unreachable: the far end is not up yet
        log.debug("impair proxy udp: %s", exc)


@dataclass
class _Direction:
    impairment: Impairment
    wake: asyncio.Event


class ImpairProxy:
    """A bidirectional impairing UDP proxy. ``await bind(...)``, then ``serve(stop)``;
    ``close()`` releases the sockets. ``counters`` has ``up`` and ``down``."""

    def __init__(self) -> None:
        self.listen_addr: Addr = ("", 0)
        self.upstream_addr: Addr = ("", 0)
        self.to: Addr = ("", 0)
        self.far_side: Addr | None = None
        self.unroutable = 0
        self.foreign = 0
        self._l: asyncio.DatagramTransport | None = None
        self._u: asyncio.DatagramTransport | None = None
        self._dirs: dict[str, _Direction] = {}

    @classmethod
    async def bind(
        cls,
        listen: Addr,
        to: Addr,
        up: ImpairConfig,
        down: ImpairConfig,
        seed: int | str = 0,
        upstream_bind: Addr = ("0.0.0.0", 0),
    ) -> ImpairProxy:
        """Bind L on ``listen`` and U on ``upstream_bind``; seeds ``f"{seed}/up"``, ``/down``."""
        self = cls()
        self.to = resolve(*to)
        self._dirs = {
            "up": _Direction(Impairment(up, f"{seed}/up"), asyncio.Event()),
            "down": _Direction(Impairment(down, f"{seed}/down"), asyncio.Event()),
        }
        loop = asyncio.get_running_loop()
        try:
            self._l, _ = await loop.create_datagram_endpoint(
                lambda: _Proto(self._from_far_side), local_addr=listen
            )
            self._u, _ = await loop.create_datagram_endpoint(
                lambda: _Proto(self._from_upstream), local_addr=upstream_bind
            )
        except OSError as exc:
            self.close()
            raise BridgeError(f"cannot bind {listen[0]}:{listen[1]}: {exc}") from None
        self.listen_addr = self._l.get_extra_info("sockname")[:2]
        self.upstream_addr = self._u.get_extra_info("sockname")[:2]
        return self

    @property
    def counters(self) -> dict[str, Counters]:
        return {name: d.impairment.counters for name, d in self._dirs.items()}

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    def _from_far_side(self, data: bytes, addr: Addr) -> None:
        if self.far_side is None:
            self.far_side = addr
            log.info("far side is %s:%d (first datagram)", *addr)
        d = self._dirs["up"]
        d.impairment.submit(data, self._now())
        d.wake.set()

    def _from_upstream(self, data: bytes, addr: Addr) -> None:
        if addr != self.to:
            self.foreign += 1
            return
        if self.far_side is None:
            self.unroutable += 1
            return
        d = self._dirs["down"]
        d.impairment.submit(data, self._now())
        d.wake.set()

    def _send(self, name: str, data: bytes) -> None:
        if name == "up":
            if self._u is not None:
                self._u.sendto(data, self.to)
        elif self._l is not None and self.far_side is not None:
            self._l.sendto(data, self.far_side)

    async def _pump(self, name: str, stop: asyncio.Event) -> None:
        d = self._dirs[name]
        while True:
            now = self._now()
            for data in d.impairment.due(now):
                self._send(name, data)
            nxt = d.impairment.next_due_s()
            d.wake.clear()  # no await since due(): no submit can slip in between
            if stop.is_set():  # checked after the clear: serve() sets wake after stop
                return
            timeout = None if nxt is None else max(0.0, nxt - now)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout):
                    await d.wake.wait()

    async def serve(self, stop: asyncio.Event) -> None:
        """Forward both ways until ``stop`` is set; the pumps see it and return.

        They are woken rather than cancelled: a loop that misses its cancellation runs
        on and the process outlives its signal. On Python 3.11 ``asyncio.wait_for``
        drops a cancellation that arrives as the awaited event fires (shown with a
        ten-line loop; the project now bans it in ruff's config), which is how a bridge
        once hung on SIGINT and, likely, how one CI run saw this proxy alive 5 s after
        SIGTERM.
        """
        async with asyncio.TaskGroup() as tg:
            for n in self._dirs:
                tg.create_task(self._pump(n, stop), name=f"impair-{n}")
            await stop.wait()
            for d in self._dirs.values():
                d.wake.set()

    def close(self) -> None:
        for t in (self._l, self._u):
            if t is not None:
                t.close()
        self._l = self._u = None

    def stats_line(self) -> str:
        parts = [
            f"{name}: {d.impairment.counters.line()} pending={d.impairment.pending()}"
            for name, d in self._dirs.items()
        ]
        return "; ".join(parts) + f"; unroutable={self.unroutable} foreign={self.foreign}"
