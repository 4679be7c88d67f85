"""The shared per-peer codec (bridge/mavlink/codec.py) and autopilot helpers."""

from __future__ import annotations

import math
import time

from mock_helpers import CoreSim

from bridge.mavlink.autopilots import AUTOPILOTS, is_armed
from bridge.mavlink.codec import MavlinkCodec, is_mavlink2
from bridge.mavlink.signing import LinkSigning


def test_round_trip_sequence_numbers_and_multi_frame_datagrams() -> None:
    a, b = MavlinkCodec(7, 1), MavlinkCodec(255, 190)
    frames = [a.encode(a.mav.heartbeat_encode(2, 12, 129, 393216, 4, 3)) for _ in range(3)]
    msgs = b.parse_buffer(b"".join(frames))
    assert [m.get_seq() for m in msgs] == [0, 1, 2]
    assert all(is_mavlink2(m) and m.get_srcSystem() == 7 for m in msgs)
    assert is_armed(msgs[0].base_mode)
    assert AUTOPILOTS["px4"].heartbeat_mode(msgs[0]) == "OFFBOARD"


def test_partial_frame_does_not_swallow_the_next_datagram() -> None:
    a, b = MavlinkCodec(7, 1), MavlinkCodec(255, 190)
    good = a.encode(a.mav.heartbeat_encode(2, 12, 0, 0, 3, 3))
    assert len(b.parse_buffer(good + good[:6])) == 1  # trailing partial frame dropped
    assert len(b.parse_buffer(good)) == 1  # ...so the next datagram decodes
    stream = MavlinkCodec(255, 190, datagram=False)  # byte streams keep partial frames
    assert stream.parse_buffer(good[:6]) == []
    assert len(stream.parse_buffer(good[6:])) == 1


def test_mavlink1_can_be_refused() -> None:
    a = MavlinkCodec(7, 1)
    v1 = a.mav.heartbeat_encode(2, 12, 0, 0, 3, 3).pack(a.mav, force_mavlink1=True)
    assert len(MavlinkCodec(255, 190).parse_buffer(v1)) == 1
    strict = MavlinkCodec(255, 190, accept_mavlink1=False)
    assert strict.parse_buffer(v1) == [] and strict.rx_errors == 1


def test_set_mode_command_helper_is_understood_by_the_mock() -> None:
    for personality, mode in [("px4", "AUTO.LOITER"), ("ardupilot", "LAND")]:
        sim = CoreSim(personality, ekf_init_s=0.0)
        sim.run(0.1)
        ap = sim.vehicle.ap
        replies = sim.send(ap.set_mode_command(sim.mav, mode, target_system=1))
        assert [r.result for r in replies if r.get_type() == "COMMAND_ACK"] == [0]
        assert sim.vehicle.mode == mode


def test_timesync_answers_with_simulated_time() -> None:
    sim = CoreSim()
    sim.run(2.5)
    (reply,) = sim.send(sim.mav.timesync_encode(0, 99))
    assert reply.ts1 == 99 and math.isclose(reply.tc1 * 1e-9, 2.5, abs_tol=1e-6)
    assert sim.send(sim.mav.timesync_encode(5, 99)) == []  # a reply to someone: ignored


def test_datagram_msgids_reads_headers_of_every_frame_kind() -> None:
    from pymavlink.dialects.v10 import common as v1

    from bridge.mavlink.codec import datagram_msgids

    a = MavlinkCodec(7, 1)
    hb = a.encode(a.mav.heartbeat_encode(2, 12, 0, 0, 3, 3))
    gpi = a.encode(a.mav.global_position_int_encode(1, 2, 3, 4, 5, 6, 7, 8, 9))
    assert datagram_msgids(hb) == (0,)
    assert datagram_msgids(gpi + hb + gpi) == (33, 0, 33)
    signer = MavlinkCodec(7, 1)
    signer.use_signing(LinkSigning(b"k" * 32, 1, time.time))
    signed = signer.encode(signer.mav.heartbeat_encode(2, 12, 0, 0, 3, 3))
    assert len(signed) == len(hb) + 13 and datagram_msgids(signed) == (0,)
    m1 = v1.MAVLink(None, 7, 1).system_time_encode(1, 2).pack(v1.MAVLink(None, 7, 1))
    assert datagram_msgids(bytes(m1)) == (2,)
    assert datagram_msgids(hb[:-1]) is None  # truncated
    assert datagram_msgids(b"\x00garbage") is None
    assert datagram_msgids(b"") is None


def test_parse_buffer_skips_unwanted_frames_but_never_wanted_ones() -> None:
    a, b = MavlinkCodec(7, 1), MavlinkCodec(255, 190)
    hb = a.encode(a.mav.heartbeat_encode(2, 12, 0, 0, 3, 3))
    att = a.encode(a.mav.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0))
    gpi = a.encode(a.mav.global_position_int_encode(5, 1, 2, 3, 4, 0, 0, 0, 0))
    wanted = frozenset({0, 33})
    assert b.parse_buffer(att, wanted=wanted) == [] and b.rx_skipped == 1
    # A datagram that bundles several messages: only the wanted ones are decoded, in order.
    got = b.parse_buffer(att + hb + att + gpi, wanted=wanted)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "GLOBAL_POSITION_INT"]
    assert got[1].time_boot_ms == 5 and b.rx_skipped == 3 and b.rx_errors == 0
    assert [m.get_type() for m in b.parse_buffer(hb, wanted=wanted)] == ["HEARTBEAT"]
    assert [m.get_type() for m in b.parse_buffer(att + hb)] == ["ATTITUDE", "HEARTBEAT"]
    # Not cleanly framed: parsed as usual, so nothing wanted can hide behind garbage.
    assert [m.get_type() for m in b.parse_buffer(b"\x01" + hb, wanted=wanted)] == ["HEARTBEAT"]
