"""A per-peer MAVLink 2 codec: bytes in, messages out; messages in, bytes out.

pymavlink is used as a codec only (``MAVLink(None, sysid, compid)``): this module owns no
socket and reads no clock. Keep one :class:`MavlinkCodec` per peer (per remote address),
because the parser buffers partial frames and the encoder keeps the outgoing sequence
number and, when signing, the signing timestamp.

Wire format: MAVLink 2 on output (the ``ardupilotmega`` dialect, a superset of ``common``,
so ArduPilot's ``EKF_STATUS_REPORT`` decodes too). Input accepts MAVLink 2 and, unless
``accept_mavlink1=False``, MAVLink 1. Malformed input never raises: bad prefixes, CRC
errors, truncated frames and unknown message ids are counted in :attr:`rx_errors` and
dropped.

Example::

    codec = MavlinkCodec(sysid=255, compid=190)
    data = codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 4))
    for msg in peer_codec.parse_buffer(data):
        ...
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.mavlink.signing import LinkSigning

__all__ = [
    "MAVLINK1_MAGIC",
    "MAVLINK2_MAGIC",
    "MavlinkCodec",
    "Message",
    "datagram_frames",
    "datagram_msgids",
    "frame_msgid",
    "is_mavlink2",
    "is_signed",
    "mavlink2",
    "msgid_of",
]

MAVLINK1_MAGIC = 0xFE
MAVLINK2_MAGIC = 0xFD

#: The pymavlink message base class, for type annotations in callers.
Message = mavlink2.MAVLink_message


class MavlinkCodec:
    """Encode and decode MAVLink 2 for one peer.

    ``sysid``/``compid`` are *our* identity, stamped on every frame we encode.
    ``accept_mavlink1=False`` drops MAVLink 1 frames on input (they count as rx errors).
    ``datagram=True`` (the default) treats each :meth:`parse_buffer` call as one whole UDP
    datagram: a trailing partial frame is discarded instead of being joined to the next
    datagram, so one corrupt datagram cannot swallow the following good one. Use
    ``datagram=False`` for byte streams (TCP, serial), where frames may be split.
    """

    def __init__(
        self,
        sysid: int,
        compid: int,
        *,
        accept_mavlink1: bool = True,
        datagram: bool = True,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid={sysid!r}: must be 1..255")
        if not 0 <= compid <= 255:
            raise ValueError(f"compid={compid!r}: must be 0..255")
        self.mav: Any = mavlink2.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        self.accept_mavlink1 = accept_mavlink1
        self.datagram = datagram
        self.signing: LinkSigning | None = None
        self.rx_errors = 0
        self.rx_rejected = 0  # valid frames refused by signing (counted by kind there)
        self.rx_messages = 0
        self.rx_skipped = 0

    @property
    def sysid(self) -> int:
        return int(self.mav.srcSystem)

    @property
    def compid(self) -> int:
        return int(self.mav.srcComponent)

    def parse_buffer(self, data: bytes, wanted: frozenset[int] | None = None) -> list[Any]:
        """Decode every complete, valid frame in ``data``; never raises on bad input.

        Returns pymavlink message objects (``msg.get_type()``, ``msg.get_srcSystem()``,
        fields as attributes). ``BAD_DATA`` and unknown message ids are not returned.

        ``wanted`` (datagram mode only): message ids the caller uses. In a datagram made
        of well-framed messages, the frames with other ids are dropped unread (each
        counted in :attr:`rx_skipped`), which saves the decode of streams nobody reads
        (an autopilot bundles several messages in one datagram). Anything that does not
        frame cleanly is parsed as usual.
        """
        if wanted is not None and self.datagram:
            frames = datagram_frames(data)
            if frames is not None:
                keep = [f for f in frames if frame_msgid(f) in wanted]
                if len(keep) < len(frames):
                    self.rx_skipped += len(frames) - len(keep)
                    if not keep:
                        return []
                    data = keep[0] if len(keep) == 1 else b"".join(keep)
        out: list[Any] = []
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # robust_parsing should prevent this; a peer must never kill us
            msgs = []
            self.rx_errors += 1
            self._reset_parser()
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA" and getattr(msg, "reason", "") == "Invalid signature":
                self.rx_rejected += 1
                continue
            if kind in ("BAD_DATA", "UNKNOWN") or kind.startswith("UNKNOWN_"):
                self.rx_errors += 1
                continue
            if not self.accept_mavlink1 and not is_mavlink2(msg):
                self.rx_errors += 1
                continue
            out.append(msg)
        if self.datagram and self.mav.buf_len() > 0:
            self.rx_errors += 1
            self._reset_parser()
        self.rx_messages += len(out)
        return out

    def encode(self, msg: Any) -> bytes:
        """Pack ``msg`` as a MAVLink 2 frame from our sysid/compid; advances the sequence.
        Signed (with the wall-clock timestamp) when :meth:`use_signing` gave a key."""
        if self.signing is not None:
            self.signing.before_send()
        buf: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        self.mav.total_bytes_sent += len(buf)
        return bytes(buf)

    def use_signing(self, signing: LinkSigning | None) -> None:
        """Sign outgoing frames and judge input with ``signing`` (shared by every codec of
        one link: :mod:`bridge.mavlink.signing`); ``None`` turns signing off."""
        self.signing = signing
        if signing is None:
            self.mav.signing = mavlink2.MAVLinkSigning()
            vars(self.mav).pop("check_signature", None)  # pymavlink's own again
        else:
            signing.attach(self.mav)

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2


def datagram_frames(data: bytes) -> tuple[bytes, ...] | None:
    """The MAVLink 1/2 frames a datagram holds, cut by their headers' length fields.

    ``None`` unless ``data`` is exactly a sequence of complete frames (CRCs are not
    checked). MAVLink 2 header: magic, len, incompat_flags (bit 0: signed, 13 more bytes),
    compat_flags, seq, sysid, compid, msgid (3 bytes little-endian); then payload and 2 CRC
    bytes. MAVLink 1: magic, len, seq, sysid, compid, msgid; payload; CRC.
    """
    frames: list[bytes] = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == MAVLINK2_MAGIC and i + 10 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif magic == MAVLINK1_MAGIC and i + 6 <= n:
            size = 8 + data[i + 1]
        else:
            return None
        frames.append(data[i : i + size])
        i += size
    return tuple(frames) if i == n and frames else None


def msgid_of(name: str) -> int:
    """The message id of a message type name (``"HEARTBEAT"`` -> 0); ``KeyError`` if the
    dialect does not know it."""
    msgid = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}", None)
    if not isinstance(msgid, int):
        raise KeyError(f"no MAVLink message {name!r} in the ardupilotmega dialect")
    return msgid


def frame_msgid(frame: bytes) -> int:
    """Message id from one frame's header (MAVLink 2: 3 bytes at 7; MAVLink 1: byte 5)."""
    if frame[0] == MAVLINK2_MAGIC:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[5]


def datagram_msgids(data: bytes) -> tuple[int, ...] | None:
    """Message ids of the frames of ``datagram_frames(data)``, from the headers alone."""
    frames = datagram_frames(data)
    return None if frames is None else tuple(frame_msgid(f) for f in frames)


def is_mavlink2(msg: Any) -> bool:
    """True if ``msg`` (as decoded by a codec) arrived as a MAVLink 2 frame."""
    buf = getattr(msg, "_msgbuf", None)
    return buf is not None and len(buf) > 0 and buf[0] == MAVLINK2_MAGIC


def is_signed(msg: Any) -> bool:
    """True if ``msg`` arrived as a signed MAVLink 2 frame (incompat flag bit 0). A codec
    with signing only returns signed frames whose signature it verified."""
    return is_mavlink2(msg) and bool(msg._msgbuf[2] & 0x01)
