"""MAVLink 2 signing (bridge/mavlink/signing.py): keys, key files, and what a link rejects.

Codecs are wired to each other in memory, with a hand-set wall clock; then the nf-bridge
process is asked to read key files it must refuse.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.errors import ConfigError
from bridge.mavlink.codec import MavlinkCodec, is_signed
from bridge.mavlink.signing import (
    LinkSigning,
    RejectionReporter,
    parse_signing_key,
    read_signing_key_file,
    signing_timestamp_10us,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
T0 = 1_800_000_000.0  # unix s


class Clock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _sender(key: bytes | None, clock: Clock, sysid: int = 7) -> MavlinkCodec:
    codec = MavlinkCodec(sysid, 191)
    if key is not None:
        codec.use_signing(LinkSigning(key, 2, clock))
    return codec


def _gpi(codec: MavlinkCodec, tb: int = 1) -> bytes:
    return codec.encode(codec.mav.global_position_int_encode(tb, 1, 2, 3, 4, 5, 6, 7, 8))


def _receiver(clock: Clock, **kw: bool) -> tuple[LinkSigning, MavlinkCodec]:
    link = LinkSigning(KEY, 2, clock, **kw)
    rx = MavlinkCodec(255, 0)
    rx.use_signing(link)
    return link, rx


def test_keys_hex_or_passphrase() -> None:
    assert parse_signing_key("ab" * 32) == bytes([0xAB] * 32)
    assert parse_signing_key("swordfish") == hashlib.sha256(b"swordfish").digest()
    assert parse_signing_key("zz" * 32) == hashlib.sha256(b"zz" * 32).digest()  # not hex
    with pytest.raises(ConfigError, match="empty"):
        parse_signing_key("")
    assert signing_timestamp_10us(1420070400.0 + 1.5) == 150_000


def test_key_file_is_read_and_refused_when_others_may_read_it(tmp_path: Path) -> None:
    path = tmp_path / "key"
    path.write_text("swordfish\n")
    path.chmod(0o600)
    assert read_signing_key_file(path) == hashlib.sha256(b"swordfish").digest()
    path.chmod(0o640)
    with pytest.raises(ConfigError) as info:
        read_signing_key_file(path)
    text = str(info.value)
    assert str(path) in text and "0640" in text and "chmod 600" in text
    assert "swordfish" not in text
    empty = tmp_path / "empty"
    empty.write_text("\n")
    empty.chmod(0o600)
    with pytest.raises(ConfigError, match="is empty"):
        read_signing_key_file(empty)
    with pytest.raises(ConfigError, match="cannot read"):
        read_signing_key_file(tmp_path / "missing")


def test_bridge_process_refuses_a_readable_key_file_with_exit_2(tmp_path: Path) -> None:
    path = tmp_path / "team.key"
    path.write_text("ab" * 32)
    path.chmod(0o644)
    argv = [sys.executable, "-m", "bridge.cli", "--connect", "udpin:127.0.0.1:0",
            "--target", "47.3,8.5", "--signing-key", str(path)]  # fmt: skip
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "0644" in lines[0] and f"chmod 600 {path}" in lines[0]
    assert "ab" * 32 not in proc.stderr + proc.stdout


def test_signed_frames_pass_unsigned_bad_and_replayed_ones_are_counted() -> None:
    clock = Clock()
    link, rx = _receiver(clock)
    good = _sender(KEY, clock)
    frame = _gpi(good)
    [msg] = rx.parse_buffer(frame)
    assert is_signed(msg) and msg.get_srcSystem() == 7
    assert rx.parse_buffer(frame) == []  # the same frame again: a replay
    assert rx.parse_buffer(_gpi(_sender(None, clock))) == []
    assert rx.parse_buffer(_gpi(_sender(OTHER_KEY, clock, sysid=8))) == []
    tampered = bytearray(_gpi(good))
    tampered[12] ^= 0x01  # payload changed, CRC fixed up below: only the signature fails
    from pymavlink.dialects.v20.ardupilotmega import x25crc

    crc = x25crc(bytes(tampered[1:-15]))
    crc.accumulate(bytes([104]))  # GLOBAL_POSITION_INT's CRC extra
    tampered[-15:-13] = crc.crc.to_bytes(2, "little")
    assert rx.parse_buffer(bytes(tampered)) == []
    assert link.rejected == {"unsigned": 1, "bad_signature": 2, "replay": 1}
    assert rx.rx_rejected == 4 and rx.rx_errors == 0
    assert len(rx.parse_buffer(_gpi(good))) == 1  # the genuine stream goes on


def test_replay_table_is_shared_by_the_codecs_of_one_link() -> None:
    clock = Clock()
    link, rx_a = _receiver(clock)
    rx_b = MavlinkCodec(255, 0)  # the same link, another source address
    rx_b.use_signing(link)
    frame = _gpi(_sender(KEY, clock))
    assert len(rx_a.parse_buffer(frame)) == 1
    assert rx_b.parse_buffer(frame) == []
    assert link.rejected["replay"] == 1


def test_a_forged_frame_cannot_poison_a_stream() -> None:
    """pymavlink alone records the timestamp of a badly signed frame before it checks the
    signature: a forgery dated in the future then blocks the genuine stream."""
    clock = Clock()
    link, rx = _receiver(clock)
    future = Clock(T0 + 3600)
    forger = MavlinkCodec(7, 191)  # the genuine sender's ids and link id, another key
    forger.use_signing(LinkSigning(OTHER_KEY, 2, future))
    genuine = _sender(KEY, clock)
    assert rx.parse_buffer(_gpi(forger)) == []
    assert len(rx.parse_buffer(_gpi(genuine))) == 1
    assert link.rejected == {"unsigned": 0, "bad_signature": 1, "replay": 0}


def test_new_stream_more_than_a_minute_old_is_a_replay() -> None:
    clock = Clock()
    link, rx = _receiver(clock)
    old = _gpi(_sender(KEY, Clock(T0 - 61)))
    recent = _gpi(_sender(KEY, Clock(T0 - 30), sysid=9))
    assert rx.parse_buffer(old) == []
    assert len(rx.parse_buffer(recent)) == 1
    assert link.rejected["replay"] == 1


def test_outgoing_timestamp_follows_the_wall_clock() -> None:
    clock = Clock()
    tx = _sender(KEY, clock)
    assert tx.signing is not None
    _gpi(tx)
    first = tx.signing.state.timestamp
    clock.t += 100.0  # a sender up for long still looks current to a new receiver
    _gpi(tx)
    assert tx.signing.state.timestamp >= first + 100 * 100_000
    _, late_rx = _receiver(Clock(clock.t))
    assert len(late_rx.parse_buffer(_gpi(tx))) == 1


def test_accept_unsigned_admits_unsigned_but_never_a_bad_signature() -> None:
    clock = Clock()
    link, rx = _receiver(clock, accept_unsigned=True)
    assert len(rx.parse_buffer(_gpi(_sender(None, clock)))) == 1
    assert rx.parse_buffer(_gpi(_sender(OTHER_KEY, clock))) == []
    assert link.accepted_unsigned == 1 and link.rejected["bad_signature"] == 1
    strict_link, strict = _receiver(clock)
    plain = MavlinkCodec(7, 191)
    radio = plain.encode(plain.mav.radio_status_encode(1, 2, 3, 4, 5, 6, 7))
    assert len(strict.parse_buffer(radio)) == 1  # RADIO_STATUS, as ArduPilot admits it
    assert strict_link.rejected["unsigned"] == 0


def test_rejection_reports_are_rate_limited() -> None:
    r = RejectionReporter("peer network", every_s=10.0)
    counts = {"unsigned": 0, "bad_signature": 0, "replay": 0}
    assert r.report(counts, 0.0) is None
    counts["unsigned"] = 1
    first = r.report(counts, 1.0)
    assert first is not None and "peer network" in first and "1 unsigned" in first
    counts["unsigned"] = 500
    assert r.report(counts, 5.0) is None
    later = r.report(counts, 11.0)
    assert later is not None and "499 unsigned" in later and "total 500 unsigned" in later
    assert r.report(counts, 30.0) is None  # nothing new


def test_scenario_security_table(tmp_path: Path) -> None:
    from bridge.config import config_from_scenario

    key = tmp_path / "team.key"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    body = '[mission]\ntarget = [47.3, 8.5]\n[[vehicles]]\nconnect = "udpin:127.0.0.1:0"\n'
    ok = tmp_path / "ok.toml"
    ok.write_text(f'[security]\nsigning_key_file = "{key}"\n{body}')
    cfg = config_from_scenario(ok, 0)
    assert cfg.signing_key == bytes([0xAB] * 32) and "ab" * 8 not in repr(cfg)
    typo = tmp_path / "typo.toml"
    typo.write_text(f'[security]\nsigning_key = "{key}"\n{body}')
    with pytest.raises(ConfigError, match=r"security\.signing_key"):
        config_from_scenario(typo, 0)
    key.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        config_from_scenario(ok, 0)


def test_summary_line_reads_back() -> None:
    from bridge.mavlink.signing import parse_summary_line, summary_line

    ap, peers = LinkSigning(KEY, 1, Clock()), LinkSigning(KEY, 2, Clock())
    ap.rejected["unsigned"], peers.rejected["replay"], peers.rejected["bad_signature"] = 3, 30, 2
    line = summary_line(ap, peers, autopilot_signs=True)
    assert parse_summary_line(f"[sysid 1] {line}") == {
        "autopilot": {"unsigned": 3, "bad_signature": 0, "replay": 0},
        "peers": {"unsigned": 0, "bad_signature": 2, "replay": 30},
    }
    assert parse_summary_line("peer 2 joined: team of 3") is None
