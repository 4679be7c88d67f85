"""Bad input on the bridge's two inbound paths and in its scenario readers (hypothesis).

The inbound paths are the daemon's own handlers, fed bytes as its sockets would feed them
(``ControlPath.on_link_data`` for the autopilot link, ``PeerExchange._received`` for the peer
port), on a daemon that already knows its vehicle, its position and one peer. Cases:
valid frames with one to four bytes changed, cut short, spliced into each other or
wrapped in noise, and random bytes. For every case: no exception, and if the datagram
holds no valid frame (checked by a separate codec), no change to what the daemon knows.

The scenario readers (``sitl.scenario.parse_scenario``, ``bridge.config.config_from_scenario``)
get TOML built from their own keys with values of every TOML type, and the example
scenarios with bytes changed: they return a scenario or raise ``ConfigError``, nothing else.

Examples per test: ``NF_FUZZ_EXAMPLES`` (default 300, so that ``make test`` stays quick);
docs/bridge.md ("Bad input") gives the 10^5 run.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.cli import build_parser, config_from_args
from bridge.config import (
    _BRIDGE_TABLE_KEYS,
    _GUIDANCE_FIELDS,
    _MISSION_KEYS,
    _PEER_KEYS,
    config_from_scenario,
)
from bridge.daemon import Daemon
from bridge.errors import ConfigError
from bridge.mavlink.codec import MavlinkCodec
from sitl import scenario as scenario_keys
from sitl.scenario import parse_scenario

EXAMPLES = int(os.environ.get("NF_FUZZ_EXAMPLES", "300"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SCENARIOS = Path(__file__).resolve().parents[2] / "sitl" / "scenarios"
AUTOPILOT = ("127.0.0.1", 14540)
PEER = ("127.0.0.1", 15602)
LAT, LON = 47.397742, 8.545594


def _frames(sysid: int) -> list[bytes]:
    """One of each message the bridge reads, from ``sysid`` (component 1)."""
    c = MavlinkCodec(sysid, 1)
    m = c.mav
    lat, lon = int(LAT * 1e7), int(LON * 1e7)
    msgs = [
        m.heartbeat_encode(2, 12, 157, 393216, 4),  # quadrotor, PX4, armed OFFBOARD
        m.global_position_int_encode(60_000, lat + 300, lon + 200, 498_000, 10_000, 50, -20, 0, 0),
        m.system_time_encode(1_797_000_000_000_000, 60_000),
        m.command_ack_encode(176, 0),
        m.statustext_encode(4, b"Failsafe: no offboard"),
        m.extended_sys_state_encode(0, 2),
        m.distance_sensor_encode(60_000, 1, 200, 3000, 0, 0x54, 100, 255),
        m.debug_float_array_encode(
            60_000, b"NF_RANGE", 1, [30.0, 1.0, 2.0, 3.0, -20.0] + [0.0] * 53
        ),
    ]
    return [c.encode(msg) for msg in msgs]


LINK_FRAMES = _frames(1)
PEER_FRAMES = _frames(2)


def _mutated(frames: list[bytes]) -> st.SearchStrategy[bytes]:
    frame = st.sampled_from(frames)

    @st.composite
    def changed(draw: st.DrawFn) -> bytes:
        b = bytearray(draw(frame))
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] = (b[i] + draw(st.integers(1, 255))) % 256  # always a different byte
        return bytes(b)

    @st.composite
    def cut(draw: st.DrawFn) -> bytes:
        b = draw(frame)
        return b[: draw(st.integers(0, len(b) - 1))]

    @st.composite
    def spliced(draw: st.DrawFn) -> bytes:
        a, b = draw(frame), draw(frame)
        return a[: draw(st.integers(0, len(a)))] + b[draw(st.integers(0, len(b))) :]

    @st.composite
    def wrapped(draw: st.DrawFn) -> bytes:
        return draw(st.binary(max_size=40)) + draw(changed()) + draw(st.binary(max_size=40))

    return st.one_of(changed(), cut(), spliced(), wrapped(), st.binary(max_size=300))


def _daemon() -> Daemon:
    args = build_parser().parse_args(
        ["--connect", f"udpin:{AUTOPILOT[0]}:{AUTOPILOT[1]}", "--target", f"{LAT},{LON}",
         "--peer-listen", f"{PEER[0]}:{PEER[1]}", "--estimate"]
    )  # fmt: skip
    d = Daemon(config_from_args(args), clock=lambda: 100.0)
    for data in LINK_FRAMES[:3]:  # it knows its vehicle, its clock and its position
        d.path.on_link_data(data, AUTOPILOT)
    d.path.exchange._received(PEER_FRAMES[1], PEER)  # and one peer
    assert d.path.sysid == 1 and d.path.state.own_ne_m is not None and len(d.path.peers) == 1
    return d


def _known(d: Daemon) -> tuple[Any, ...]:
    """Everything a frame could change in what the daemon knows and decides."""
    path, st = d.path, d.path.state
    gpi = None if st.gpi is None else st.gpi.to_dict()
    peers = [(p.sysid, tuple(p.ne_m), p.time_boot_ms) for p in path.peers.members()]
    own = None if st.own_ne_m is None else tuple(np.round(st.own_ne_m, 9))
    return (
        path.sysid, st.hb_at_s, st.base_mode, st.custom_mode, st.mav_autopilot, st.ekf_flags,
        gpi, own, st.rel_alt_m, d.authority.machine.phase, d.authority.safety.verdict, peers,
        len(d.rec.events), path.boot_clock.time_s(100.0),
    )  # fmt: skip


def _holds_a_frame(data: bytes) -> bool:
    return bool(MavlinkCodec(255, 0).parse_buffer(data))


LINK_DAEMON = _daemon()
PEER_DAEMON = _daemon()


@FUZZ
@given(_mutated(LINK_FRAMES))
def test_autopilot_link_bad_frames_raise_nothing_and_change_nothing(data: bytes) -> None:
    before = _known(LINK_DAEMON)
    LINK_DAEMON.path.on_link_data(data, AUTOPILOT)
    if not _holds_a_frame(data):
        assert _known(LINK_DAEMON) == before


@FUZZ
@given(_mutated(PEER_FRAMES))
def test_peer_port_bad_frames_raise_nothing_and_change_nothing(data: bytes) -> None:
    before = _known(PEER_DAEMON)
    PEER_DAEMON.path.exchange._received(data, PEER)
    if not _holds_a_frame(data):
        assert _known(PEER_DAEMON) == before


def test_the_fuzzed_daemons_still_work() -> None:
    """The cases above ran on live state: a valid frame still gets through afterwards."""
    for d in (LINK_DAEMON, PEER_DAEMON):
        c = MavlinkCodec(1, 1)
        d.path.on_link_data(c.encode(c.mav.extended_sys_state_encode(0, 2)), AUTOPILOT)
        c.mav.seq = 7
        d.path.on_link_data(c.encode(c.mav.heartbeat_encode(2, 12, 29, 65536 * 4, 4)), AUTOPILOT)
        assert d.path.state.custom_mode == 65536 * 4


# -- scenario readers ----------------------------------------------------------------------
# The readers' own key sets, so that most cases get past the unknown-key check.
_KEYS: dict[str, list[str]] = {
    "": ["name"],
    "mission": sorted(_MISSION_KEYS | scenario_keys._MISSION),
    "sim": sorted(scenario_keys._SIM),
    "harness": sorted(scenario_keys._HARNESS),
    "guidance": sorted(_GUIDANCE_FIELDS),
    "bridge": sorted(_BRIDGE_TABLE_KEYS),
    "peers": sorted(_PEER_KEYS),
}
# A scenario as the harness resolves it for the bridges (nf-sitl fly --dry-run).
RESOLVED = """name = "default"
[mission]
target = [47.398642, 8.545861]
radius_m = 50.0
altitude_m = 20.0
collision_radius_m = 5.0
max_speed_m_s = 5.0
end_action = "hold"
[peers]
rate_hz = 10.0
timeout_s = 2.0
[bridge]
resend_rate_hz = 12.0
estimate = true
[guidance]
tau_s = 0.7
[[vehicles]]
connect = "udpin:127.0.0.1:24500"
peer_listen = "127.0.0.1:25500"
log = "/tmp/vehicle-0.mcap"
range_source = "autopilot"
"""
_SCALARS = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=12),
)
_VALUES = st.one_of(
    _SCALARS,
    st.lists(_SCALARS, max_size=4),
    st.dictionaries(st.text(max_size=5), _SCALARS, max_size=2),
)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(v), repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.encode("unicode_escape").decode().replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{_toml_value(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


@st.composite
def _scenario_text(draw: st.DrawFn) -> str:
    lines: list[str] = []
    for table, keys in _KEYS.items():
        chosen = draw(st.lists(st.sampled_from([*keys, "typo_key"]), unique=True, max_size=4))
        if table:
            lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(draw(_VALUES))}" for k in chosen]
    if draw(st.booleans()):
        lines += ["[[vehicles]]", f"connect = {_toml_value(draw(st.text(max_size=30)))}"]
    return "\n".join(lines) + "\n"


def _example_bytes() -> list[bytes]:
    return [RESOLVED.encode(), *(p.read_bytes() for p in sorted(SCENARIOS.glob("*.toml")))]


@st.composite
def _mutated_example(draw: st.DrawFn) -> str:
    b = bytearray(draw(st.sampled_from(_example_bytes())))
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(b) - 1))
        b[i] = draw(st.sampled_from(b'0123456789-.e"[]=,\n abtx'))
    return b.decode(errors="replace")


def _read_both(text: str, tmp: Path) -> None:
    with contextlib.suppress(ConfigError):
        parse_scenario(text)
    path = tmp / "fuzz.toml"
    path.write_text(text)
    with contextlib.suppress(ConfigError):
        config_from_scenario(path, 0)


@FUZZ
@given(st.one_of(_scenario_text(), _mutated_example()))
def test_scenario_readers_raise_only_config_errors(
    tmp_path_factory: pytest.TempPathFactory, text: str
) -> None:
    _read_both(text, tmp_path_factory.getbasetemp())
