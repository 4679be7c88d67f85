"""The harness's ground-station links: what the autopilots stream, fed to the judge.

The mock and PX4 stream their GCS link by UDP to one port of the harness (every vehicle
to the same port); ArduPilot SITL serves a second TCP serial port per vehicle (SERIAL1),
which the harness connects to as a client. Either way each decoded HEARTBEAT and
GLOBAL_POSITION_INT goes to :meth:`bridge.teamview.FlightTracker.on_message`, which
keeps simulation time from ``time_boot_ms``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from bridge.mavlink.codec import MavlinkCodec
from bridge.teamview import TRACKED_MSGIDS, FlightTracker

log = logging.getLogger(__name__)

# The harness's own MAVLink identity on the GCS link (a ground station's usual id).
GCS_SYSID = 255
GCS_COMPID = 190


class GcsProtocol(asyncio.DatagramProtocol):
    """The UDP GCS port: decodes what the autopilots stream, feeds the tracker."""

    def __init__(self, tracker: FlightTracker) -> None:
        self.tracker = tracker
        self.codec = MavlinkCodec(GCS_SYSID, GCS_COMPID)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for msg in self.codec.parse_buffer(data, wanted=TRACKED_MSGIDS):
            self.tracker.on_message(msg)  # simulation time from time_boot_ms


async def tcp_feed(
    host: str, port: int, tracker: FlightTracker, retry_s: float = 0.5, heartbeat_s: float = 1.0
) -> None:
    """Connect to a TCP MAVLink port (retrying until it listens) and feed the tracker
    until cancelled; reconnect if the far end closes. Sends a GCS HEARTBEAT every
    ``heartbeat_s`` so that the autopilot sees a ground station on the link."""
    codec = MavlinkCodec(GCS_SYSID, GCS_COMPID, datagram=False)
    while True:
        try:
            reader, writer = await asyncio.open_connection(host, port)
        except OSError:
            await asyncio.sleep(retry_s)
            continue
        log.debug("judge connected to tcp:%s:%d", host, port)
        beat = asyncio.create_task(_heartbeats(writer, codec, heartbeat_s))
        try:
            while data := await reader.read(65536):
                for msg in codec.parse_buffer(data):
                    if msg.get_msgId() in TRACKED_MSGIDS:
                        tracker.on_message(msg)
        except OSError as exc:
            log.debug("judge tcp:%s:%d: %s", host, port, exc)
        finally:
            beat.cancel()
            with contextlib.suppress(asyncio.CancelledError, OSError):
                await beat
            writer.close()
        await asyncio.sleep(retry_s)


async def _heartbeats(writer: asyncio.StreamWriter, codec: MavlinkCodec, period_s: float) -> None:
    while True:
        writer.write(codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 4)))  # GCS, INVALID
        await writer.drain()
        await asyncio.sleep(period_s)
