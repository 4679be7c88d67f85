"""Transports over real sockets on 127.0.0.1: udpin replies to the sender; tcp reconnects."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import sys
import time

import pytest

from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.link import SerialLink, TcpLink, UdpLink, parse_url


def heartbeat(codec: MavlinkCodec) -> bytes:
    return codec.encode(codec.mav.heartbeat_encode(2, 12, 0, 0, 4))


def test_udpin_answers_whoever_spoke_last() -> None:
    async def go() -> None:
        got: list[bytes] = []
        link = UdpLink(parse_url("udpin:127.0.0.1:0"), lambda d, _a: got.append(d))
        await link.start()
        assert not link.send(b"x")  # nobody has spoken yet
        loop = asyncio.get_running_loop()
        replies: asyncio.Queue[bytes] = asyncio.Queue()

        class Peer(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: object) -> None:
                replies.put_nowait(data)

        t, _ = await loop.create_datagram_endpoint(Peer, local_addr=("127.0.0.1", 0))
        t.sendto(heartbeat(MavlinkCodec(1, 1)), ("127.0.0.1", link.local_port))
        while not got:
            await asyncio.sleep(0.01)
        assert link.send(b"reply")
        async with asyncio.timeout(2):
            assert await replies.get() == b"reply"
        # Past its deadline a datagram is not sent, and counted; before it, it is.
        assert not link.send(b"late", not_after_s=time.monotonic() - 1.0)
        assert link.late_drops == 1
        assert link.send(b"in time", not_after_s=time.monotonic() + 60.0)
        async with asyncio.timeout(2):
            assert await replies.get() == b"in time"
        t.close()
        await link.close()

    asyncio.run(go())


def test_locked_udpin_ignores_and_counts_other_senders() -> None:
    async def go() -> None:
        got: list[tuple[str, int]] = []
        link = UdpLink(parse_url("udpin:127.0.0.1:0"), lambda _d, a: got.append(a))
        await link.start()
        loop = asyncio.get_running_loop()
        replies: dict[str, list[bytes]] = {"autopilot": [], "intruder": []}

        def peer(name: str) -> type[asyncio.DatagramProtocol]:
            class Peer(asyncio.DatagramProtocol):
                def datagram_received(self, data: bytes, addr: object) -> None:
                    replies[name].append(data)

            return Peer

        ap, _ = await loop.create_datagram_endpoint(peer("autopilot"), local_addr=("127.0.0.1", 0))
        bad, _ = await loop.create_datagram_endpoint(peer("intruder"), local_addr=("127.0.0.1", 0))
        dest = ("127.0.0.1", link.local_port)
        ap.sendto(heartbeat(MavlinkCodec(1, 1)), dest)
        async with asyncio.timeout(2):
            while not got:
                await asyncio.sleep(0.01)
        link.lock(got[0])
        for _ in range(3):
            bad.sendto(heartbeat(MavlinkCodec(1, 1)), dest)
        async with asyncio.timeout(2):
            while link.foreign_datagrams < 3:
                await asyncio.sleep(0.01)
        assert link.send(b"reply") and len(got) == 1
        async with asyncio.timeout(2):
            while not replies["autopilot"]:
                await asyncio.sleep(0.01)
        assert replies["intruder"] == []
        for t in (ap, bad):
            t.close()
        await link.close()

    asyncio.run(go())


def test_tcp_reconnects_after_the_server_drops_it() -> None:
    async def go() -> None:
        connections = 0
        codec = MavlinkCodec(1, 1, datagram=False)

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            nonlocal connections
            connections += 1
            data = heartbeat(codec)
            writer.write(data[:5])  # a frame split across reads
            await writer.drain()
            await asyncio.sleep(0.05)
            writer.write(data[5:])
            await writer.drain()
            if connections == 1:
                writer.close()  # drop the first client
                return
            await reader.read(100)

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        rx = MavlinkCodec(255, 0, datagram=False)
        msgs: list[str] = []
        link = TcpLink(
            parse_url(f"tcp:127.0.0.1:{port}"),
            lambda d, _a: msgs.extend(m.get_type() for m in rx.parse_buffer(d)),
            reconnect_s=0.05,
        )
        await link.start()
        for _ in range(200):
            if connections >= 2 and len(msgs) >= 2:
                break
            await asyncio.sleep(0.02)
        assert connections >= 2 and msgs[:2] == ["HEARTBEAT", "HEARTBEAT"]
        await link.close()
        server.close()
        await server.wait_closed()

    asyncio.run(go())


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX serial only")
def test_serial_over_a_pty() -> None:
    """A pseudo-terminal stands in for a USB/radio serial port."""

    async def go() -> None:
        master, slave = os.openpty()
        os.set_blocking(master, False)
        name = os.ttyname(slave)
        rx = MavlinkCodec(255, 0, datagram=False)
        msgs: list[str] = []
        link = SerialLink(
            parse_url(f"{name},115200"),
            lambda d, _a: msgs.extend(m.get_type() for m in rx.parse_buffer(d)),
        )
        await link.start()
        data = heartbeat(MavlinkCodec(1, 1))
        os.write(master, data[:7])  # a frame split across reads
        await asyncio.sleep(0.02)
        os.write(master, data[7:])
        for _ in range(100):
            if msgs:
                break
            await asyncio.sleep(0.01)
        assert msgs == ["HEARTBEAT"]
        assert link.send(b"\xfdhello")
        got = b""
        for _ in range(100):
            with contextlib.suppress(BlockingIOError):
                got += os.read(master, 100)
            if got:
                break
            await asyncio.sleep(0.01)
        assert got == b"\xfdhello"
        await link.close()
        os.close(master)
        os.close(slave)

    asyncio.run(go())


def test_udp_backlog_is_read_in_one_pass_then_one_batch_call() -> None:
    """Datagrams queued while the loop was busy (a stall) are all read, in order, before
    the daemon acts: one batch callback after them, not one action per datagram."""

    async def go() -> tuple[list[int], list[tuple[int, int]], int]:
        got: list[int] = []
        batches: list[tuple[int, int]] = []
        link = UdpLink(
            parse_url("udpin:127.0.0.1:0"),
            lambda d, _a: got.append(int.from_bytes(d[:4], "big")),
            lambda dropped: batches.append((len(got), dropped)),
        )
        await link.start()
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for k in range(300):  # queued in the kernel: the loop does not run meanwhile
                sender.sendto(k.to_bytes(4, "big") + bytes(40), ("127.0.0.1", link.local_port))
            await asyncio.sleep(0)  # one pass: one readiness callback
            await asyncio.sleep(0)
            return got, batches, link.drains
        finally:
            sender.close()
            await link.close()

    got, batches, drains = asyncio.run(go())
    assert got == list(range(300))
    assert batches == [(300, 0)]  # asyncio's datagram transport reads one per pass
    assert drains == 1


@pytest.mark.skipif(sys.platform != "linux", reason="SO_MEMINFO is Linux's")
def test_udp_datagrams_the_kernel_dropped_are_counted() -> None:
    """A stall long enough to fill the receive buffer loses the newest datagrams; the
    link says how many, so the daemon knows its backlog is not the whole story."""
    sent = 30000

    async def go() -> tuple[int, int, list[int]]:
        got: list[int] = []
        drops: list[int] = []
        link = UdpLink(parse_url("udpin:127.0.0.1:0"), lambda _d, _a: got.append(1), drops.append)
        await link.start()
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for _ in range(sent):
                sender.sendto(bytes(60), ("127.0.0.1", link.local_port))
            await asyncio.sleep(0)  # the first wake-up reads a part and counts the drops
            await asyncio.sleep(0)
            first = list(drops)
            async with asyncio.timeout(5):
                while link.drains == 0:
                    await asyncio.sleep(0)
            assert first and first[0] == link.dropped  # known at once, not later
            return len(got), link.dropped, drops
        finally:
            sender.close()
            await link.close()

    received, dropped, drops = asyncio.run(go())
    assert dropped > 0
    assert received + dropped == sent
    assert sum(drops) == dropped


def test_the_serial_tests_relay_splits_a_stream_cut_anywhere() -> None:
    """The pty relay of the serial flight test (bridge_fleet.split_stream) must give whole
    frames whatever the read cut, after bytes that are no frame (a pty echoes until the
    bridge sets raw mode): a read ending one or two bytes into the first frame once raised
    IndexError in the relay's thread, and the serial flight then timed out."""
    from bridge_fleet import split_stream

    codec = MavlinkCodec(1, 1)
    frames = [codec.encode(codec.mav.heartbeat_encode(2, 12, 0, k, 4)) for k in range(5)]
    stream = bytes(range(11)) + b"".join(frames)

    class Holder:
        _pending = b""

    for cut in range(1, len(stream)):
        h = Holder()
        got = split_stream(stream[:cut], h) + split_stream(stream[cut:], h)  # type: ignore[arg-type]
        assert got == frames, cut
