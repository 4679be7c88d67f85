"""COMMAND_LONG with COMMAND_ACK: wait, retry, and fail with the MAV_RESULT in the message.

One :class:`CommandSender` per autopilot link. ``send_command`` transmits the command,
waits ``ack_timeout_s`` (wall seconds) for the matching COMMAND_ACK, retransmits up to
``attempts`` times (``confirmation`` counts up, as MAVLink asks), and treats
``MAV_RESULT_IN_PROGRESS`` as "keep waiting". It returns the final MAV_RESULT
(``ACCEPTED`` = 0), or raises :class:`CommandError` (``check=True``) naming the command and
result. A missing ACK after every attempt is ``CommandError`` with ``result=None``.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any

from bridge.errors import BridgeError
from bridge.mavlink.dispatch import Dispatcher
from bridge.offboard import result_name

log = logging.getLogger(__name__)

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5


class CommandError(BridgeError):
    """A command was refused or never acknowledged."""

    def __init__(self, command: int, result: int | None, attempts: int, label: str = "") -> None:
        self.command = command
        self.result = result
        self.attempts = attempts
        what = label or f"command {command}"
        super().__init__(f"{what}: {result_name(result)} after {attempts} attempt(s)")


class CommandSender:
    def __init__(
        self,
        dispatcher: Dispatcher,
        send: Callable[[Any], object],
        mav: Any,
        target_system: int,
        target_component: int = 1,
        *,
        ack_timeout_s: float = 0.5,
        attempts: int = 3,
        in_progress_timeout_s: float = 10.0,
    ) -> None:
        self._dispatcher = dispatcher
        self._send = send
        self._mav = mav
        self.target_system = target_system
        self.target_component = target_component
        self.ack_timeout_s = ack_timeout_s
        self.attempts = attempts
        self.in_progress_timeout_s = in_progress_timeout_s

    async def send_command(
        self,
        command: int,
        params: tuple[float, ...],
        *,
        label: str = "",
        check: bool = False,
        ack_timeout_s: float | None = None,
        attempts: int | None = None,
    ) -> int | None:
        """Send and await the ACK. Returns MAV_RESULT, or None if never acknowledged."""
        timeout = self.ack_timeout_s if ack_timeout_s is None else ack_timeout_s
        tries = self.attempts if attempts is None else attempts
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))

        def is_ours(ack: Any) -> bool:
            return int(ack.command) == command and ack.get_srcSystem() == self.target_system

        loop = asyncio.get_running_loop()
        result: int | None = None
        used = 0
        with self._dispatcher.subscribe("COMMAND_ACK", is_ours) as acks:
            for confirmation in range(tries):
                used = confirmation + 1
                self._send(
                    self._mav.command_long_encode(
                        self.target_system, self.target_component, command, confirmation, *p
                    )
                )
                deadline = loop.time() + timeout
                while (remaining := deadline - loop.time()) > 0:
                    try:
                        async with asyncio.timeout(remaining):
                            ack = await acks.get()
                    except TimeoutError:
                        break
                    result = int(ack.result)
                    if result != MAV_RESULT_IN_PROGRESS:
                        break
                    deadline = loop.time() + self.in_progress_timeout_s
                if result is not None and result != MAV_RESULT_IN_PROGRESS:
                    break
                log.debug("%s: no final ACK (attempt %d/%d)", label or command, used, tries)
            if result == MAV_RESULT_IN_PROGRESS:
                result = None
        if check and result != MAV_RESULT_ACCEPTED:
            raise CommandError(command, result, used, label)
        return result
