"""The impairment model of one link direction: pure, seeded, time passed in.

``submit(data, now_s)`` hands it a datagram as it arrives; ``due(now_s)`` returns, in
order, the datagrams whose delivery time has come; ``next_due_s()`` says when to ask
again. No sockets, no clock, no global state: a test drives it with a hand-advanced
clock.

Per datagram, in this order (every datagram consumes the same 12 uniform draws,
whatever the configuration, so two configurations with one seed see the same random
numbers: raising ``dup`` does not change which datagrams are lost):

1. Gilbert-Elliott state step (good->bad with ``burst_p_gb``, bad->good with
   ``burst_p_bg``), then loss with the state's probability, or, independently,
   random loss ``loss``. Lost: counted in ``dropped`` (and ``dropped_burst``), gone.
2. Corruption with ``corrupt``: one bit flipped, or one byte replaced by another value,
   at a position drawn uniformly from the allowed bytes (all, or those outside the
   MAVLink headers).
3. Delay ``delay_s`` +- jitter (uniform, or normal clipped to 3 sigma), clipped at 0.
   Datagrams leave in order of their delivery time (ties: arrival order), so jitter
   larger than the inter-arrival gap reorders them.
4. Duplication with ``dup``: a second copy with its own delay draw.
5. Explicit reorder with ``reorder`` (only if no datagram is held already): the datagram
   is held until the next submitted datagram has been delivered and leaves right after
   it, or at its own delivery time + ``reorder_max_s`` if none comes.

``reordered`` counts deliveries that come after a datagram submitted later (what a
receiver would see as out of order), whatever caused it.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import asdict, dataclass

from bridge.mavlink.codec import MAVLINK2_MAGIC, datagram_frames
from sitl.impair.config import ImpairConfig

DRAWS_PER_DATAGRAM = 12
HEADER_LEN = {MAVLINK2_MAGIC: 10, 0xFE: 6}


@dataclass
class Counters:
    """Datagram counts of one direction. After the queue drained,
    ``delivered == received - dropped + duplicated``."""

    received: int = 0
    dropped: int = 0
    dropped_burst: int = 0  # of ``dropped``: lost in the Gilbert-Elliott bad state
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    delivered: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def line(self) -> str:
        return " ".join(f"{k}={v}" for k, v in self.as_dict().items())


def allowed_positions(data: bytes, where: str) -> range | list[int]:
    """Byte indices corruption may touch: all, or (``payload``) those outside the headers."""
    frames = datagram_frames(data) if where == "payload" else None
    if frames is None:
        return range(len(data))
    out: list[int] = []
    start = 0
    for f in frames:
        out.extend(range(start + HEADER_LEN[f[0]], start + len(f)))
        start += len(f)
    return out


def corrupt_bytes(data: bytes, where: str, mode: str, u_pos: float, u_val: float) -> bytes:
    """``data`` with one byte changed: bit ``floor(8 u_val)`` flipped (``bit``), or the byte
    replaced by one of the 255 other values (``byte``), at allowed position
    ``floor(u_pos * count)``. Empty data is returned unchanged."""
    positions = allowed_positions(data, where)
    if not positions:
        return data
    i = positions[min(int(u_pos * len(positions)), len(positions) - 1)]
    out = bytearray(data)
    if mode == "bit":
        out[i] ^= 1 << min(int(u_val * 8), 7)
    else:
        out[i] ^= 1 + min(int(u_val * 255), 254)  # xor with 1..255: always a different value
    return bytes(out)


class Impairment:
    """One direction of an impaired link (see the module docstring for the model)."""

    def __init__(self, config: ImpairConfig, seed: int | str = 0) -> None:
        self.config = config
        self.counters = Counters()
        self._rng = random.Random(seed)
        self._bad = False
        self._heap: list[tuple[float, int, int, bytes]] = []  # (due_s, order, index, data)
        self._order = 0  # tie-break: push order, so equal times keep arrival order
        self._index = 0  # submit index of the next datagram
        self._max_delivered = -1
        # held for an explicit reorder: (index, data, release at the latest, s)
        self._held: tuple[int, bytes, float] | None = None
        self._held_behind: int | None = None  # index the held one waits for

    @property
    def bad_state(self) -> bool:
        """The Gilbert-Elliott state the last datagram saw."""
        return self._bad

    def pending(self) -> int:
        return len(self._heap) + (self._held is not None)

    def _delay_s(self, u1: float, u2: float) -> float:
        c = self.config
        if c.jitter_s == 0.0:
            return c.delay_s
        if c.jitter_dist == "uniform":
            d = c.delay_s + c.jitter_s * (2.0 * u1 - 1.0)
        else:  # Box-Muller from two draws, clipped to 3 sigma (fixed draw count)
            z = math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)
            d = c.delay_s + c.jitter_s * max(-3.0, min(3.0, z))
        return max(0.0, d)

    def _push(self, due_s: float, index: int, data: bytes) -> None:
        heapq.heappush(self._heap, (due_s, self._order, index, data))
        self._order += 1

    def submit(self, data: bytes, now_s: float) -> None:
        """A datagram arrives at ``now_s`` (seconds, any monotonic origin)."""
        c = self.config
        u = [self._rng.random() for _ in range(DRAWS_PER_DATAGRAM)]
        cnt = self.counters
        cnt.received += 1
        index = self._index
        self._index += 1
        if c.burst_p_gb > 0.0:
            self._bad = (u[0] >= c.burst_p_bg) if self._bad else (u[0] < c.burst_p_gb)
            state_loss = c.burst_loss_bad if self._bad else c.burst_loss_good
            if u[1] < state_loss:
                cnt.dropped += 1
                cnt.dropped_burst += 1
                return
        if u[2] < c.loss:
            cnt.dropped += 1
            return
        if u[3] < c.corrupt:
            changed = corrupt_bytes(data, c.corrupt_where, c.corrupt_mode, u[4], u[5])
            if changed != data:
                cnt.corrupted += 1
                data = changed
        due_s = now_s + self._delay_s(u[6], u[7])
        if u[8] < c.dup:
            cnt.duplicated += 1
            self._push(now_s + self._delay_s(u[9], u[10]), index, data)
        if self._held is not None and self._held_behind is None:
            self._held_behind = index  # the held one now waits for this datagram
        if u[11] < c.reorder and self._held is None:
            self._held = (index, data, due_s + c.reorder_max_s)
            return
        self._push(due_s, index, data)

    def next_due_s(self) -> float | None:
        """When ``due`` will next return something (None: nothing queued or held)."""
        times = []
        if self._heap:
            times.append(self._heap[0][0])
        if self._held is not None:
            times.append(self._held[2])
        return min(times) if times else None

    def due(self, now_s: float) -> list[bytes]:
        """The datagrams to deliver by ``now_s``, in delivery order."""
        out: list[bytes] = []
        while True:
            # a held datagram nothing overtook in time goes at its deadline
            held = self._held
            if (
                held is not None
                and now_s >= held[2]
                and (not self._heap or self._heap[0][0] > held[2])
            ):
                self._release_held(out)
                continue
            if not self._heap or self._heap[0][0] > now_s:
                break
            _, _, index, data = heapq.heappop(self._heap)
            self._deliver(index, data, out)
            if self._held is not None and index == self._held_behind:
                self._release_held(out)
        return out

    def _release_held(self, out: list[bytes]) -> None:
        assert self._held is not None
        index, data, _ = self._held
        self._held = None
        self._held_behind = None
        self._deliver(index, data, out)

    def _deliver(self, index: int, data: bytes, out: list[bytes]) -> None:
        if index < self._max_delivered:
            self.counters.reordered += 1
        self._max_delivered = max(self._max_delivered, index)
        self.counters.delivered += 1
        out.append(data)
