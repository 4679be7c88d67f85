"""Inbound dispatch by a table of handlers, plus ``expect`` for awaited replies.

Handlers are registered per message type (``"HEARTBEAT"``); a type with no handler is
reported once at debug level. ``expect(type, match, timeout_s)`` waits for the next message
of ``type`` for which ``match(msg)`` holds, and always removes its waiter (``finally``),
whether it got the message, timed out or was cancelled. :attr:`Dispatcher.wanted` is the
set of message ids something is registered for, so that a link can leave the others
undecoded (:meth:`bridge.mavlink.codec.MavlinkCodec.parse_buffer`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Iterator
from typing import Any

from bridge.mavlink.codec import msgid_of

log = logging.getLogger(__name__)

Handler = Callable[[Any], None]


class Dispatcher:
    def __init__(self, label: str = "") -> None:
        self._handlers: dict[str, list[Handler]] = {}
        self._waiters: list[tuple[str, Callable[[Any], bool], asyncio.Future[Any]]] = []
        self._queues: list[tuple[str, Callable[[Any], bool], asyncio.Queue[Any]]] = []
        self._unknown: set[str] = set()
        self._label = label
        self.wanted: frozenset[int] = frozenset()

    def _update_wanted(self) -> None:
        names = {*self._handlers, *(w[0] for w in self._waiters), *(q[0] for q in self._queues)}
        self.wanted = frozenset(msgid_of(n) for n in names)

    def on(self, msg_type: str, handler: Handler) -> None:
        msgid_of(msg_type)  # a typo must not silently filter the message out
        self._handlers.setdefault(msg_type, []).append(handler)
        self._update_wanted()

    def dispatch(self, msg: Any) -> None:
        kind = msg.get_type()
        for w_type, match, fut in list(self._waiters):
            if w_type == kind and not fut.done() and match(msg):
                fut.set_result(msg)
        for q_type, match, queue in self._queues:
            if q_type == kind and match(msg):
                queue.put_nowait(msg)
        handlers = self._handlers.get(kind)
        if handlers is None:
            if kind not in self._unknown:
                self._unknown.add(kind)
                log.debug("%s: no handler for %s (reported once)", self._label, kind)
            return
        for h in handlers:
            h(msg)

    async def expect(
        self,
        msg_type: str,
        match: Callable[[Any], bool],
        timeout_s: float,
        send: Callable[[], object] | None = None,
    ) -> Any:
        """The next ``msg_type`` message with ``match(msg)``; ``TimeoutError`` after timeout.

        ``send`` (if given) is called once the waiter is in place, so a reply that comes
        back at once cannot be missed.
        """
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        entry = (msg_type, match, fut)
        self._waiters.append(entry)
        self._update_wanted()
        try:
            if send is not None:
                send()
            async with asyncio.timeout(timeout_s):
                return await fut
        finally:
            self._waiters.remove(entry)
            self._update_wanted()
            if not fut.done():
                fut.cancel()

    @contextlib.contextmanager
    def subscribe(
        self, msg_type: str, match: Callable[[Any], bool]
    ) -> Iterator[asyncio.Queue[Any]]:
        """Every matching message, queued, for as long as the ``with`` block lasts.

        Unlike repeated ``expect`` calls this misses nothing that arrives between awaits.
        """
        queue: asyncio.Queue[Any] = asyncio.Queue()
        entry = (msg_type, match, queue)
        self._queues.append(entry)
        self._update_wanted()
        try:
            yield queue
        finally:
            self._queues.remove(entry)
            self._update_wanted()
