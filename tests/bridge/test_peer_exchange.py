"""The peer exchange over real UDP on loopback: reports wait in the socket until the
daemon's step drains them, and each keeps the time the kernel received it."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
import pytest

from bridge import peer_net
from bridge.cli import build_parser, config_from_args
from bridge.config import HostPort
from bridge.daemon import Daemon
from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.ranges import encode_report
from bridge.peer_net import PeerExchange

LAT, LON = 47.397742, 8.545594


class Heard:
    def __init__(self) -> None:
        self.peers: list[tuple[int, int, float]] = []  # sysid, time_boot_ms, age_s

    def __call__(self, msg: Any, age_s: float) -> None:
        self.peers.append((msg.get_srcSystem(), int(msg.time_boot_ms), age_s))


def _gpi(tx: PeerExchange, t_ms: int) -> None:
    class Fix:
        time_boot_ms, lat, lon, alt, relative_alt = (
            t_ms,
            int(LAT * 1e7),
            int(LON * 1e7),
            520_000,
            20_000,
        )
        vx = vy = vz = hdg = 0

    tx.send_position(Fix())


async def _pair(heard: Heard) -> tuple[PeerExchange, PeerExchange]:
    rx = PeerExchange(heard, HostPort("127.0.0.1", 0), ())
    await rx.start()
    assert rx.listen_port is not None
    tx = PeerExchange(Heard(), None, (HostPort("127.0.0.1", rx.listen_port),))
    await tx.start()
    tx.set_identity(7)
    return rx, tx


def _flying_at_target(
    time_boot_ms: int, extra: list[str] | None = None, clock: Any = None
) -> Daemon:
    """A daemon that has heard its autopilot (PX4) and one own fix at the target."""
    args = build_parser().parse_args(
        ["--connect", "udpin:127.0.0.1:0", "--target", f"{LAT},{LON}",
         "--peer-listen", "127.0.0.1:0", *(extra or [])]
    )  # fmt: skip
    d = Daemon(config_from_args(args), clock=clock)
    c = MavlinkCodec(1, 1)
    d.path.on_link_data(c.encode(c.mav.heartbeat_encode(2, 12, 157, 393216, 4)), ("127.0.0.1", 1))
    fix = c.mav.global_position_int_encode(
        time_boot_ms, int(LAT * 1e7), int(LON * 1e7), 520_000, 20_000, 0, 0, 0, 0
    )
    d.path.on_link_data(c.encode(fix), ("127.0.0.1", 1))
    assert d.path.frame is not None
    return d


def test_reports_wait_for_the_drain_and_keep_their_arrival_time() -> None:
    async def main() -> None:
        heard = Heard()
        rx, tx = await _pair(heard)
        try:
            for k in range(5):
                _gpi(tx, 1000 + 100 * k)
            await asyncio.sleep(0.3)  # the loop runs: nothing reads the socket meanwhile
            assert heard.peers == []
            assert rx.drain() == 5
            assert [(s, t) for s, t, _ in heard.peers] == [(7, 1000 + 100 * k) for k in range(5)]
            ages = [a for _, _, a in heard.peers]
            assert all(0.25 <= a <= 1.0 for a in ages), ages  # sent >= 0.3 s before the drain
            assert rx.drain() == 0 and len(heard.peers) == 5  # each read once
            _gpi(tx, 2000)
            for _ in range(200):  # loopback delivers within a few ms
                if rx.drain():
                    break
                await asyncio.sleep(0.005)
            assert heard.peers[-1][:2] == (7, 2000) and heard.peers[-1][2] < 0.25
        finally:
            await rx.close()
            await tx.close()

    asyncio.run(main())


def test_one_drain_reads_a_bounded_number_per_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(peer_net, "DRAIN_MAX", 3)

    async def main() -> None:
        heard = Heard()
        rx, tx = await _pair(heard)
        try:
            for k in range(5):
                _gpi(tx, 1000 + k)
            deadline = time.monotonic() + 5.0
            got = 0
            while got == 0 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
                got = rx.drain()
            assert got == 3  # a flood cannot hold the step
            assert rx.drain() == 2
            assert [t for _, t, _ in heard.peers] == [1000 + k for k in range(5)]
        finally:
            await rx.close()
            await tx.close()

    asyncio.run(main())


def test_a_report_read_late_is_carried_forward_from_its_arrival() -> None:
    """The daemon stamps a peer with when the kernel got its report, on the daemon clock:
    the guidance carries it forward from then (PeerTable.positions_ne_m), not from the
    later drain."""
    clock = [100.0]
    path = _flying_at_target(60_000, ["--time-scale", "10"], clock=lambda: clock[0]).path

    async def main() -> None:
        await path.exchange.start()
        port = path.exchange.listen_port
        assert port is not None
        tx = PeerExchange(Heard(), None, (HostPort("127.0.0.1", port),))
        await tx.start()
        tx.set_identity(9)
        try:
            _gpi(tx, 60_000)
            await asyncio.sleep(0.4)
            clock[0] = 104.0  # 0.4 s of wall time at 10x
            assert path.exchange.drain() == 1
        finally:
            await tx.close()
            await path.exchange.close()

    asyncio.run(main())
    (peer,) = path.peers.members()
    assert peer.sysid == 9
    heard_ago_s = 104.0 - peer.heard_at_s
    assert 3.5 <= heard_ago_s <= 10.0, heard_ago_s  # 0.4 s of wall = 4 s simulated
    np.testing.assert_allclose(peer.ne_m, [0.0, 0.0], atol=1e-6)


def test_a_far_peer_is_read_once_in_a_while_and_everything_else_always() -> None:
    """Of a far peer's position reports one in ``every`` is decoded, dropped by its header
    otherwise; a near peer's, and any other message of the far one, are all read."""
    clock = [0.0]
    heard, ranges = Heard(), []

    async def main() -> None:
        rx = PeerExchange(heard, HostPort("127.0.0.1", 0), (), on_range=ranges.append,
                          clock=lambda: clock[0])  # fmt: skip
        await rx.start()
        assert rx.listen_port is not None
        far, near = (
            PeerExchange(Heard(), None, (HostPort("127.0.0.1", rx.listen_port),)) for _ in range(2)
        )
        await far.start()
        await near.start()
        far.set_identity(7)
        near.set_identity(8)
        rx.read_far_peers({7}, 0.25)
        assert rx.far_peers == {7}
        try:
            for k in range(20):  # 1.25 s in steps of 1/16 s
                _gpi(far, 1000 + k)
                _gpi(near, 1000 + k)
                if k == 3:
                    far.send_message(lambda mav: encode_report(mav, 1, 42.0, 1.0, (0, 0, -20)))
                want, got = 3 if k == 3 else 2, 0
                deadline = time.monotonic() + 2.0
                while got < want and time.monotonic() < deadline:
                    got += rx.drain()
                    await asyncio.sleep(0)
                assert got == want
                clock[0] += 0.0625
        finally:
            for p in (rx, far, near):
                await p.close()
        assert rx.skipped == 15

    asyncio.run(main())
    by_sysid = {s: [t for sid, t, _ in heard.peers if sid == s] for s in (7, 8)}
    assert by_sysid[7] == [1000, 1004, 1008, 1012, 1016]  # at 0, 0.25, ... 1.0 s
    assert by_sysid[8] == list(range(1000, 1020))
    assert len(ranges) == 1  # never dropped: only position reports are


def test_the_daemon_reads_the_peers_beyond_the_laws_reach_less_often() -> None:
    """Each step names the peers farther than the law's reach plus what two missed
    reports could close (``ControlPath._read_far_peers``): here 58.8 + 15 m for a team
    of five about a 50 m circle; the others, and the two nearest, are read in full."""
    import pymap3d

    path = _flying_at_target(1000).path
    for sysid, north in ((11, 30.0), (12, 70.0), (13, 76.0), (14, 200.0)):
        lat, lon, _ = pymap3d.ned2geodetic(north, 0.0, 0.0, LAT, LON, 0.0)
        peer = MavlinkCodec(sysid, 191)
        report = peer.mav.global_position_int_encode(
            1000, int(lat * 1e7), int(lon * 1e7), 520_000, 20_000, 0, 0, 0, 0
        )
        (msg,) = MavlinkCodec(255, 0).parse_buffer(peer.encode(report))
        path.on_peer(msg)
    assert len(path.peers) == 4
    path._read_far_peers(path.now())
    assert path.exchange.far_peers == {13, 14}
