"""The mock's sockets are drained on every wake-up, so commands never queue behind
telemetry: a backlog in the kernel is read in one loop iteration, not one per iteration."""

from __future__ import annotations

import asyncio
import socket

from mock_helpers import free_base_port

from bridge.mavlink.codec import MavlinkCodec
from mock_autopilot.config import MockConfig
from mock_autopilot.server import MockServer


def test_a_backlog_of_setpoints_is_read_in_one_iteration() -> None:
    async def scenario() -> tuple[int, int]:
        base = free_base_port(1)
        server = MockServer(MockConfig(base_port=base, gcs_port=0, bind_host="127.0.0.1"))
        await server.open()
        try:
            client = MavlinkCodec(255, 190)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                for k in range(200):  # queued in the kernel while the loop is not running
                    sp = client.mav.set_position_target_local_ned_encode(
                        k, 1, 1, 1, 3527, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0
                    )
                    sock.sendto(client.encode(sp), ("127.0.0.1", base + 40))
                before = server.vehicles[0].counters.setpoints
                await asyncio.sleep(0)  # one pass of the event loop: one readiness callback
                await asyncio.sleep(0)
                return before, server.vehicles[0].counters.setpoints
            finally:
                sock.close()
        finally:
            server.close()

    before, after = asyncio.run(scenario())
    assert before == 0
    assert after == 200  # asyncio's datagram transport would have read 1 or 2
