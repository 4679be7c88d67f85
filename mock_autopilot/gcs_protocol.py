"""The ground-station side of the protocol: parameters, message intervals, one-off
message requests, TIMESYNC, PING and the (empty) mission protocol.

A mixin of :class:`mock_autopilot.vehicle.Vehicle`: none of this changes how the vehicle
flies, so it lives apart from the flight state machine. Pure, like the vehicle: handlers
take the simulation time and queue their replies in ``_outbox``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, cast

from bridge.mavlink.codec import mavlink2
from mock_autopilot import telemetry
from mock_autopilot.mavconst import ACCEPTED, DENIED, SEV_WARNING, UNSUPPORTED
from mock_autopilot.params import decode_param, encode_param

if TYPE_CHECKING:
    from mock_autopilot.params import ParamStore
    from mock_autopilot.personality import Personality
    from mock_autopilot.streams import StreamScheduler
    from mock_autopilot.vehicle import Vehicle

Msg = Any  # a pymavlink MAVLink_message


class GcsProtocol:
    """Parameter, stream and housekeeping handlers (see the module docstring)."""

    if TYPE_CHECKING:  # provided by Vehicle
        p: Personality
        params: ParamStore
        streams: StreamScheduler
        boot_s: float
        _outbox: list[Msg]

        ap: Any  # AutopilotSpec of the personality

        def _for_us(self, target_system: int, target_component: int | None = None) -> bool: ...
        def _say(self, severity: int, text: str) -> None: ...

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
            self._outbox.append(self._param_value(spec.name))

    def _on_param_request_read(self, msg: Msg, now_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self._outbox.append(self._param_value(self.params.specs[msg.param_index].name))
            return
        if name in self.params:
            self._outbox.append(self._param_value(name))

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
            self._outbox.append(self._param_value(name))
            return
        if name == self.ap.sysid_param:
            # Changing the system id would take effect after reboot on a real autopilot.
            self._outbox.append(self._param_value(name))
            return
        self.params.set(name, value)
        self._outbox.append(self._param_value(name))

    # ------------------------------------------------------------------ misc inbound
    def _on_timesync(self, msg: Msg, now_s: float) -> None:
        if msg.tc1 == 0:
            now_ns = round((now_s - self.boot_s) * 1e9)
            self._outbox.append(mavlink2.MAVLink_timesync_message(now_ns, msg.ts1))

    def _on_ping(self, msg: Msg, now_s: float) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._outbox.append(
                mavlink2.MAVLink_ping_message(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )

    def _on_mission_request_list(self, msg: Msg, now_s: float) -> None:
        # No mission storage: an empty plan, so ground stations finish their download.
        if self._for_us(msg.target_system, msg.target_component):
            self._outbox.append(
                mavlink2.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
                )
            )

    def _on_mission_upload(self, msg: Msg, now_s: float) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._say(SEV_WARNING, "Missions not supported by the mock")
            self._outbox.append(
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
        self._outbox.append(mavlink2.MAVLink_message_interval_message(int(p[0]), us))
        return ACCEPTED

    def _cmd_request_message(self, p: tuple[float, ...], now_s: float) -> int:
        name = _message_name(p[0])
        if name == "AUTOPILOT_VERSION":
            self._outbox.append(telemetry.autopilot_version(cast("Vehicle", self)))
            return ACCEPTED
        if name is not None and self.streams.knows(name):
            built = telemetry.build(cast("Vehicle", self), name, now_s, None)
            if built is None:
                return DENIED
            self._outbox.append(built)
            return ACCEPTED
        return UNSUPPORTED


def _message_name(msg_id: float) -> str | None:
    if not math.isfinite(msg_id) or msg_id != int(msg_id):
        return None
    cls = mavlink2.mavlink_map.get(int(msg_id))
    return None if cls is None else str(cls.msgname)


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).rstrip("\x00")
