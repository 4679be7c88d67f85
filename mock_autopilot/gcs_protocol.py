"""The ground-station side of the protocol: parameters, message intervals, one-off
message requests, TIMESYNC, PING, the (empty) mission protocol and SETUP_SIGNING.

None of this changes how the vehicle flies. :class:`GcsProtocol` gets what it reads
(the parameters, the stream table, the vehicle's status, its telemetry) and the sinks it
writes (``send``, ``say``); like the vehicle it is pure: handlers take the simulation
time and send their replies through ``send``.
"""

from __future__ import annotations

import math
from typing import Any

from bridge.mavlink.codec import mavlink2
from mock_autopilot.mavconst import (
    ACCEPTED,
    CMD_GET_MESSAGE_INTERVAL,
    CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    CMD_REQUEST_MESSAGE,
    CMD_SET_MESSAGE_INTERVAL,
    DENIED,
    SEV_CRITICAL,
    SEV_WARNING,
    UNSUPPORTED,
)
from mock_autopilot.params import ParamStore, decode_param, encode_param
from mock_autopilot.personality import Personality
from mock_autopilot.state import ForUs, Handler, Msg, Say, Send, Status
from mock_autopilot.streams import StreamScheduler
from mock_autopilot.telemetry import Telemetry

__all__ = ["GcsProtocol"]


class GcsProtocol:
    """Parameter, stream and housekeeping handlers (see the module docstring)."""

    def __init__(
        self,
        sysid: int,
        personality: Personality,
        params: ParamStore,
        streams: StreamScheduler,
        status: Status,
        telemetry: Telemetry,
        *,
        for_us: ForUs,
        send: Send,
        say: Say,
    ) -> None:
        self.sysid = sysid
        self.p = personality
        self.ap = personality.autopilot
        self.params = params
        self.streams = streams
        self.status = status
        self.telemetry = telemetry
        self._for_us = for_us
        self._send = send
        self._say = say
        #: a SETUP_SIGNING accepted and not yet applied by the shell: (key, timestamp)
        self.signing_setup: tuple[bytes, int] | None = None

    def handlers(self) -> dict[str, Handler]:
        """Inbound message type -> handler(msg, now_s)."""
        out: dict[str, Handler] = {
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_COUNT": self._on_mission_upload,
        }
        if self.p.name == "ardupilot":  # PX4 v1.16 has no signing: it ignores the message
            out["SETUP_SIGNING"] = self._on_setup_signing
        return out

    def run_command(self, command: int, p: tuple[float, ...], now_s: float) -> int | None:
        """The result of a housekeeping COMMAND_LONG/INT; None: not one of these."""
        if command == CMD_SET_MESSAGE_INTERVAL:
            return self._cmd_set_message_interval(p, now_s)
        if command == CMD_GET_MESSAGE_INTERVAL:
            return self._cmd_get_message_interval(p)
        if command == CMD_REQUEST_MESSAGE:
            return self._cmd_request_message(p, now_s)
        if command == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send(self.telemetry.autopilot_version())
            return ACCEPTED
        return None

    # ------------------------------------------------------------------ params
    def _param_value(self, name: str) -> Msg:
        spec = self.params.spec(name)
        wire = encode_param(self.params[name], spec, self.p.param_bytewise)
        return mavlink2.MAVLink_param_value_message(
            name.encode(), wire, spec.param_type, len(self.params), self.params.index(name)
        )

    def _on_param_request_list(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for spec in self.params.specs:
            self._send(self._param_value(spec.name))

    def _on_param_request_read(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self._send(self._param_value(self.params.specs[msg.param_index].name))
            return
        if name in self.params:
            self._send(self._param_value(name))

    def _on_param_set(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = _param_name(msg.param_id)
        if name not in self.params:
            return
        spec = self.params.spec(name)
        value = decode_param(float(msg.param_value), spec, self.p.param_bytewise)
        if value is None:
            self._say(SEV_WARNING, f"Param {name}: invalid value")
            self._send(self._param_value(name))
            return
        if name == self.ap.sysid_param:
            # Changing the system id would take effect after reboot on a real autopilot.
            self._send(self._param_value(name))
            return
        self.params.set(name, value)
        self._send(self._param_value(name))

    # ------------------------------------------------------------------ misc inbound
    def _on_timesync(self, msg: Msg, now_s: float) -> None:
        if msg.tc1 == 0:
            now_ns = round((now_s - self.status.boot_s) * 1e9)
            self._send(mavlink2.MAVLink_timesync_message(now_ns, msg.ts1))

    def _on_ping(self, msg: Msg, now_s: float) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._send(
                mavlink2.MAVLink_ping_message(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )

    def _on_mission_request_list(self, msg: Msg, now_s: float) -> None:
        # No mission storage: an empty plan, so ground stations finish their download.
        if self._for_us(msg.target_system, msg.target_component):
            self._send(
                mavlink2.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
                )
            )

    def _on_mission_upload(self, msg: Msg, now_s: float) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._say(SEV_WARNING, "Missions not supported by the mock")
            self._send(
                mavlink2.MAVLink_mission_ack_message(
                    msg.get_srcSystem(),
                    msg.get_srcComponent(),
                    mavlink2.MAV_MISSION_UNSUPPORTED,
                    msg.mission_type,
                )
            )

    # ------------------------------------------------------------------ message intervals
    def _cmd_set_message_interval(self, p: tuple[float, ...], now_s: float) -> int:
        name = _message_name(p[0])
        if name is None or not self.streams.knows(name):
            return DENIED
        interval_us = p[1]
        if not math.isfinite(interval_us):
            return DENIED
        if interval_us == 0:
            self.streams.set_interval(name, None, now_s)
        elif interval_us < 0:
            self.streams.set_interval(name, 0.0, now_s)
        else:
            self.streams.set_interval(name, interval_us * 1e-6, now_s)
        return ACCEPTED

    def _cmd_get_message_interval(self, p: tuple[float, ...]) -> int:
        name = _message_name(p[0])
        if name is None or not self.streams.knows(name):
            return DENIED
        interval = self.streams.interval_s[name]
        us = round(interval * 1e6) if interval > 0 else -1
        self._send(mavlink2.MAVLink_message_interval_message(int(p[0]), us))
        return ACCEPTED

    def _cmd_request_message(self, p: tuple[float, ...], now_s: float) -> int:
        name = _message_name(p[0])
        if name == "AUTOPILOT_VERSION":
            self._send(self.telemetry.autopilot_version())
            return ACCEPTED
        if name is not None and self.streams.knows(name):
            built = self.telemetry.build(name, now_s, None)
            if built is None:
                return DENIED
            self._send(built)
            return ACCEPTED
        return UNSUPPORTED

    # ------------------------------------------------------------------ signing
    def _on_setup_signing(self, msg: Msg, now_s: float) -> None:
        # ArduPilot (GCS_Signing.cpp): refused while armed, with this STATUSTEXT and no
        # other answer; otherwise the key (all zero with timestamp 0: off) takes effect.
        if msg.target_system not in (0, self.sysid):
            return
        if self.status.armed:
            self._say(SEV_CRITICAL, "ERROR: Won't setup signing when armed")
            return
        self.signing_setup = (bytes(msg.secret_key), int(msg.initial_timestamp))


def _message_name(msg_id: float) -> str | None:
    if not math.isfinite(msg_id) or msg_id != int(msg_id):
        return None
    cls = mavlink2.mavlink_map.get(int(msg_id))
    return None if cls is None else str(cls.msgname)


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).rstrip("\x00")
