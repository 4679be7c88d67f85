"""Command sender over real UDP against a pymavlink peer that misbehaves on purpose."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from bridge.mavlink.codec import MavlinkCodec
from bridge.mavlink.commands import CommandError, CommandSender
from bridge.mavlink.dispatch import Dispatcher
from bridge.mavlink.link import UdpLink, parse_url


class FakeAutopilot(asyncio.DatagramProtocol):
    """Answers COMMAND_LONG with a scripted list of results (None = drop, no ACK)."""

    def __init__(self, script: list[int | None], then: int | None = 0) -> None:
        self.script = list(script)
        self.then = then
        self.codec = MavlinkCodec(1, 1)
        self.seen: list[int] = []  # confirmation field of every command received
        self.transport: Any = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for msg in self.codec.parse_buffer(data):
            if msg.get_type() != "COMMAND_LONG":
                continue
            self.seen.append(int(msg.confirmation))
            result = self.script.pop(0) if self.script else self.then
            if result is None:
                continue
            results = [5, 0] if result == -1 else [result]  # -1: IN_PROGRESS then ACCEPTED
            for r in results:
                ack = self.codec.mav.command_ack_encode(msg.command, r)
                self.transport.sendto(self.codec.encode(ack), addr)


async def rig(
    script: list[int | None], then: int | None = 0
) -> tuple[FakeAutopilot, CommandSender, UdpLink, Dispatcher]:
    loop = asyncio.get_running_loop()
    fake = FakeAutopilot(script, then)
    transport, _ = await loop.create_datagram_endpoint(lambda: fake, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    d = Dispatcher("test")
    rx = MavlinkCodec(255, 0)
    link = UdpLink(
        parse_url(f"udpout:127.0.0.1:{port}"),
        # As the bridge reads its link: only what the dispatcher waits for is decoded.
        lambda data, _a: [d.dispatch(m) for m in rx.parse_buffer(data, wanted=d.wanted)],
    )
    await link.start()
    tx = MavlinkCodec(1, 191)
    sender = CommandSender(
        d, lambda m: link.send(tx.encode(m)), tx.mav, 1, 1, ack_timeout_s=0.2, attempts=3
    )
    return fake, sender, link, d


def test_ack_lost_twice_then_accepted() -> None:
    async def go() -> None:
        fake, sender, link, d = await rig([None, None, 0])
        assert await sender.send_command(400, (1,), label="arm") == 0
        assert fake.seen == [0, 1, 2]  # confirmation counts up on retransmission
        assert d._waiters == [] and d._queues == []  # every expect cleaned up
        await link.close()

    asyncio.run(go())


def test_refusal_carries_the_result_name() -> None:
    async def go() -> None:
        _fake, sender, link, _ = await rig([2])
        with pytest.raises(CommandError) as e:
            await sender.send_command(400, (1,), label="arm", check=True)
        assert e.value.result == 2 and "DENIED" in str(e.value) and "arm" in str(e.value)
        await link.close()

    asyncio.run(go())


def test_never_acknowledged() -> None:
    async def go() -> None:
        fake, sender, link, d = await rig([], then=None)
        assert await sender.send_command(176, (1, 6), label="mode") is None
        with pytest.raises(CommandError, match="no COMMAND_ACK after 3"):
            await sender.send_command(176, (1, 6), label="mode", check=True)
        assert len(fake.seen) == 6 and d._waiters == [] and d._queues == []
        await link.close()

    asyncio.run(go())


def test_in_progress_waits_for_the_final_result() -> None:
    async def go() -> None:
        fake, sender, link, _ = await rig([-1])
        assert await sender.send_command(22, (0, 0, 0, 0, 0, 0, 10), label="takeoff") == 0
        assert fake.seen == [0]
        await link.close()

    asyncio.run(go())


def test_the_dispatcher_wants_what_is_registered_or_awaited_and_nothing_else() -> None:
    d = Dispatcher("test")
    assert d.wanted == frozenset()
    d.on("HEARTBEAT", lambda m: None)
    d.on("GLOBAL_POSITION_INT", lambda m: None)
    assert d.wanted == {0, 33}
    with d.subscribe("COMMAND_ACK", lambda m: True):
        assert d.wanted == {0, 33, 77}
    assert d.wanted == {0, 33}  # the subscription ended: COMMAND_ACK is skipped again

    async def go() -> None:
        task = asyncio.ensure_future(d.expect("SYSTEM_TIME", lambda m: True, 0.05))
        await asyncio.sleep(0)
        assert d.wanted == {0, 33, 2}
        with pytest.raises(TimeoutError):
            await task
        assert d.wanted == {0, 33}

    asyncio.run(go())
    with pytest.raises(KeyError, match="HEARTBEET"):
        d.on("HEARTBEET", lambda m: None)  # a typo would filter the message out unseen
