"""Replay the recorded raw MAVLink of a flight log to a ground station.

Frames recorded with direction ``in`` (what the autopilots sent) are re-sent, byte for
byte, in log-time order, at the recorded pace divided by ``rate`` (rate 2 = twice as fast;
rate 0 = as fast as possible). A merged flight log replays every vehicle interleaved, so
the ground station sees the whole team.

Destinations, pymavlink style:

* ``udpout:HOST:PORT`` - send datagrams to HOST:PORT (a GCS listening there, e.g. QGC on
  14550 or ``mavproxy.py --master=udpin:0.0.0.0:14550``);
* ``udpin:HOST:PORT`` (or ``udp:``) - bind HOST:PORT, wait for the first datagram from a
  ground station, then send to whoever sent it.

The schedule is a pure function; :func:`replay` is the thin I/O edge that reads the clock.
"""

from __future__ import annotations

import base64
import binascii
import re
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from bridge.flightlog.errors import FlightLogError
from bridge.flightlog.reader import FlightLog, bad_message

_MAVLINK_TOPIC = re.compile(r"^/vehicle/(\d+)/mavlink$")


@dataclass(frozen=True)
class Frame:
    """One recorded MAVLink datagram: seconds since mission start, vehicle, bytes."""

    t_s: float
    sysid: int
    raw: bytes


def recorded_frames(log: FlightLog, direction: str = "in") -> list[Frame]:
    """Recorded raw MAVLink frames of ``direction`` ("in", "out"), in log-time order."""
    out: list[Frame] = []
    for m in log.messages:
        match = _MAVLINK_TOPIC.match(m.topic)
        if match is None:
            continue
        d = m.data
        if d.get("direction") != direction:
            continue
        try:
            raw = base64.b64decode(d["data_b64"], validate=True)
        except (KeyError, TypeError, binascii.Error) as exc:
            raise bad_message(m, exc) from exc
        out.append(Frame(log.t_s(m), int(match.group(1)), raw))
    return out


def schedule(frames: Sequence[Frame], rate: float) -> list[tuple[float, bytes]]:
    """(send offset in wall seconds after the first frame, bytes) for each frame."""
    if rate < 0:
        raise FlightLogError(f"rate={rate!r}: must be >= 0 (0 = as fast as possible)")
    if not frames:
        return []
    t0 = frames[0].t_s
    return [((f.t_s - t0) / rate if rate > 0 else 0.0, f.raw) for f in frames]


@dataclass(frozen=True)
class Destination:
    mode: str  # "udpout" or "udpin"
    host: str
    port: int


def parse_url(url: str) -> Destination:
    """``udpout:HOST:PORT`` / ``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (= udpin)."""
    match = re.fullmatch(r"(udpout|udpin|udp):(?://)?([^:]*):(\d+)", url.strip())
    if match is None:
        raise FlightLogError(
            f"--to {url!r}: not understood (use udpout:HOST:PORT or udpin:HOST:PORT)"
        )
    mode = "udpin" if match.group(1) == "udp" else match.group(1)
    port = int(match.group(3))
    if not 0 <= port <= 65535:
        raise FlightLogError(f"--to {url!r}: port {port} out of range")
    return Destination(mode, match.group(2) or "0.0.0.0", port)


def replay(
    frames: Sequence[Frame],
    url: str,
    rate: float = 1.0,
    *,
    wait_peer_s: float = 30.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Send ``frames`` to ``url`` at recorded pace / ``rate``; returns frames sent."""
    plan = schedule(frames, rate)
    dest = parse_url(url)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        if dest.mode == "udpin":
            sock.bind((dest.host, dest.port))
            sock.settimeout(wait_peer_s)
            try:
                _, peer = sock.recvfrom(65535)
            except TimeoutError:
                raise FlightLogError(
                    f"no ground station sent to {dest.host}:{dest.port} within {wait_peer_s:g} s"
                ) from None
        else:
            peer = (dest.host, dest.port)
        start = clock()
        for offset_s, raw in plan:
            delay = start + offset_s - clock()
            if delay > 0:
                sleep(delay)
            sock.sendto(raw, peer)
    return len(plan)
