"""The harness's TCP judge links (ArduPilot SERIAL1): a reader that fails ends the flight.

``sitl.gcs.tcp_feed`` reads one vehicle's GCS stream and feeds the judge and, for real
firmware, the range simulator. If a consumer raises, the reader task ends; the flight
must then stop with that cause as its reason, not fly on unjudged and unranged until
its duration. A real TCP server on loopback stands in for the autopilot.
"""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Any

import numpy as np

from bridge.frames import MissionFrame
from bridge.mavlink.codec import MavlinkCodec
from bridge.teamview import FlightTracker
from sitl.fly import _watch
from sitl.gcs import tcp_feed
from sitl.scenario import load_scenario
from sitl.supervisor import Supervisor


class Breaks:
    """A consumer that takes two messages, then raises on the third."""

    def __init__(self) -> None:
        self.seen = 0

    def on_message(self, msg: Any, time_s: float | None = None) -> None:
        self.seen += 1
        if self.seen == 3:
            raise RuntimeError("consumer bug")


async def _autopilot(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    codec = MavlinkCodec(1, 1, datagram=False)
    for _ in range(50):
        writer.write(codec.encode(codec.mav.heartbeat_encode(2, 12, 0, 0, 4)))
        await writer.drain()
        await asyncio.sleep(0.01)
    writer.close()


def test_a_judge_link_whose_reader_fails_ends_the_flight_with_the_cause(tmp_path: Path) -> None:
    scenario = load_scenario(None)
    frame = MissionFrame(47.3977, 8.5456, 488.0)
    tracker = FlightTracker(1, frame, np.zeros(2), scenario.mission_config(), 20.0, 0.0)
    consumer = Breaks()
    show = io.StringIO()

    async def flight() -> Any:
        server = await asyncio.start_server(_autopilot, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        feed = asyncio.create_task(tcp_feed("127.0.0.1", port, consumer), name="judge tcp")
        try:
            async with asyncio.timeout(10.0):
                return await _watch(
                    Supervisor(tmp_path), tracker, scenario, show, False, asyncio.Event(),
                    feeds=[feed],
                )  # fmt: skip
        finally:
            feed.cancel()
            await asyncio.gather(feed, return_exceptions=True)
            server.close()
            await server.wait_closed()

    outcome = asyncio.run(flight())
    assert consumer.seen == 3  # nothing was read after the failure
    assert outcome.criteria_held is False
    assert outcome.reason == "judge tcp failed: RuntimeError('consumer bug')"
    assert "judge tcp failed: RuntimeError('consumer bug')" in show.getvalue()
