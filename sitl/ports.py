"""Free ports and firmware instance numbers for one flight (the harness's I/O edge).

Two flights on one machine (two test workers, two users) must never collide, so every
port a flight uses, and every instance number a real SITL derives its own resources
from, is checked free before the flight is planned:

- the mock: offboard ports base+i, its local ports base+40+i (base+250+i above 40);
- PX4: per vehicle a triple (base+3i: the bridge's port, +1: PX4's onboard-link port,
  +2: PX4's GCS-link port), and an instance number whose lock file ``/tmp/px4_lock-I``
  no running PX4 holds (PX4 refuses to start a second server on one instance; checked
  against a running PX4 SIH);
- ArduPilot: instance numbers whose TCP ports 5760 + 10 I .. 5763 + 10 I are free;
- every flight: the bridges' peer ports, ``PEER_PORT_OFFSET`` above the base.

"Checked free" alone is not enough: a port is chosen now and bound later, by another
process, and in between it is free for anyone. Two rules close that gap:

- Ports are chosen between ``PORT_LOW`` and the bottom of the kernel's ephemeral range
  (``/proc/sys/net/ipv4/ip_local_port_range``). Every socket bound to port 0, of any
  process, gets its port from that range, so none can be given a chosen port. (A peer
  port a test had taken by binding port 0 and closing was the base port another had
  chosen at random; the bridge that bound second exited "Address already in use".)
- Every chosen port is leased: this process holds an exclusive ``flock`` on a file named
  after it (``leases_dir()``) for ``LEASE_S``, or until it exits; another process of
  this project skips a leased port. The lease covers the time from the choice to the
  bind; after that the bind itself keeps the port.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import random
import socket
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path

from bridge.errors import BridgeError
from mock_autopilot.config import local_port_offset
from sitl.firmware import ardupilot_ports
from sitl.plan import PEER_PORT_OFFSET, Ports

PX4_LOCK = "/tmp/px4_lock-{}"
# Instance numbers tried for real firmware: PX4 gives instance I the system id I + 1
# before our script overrides it, so stay below 250; ArduPilot's ports must stay < 65536.
MAX_INSTANCE = 240


PORT_LOW = 20000
#: How long a chosen port stays leased (s): ample for the processes it is for to start.
LEASE_S = 30.0
_EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_held: deque[tuple[float, int]] = deque()  # (leased at, fd) of this process's leases


def ephemeral_low() -> int:
    """The lowest port the kernel gives a socket bound to port 0 (Linux's default 32768
    where the file cannot be read)."""
    try:
        return int(_EPHEMERAL_RANGE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def port_high() -> int:
    """The first port above those this module chooses from."""
    high = ephemeral_low()
    if high - PORT_LOW < 4000:
        raise BridgeError(
            f"the kernel's ephemeral ports start at {high}: fewer than 4000 ports above "
            f"{PORT_LOW} are left to choose from; raise the low end of "
            f"{_EPHEMERAL_RANGE} (sysctl net.ipv4.ip_local_port_range)"
        )
    return high


def leases_dir() -> Path:
    d = Path(tempfile.gettempdir()) / f"nf-port-leases-{os.getuid()}"
    d.mkdir(mode=0o700, exist_ok=True)
    return d


def _expire(now: float) -> None:
    while _held and _held[0][0] <= now - LEASE_S:
        os.close(_held.popleft()[1])


def lease(ports: Iterable[int]) -> bool:
    """Lease every one of ``ports`` for this process, or none (False: one is leased by
    another process)."""
    now = time.monotonic()
    _expire(now)
    d = leases_dir()
    taken: list[int] = []
    for p in ports:
        fd = os.open(d / str(p), os.O_CREAT | os.O_RDWR, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            for t in taken:
                os.close(t)
            return False
        taken.append(fd)
    _held.extend((now, fd) for fd in taken)
    return True


def reserve(ports: list[int]) -> bool:
    """Lease ``ports`` and check that each can be bound now (UDP): True if all of them
    are this process's to hand out."""
    if not lease(ports):
        return False
    return all(port_free(p) for p in ports)


def free_udp_ports(count: int, rng: random.Random | None = None) -> list[int]:
    """``count`` distinct UDP ports on loopback, free and leased (see the module's text):
    for processes to bind later."""
    rng = rng or random.Random()
    high = port_high()
    out: list[int] = []
    for _ in range(200 * count):
        p = rng.randrange(PORT_LOW, high)
        if p not in out and reserve([p]):
            out.append(p)
            if len(out) == count:
                return out
    raise BridgeError(f"no {count} free UDP ports found on 127.0.0.1 in {PORT_LOW}..{high - 1}")


def free_block(ports_at: Callable[[int], list[int]], span: int, step: int = 1,
               rng: random.Random | None = None) -> int:  # fmt: skip
    """A base port b, b + ``span`` below the ephemeral range, whose ``ports_at(b)`` are
    all free and now leased."""
    rng = rng or random.Random()
    high = port_high()
    for _ in range(200):
        base = rng.randrange(PORT_LOW, high - span, step)
        if reserve(ports_at(base)):
            return base
    raise BridgeError(f"no free block of UDP ports found on 127.0.0.1 in {PORT_LOW}..{high - 1}")


def port_free(port: int, kind: int = socket.SOCK_DGRAM) -> bool:
    """True if ``port`` can be bound on 127.0.0.1 (UDP by default, or SOCK_STREAM)."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def mock_ports(base: int, n: int) -> list[int]:
    offset = local_port_offset(n)
    return [*range(base, base + n), *range(base + offset, base + offset + n)]


def px4_ports(base: int, n: int) -> list[int]:
    return list(range(base, base + 3 * n))


def px4_offboard_ports(base: int, n: int) -> list[int]:
    """The bridges' ports (PX4 instance i sends its onboard link there)."""
    return [base + 3 * i for i in range(n)]


def find_ports(
    n: int,
    gcs_port: int,
    rng: random.Random | None = None,
    autopilot_ports: Callable[[int, int], list[int]] = mock_ports,
) -> Ports:
    """A base port whose autopilot and peer ranges are all free on loopback."""

    def wanted(base: int) -> list[int]:
        # n unicast peer ports and the broadcast one above them (sitl.plan)
        peers = range(base + PEER_PORT_OFFSET, base + PEER_PORT_OFFSET + n + 1)
        return [*autopilot_ports(base, n), *peers]

    base = free_block(wanted, PEER_PORT_OFFSET + 3 * n + 1, step=100, rng=rng)
    return Ports(base=base, gcs=gcs_port, peer_base=base + PEER_PORT_OFFSET)


def px4_instance_free(instance: int) -> bool:
    """True if no PX4 holds instance ``instance``'s lock file. PX4 takes a POSIX record
    lock on it (fcntl F_SETLK, as ``lockf`` does), which only another process can see."""
    path = PX4_LOCK.format(instance)
    if not os.path.exists(path):
        return True
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    else:
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return True
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)


def ardupilot_instance_free(instance: int) -> bool:
    serial0, _ = ardupilot_ports(instance)
    return all(port_free(p, socket.SOCK_STREAM) for p in range(serial0, serial0 + 4))


def find_instances(sim: str, n: int, rng: random.Random | None = None) -> list[int]:
    """``n`` consecutive free instance numbers for ``sim`` ("px4" | "ardupilot")."""
    rng = rng or random.Random()
    free = px4_instance_free if sim == "px4" else ardupilot_instance_free
    for _ in range(200):
        first = rng.randrange(0, MAX_INSTANCE - n)
        block = list(range(first, first + n))
        if all(free(i) for i in block):
            return block
    raise BridgeError(f"no {n} free {sim} SITL instance numbers found (all in use?)")
