"""sitl.ports: ports chosen now and bound later by another process stay that process's.

A whole-suite run failed when a test took a peer port by binding port 0 and closing,
and that port was the base port another helper had chosen at random: the bridge that
bound second exited "Address already in use". Ports now come from below the kernel's
ephemeral range and are leased (a ``flock`` per port) until bound.
"""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from bridge.errors import BridgeError
from sitl import ports


def _lease_elsewhere(port_list: list[int]) -> bool:
    """Whether another process can lease these ports now."""
    code = f"from sitl.ports import lease; print(lease({port_list!r}))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, check=True
    )
    return out.stdout.strip() == "True"


def test_chosen_ports_are_below_the_ephemeral_range_distinct_and_leased() -> None:
    got = ports.free_udp_ports(20)
    assert len(set(got)) == 20
    assert all(ports.PORT_LOW <= p < ports.ephemeral_low() for p in got)
    # No socket bound to port 0 is given one of them meanwhile (the kernel's range).
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(200)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        assert not {s.getsockname()[1] for s in socks} & set(got)
    finally:
        for s in socks:
            s.close()
    # Another process of the project does not get them, nor a block that holds one.
    assert _lease_elsewhere(got[:1]) is False
    assert _lease_elsewhere([got[0] + 1, got[0]]) is False
    # ... and a bound port is never handed out.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        assert ports.reserve([s.getsockname()[1]]) is False


def test_a_block_is_free_and_leased_and_leases_end(monkeypatch: pytest.MonkeyPatch) -> None:
    base = ports.free_block(lambda b: [b, b + 40], 41)
    assert base >= ports.PORT_LOW and base + 41 < ports.ephemeral_low()
    assert _lease_elsewhere([base + 40]) is False
    # A lease lasts LEASE_S; the next choice of this process lets the old ones go.
    monkeypatch.setattr(ports, "LEASE_S", 0.0)
    ports.free_udp_ports(1)
    assert _lease_elsewhere([base, base + 40]) is True


def test_a_kernel_leaving_too_few_ports_below_its_range_is_named(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(ports, "ephemeral_low", lambda: 22000)
    with pytest.raises(BridgeError, match="ip_local_port_range"):
        ports.free_udp_ports(1)
