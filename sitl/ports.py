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
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import random
import socket
from collections.abc import Callable

from bridge.errors import BridgeError
from mock_autopilot.config import local_port_offset
from sitl.firmware import ardupilot_ports
from sitl.plan import PEER_PORT_OFFSET, Ports

PX4_LOCK = "/tmp/px4_lock-{}"
# Instance numbers tried for real firmware: PX4 gives instance I the system id I + 1
# before our script overrides it, so stay below 250; ArduPilot's ports must stay < 65536.
MAX_INSTANCE = 240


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
    rng = rng or random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 60000 - PEER_PORT_OFFSET - 3 * n, 100)
        wanted = autopilot_ports(base, n)
        # n unicast peer ports and the broadcast one above them (sitl.plan)
        wanted += list(range(base + PEER_PORT_OFFSET, base + PEER_PORT_OFFSET + n + 1))
        if all(port_free(p) for p in wanted):
            return Ports(base=base, gcs=gcs_port, peer_base=base + PEER_PORT_OFFSET)
    raise BridgeError("no free block of UDP ports found on 127.0.0.1")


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
