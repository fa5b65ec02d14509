"""A bus that a recorded log drives: a node subscribes and publishes on it as on the live Bus.

The replay harness feeds recorded messages (channel, bytes, receive utime); the node's next drain()
hands them to its subscriptions with that receive time, decoded as Bus does (undecodable data is
counted, a failing handler is logged, not raised); what the node publishes is kept, in order, for
comparison with the recording. No sockets, no threads, no clock of its own (in the manner of
openpilot's process_replay, which drives a whole process from a log).
"""

from __future__ import annotations

import logging
import re
from collections import deque
from collections.abc import Callable
from typing import Any

from .bus import decode

log = logging.getLogger("gentlegrasp.comms.replaybus")


class ReplayBus:
    """Bus's interface for a node (subscribe, publish, drain), fed by feed() instead of sockets."""

    url = "replay://"
    safety_note = "replayed from a log"

    def __init__(self, name: str = "") -> None:
        self.name = name
        self._subs: list[tuple[re.Pattern[str], Callable[[str, bytes, int], None]]] = []
        self._pending: deque[tuple[str, bytes, int]] = deque()
        self.published: list[tuple[str, bytes]] = []
        self.undecodable = 0
        self.delivered = 0

    # -- the node's side ------------------------------------------------------------------------
    def subscribe(self, channel: str, msg_type: Any, callback: Callable[[Any, str, int], None],
                  queue: int = 30) -> object:
        def handler(ch: str, data: bytes, recv: int) -> None:
            try:
                msg = decode(msg_type, data)
            except ValueError:
                self.undecodable += 1
                return
            try:
                callback(msg, ch, recv)
            except Exception:  # as Bus: a bug in one handler must not end the replay
                log.exception("handler for %s failed", ch)

        return self._add(channel, handler)

    def subscribe_raw(self, channel: str, callback: Callable[[str, bytes, int], None], queue: int = 1000) -> object:
        return self._add(channel, callback)

    def _add(self, channel: str, handler: Callable[[str, bytes, int], None]) -> object:
        entry = (re.compile(channel), handler)
        self._subs.append(entry)
        return entry

    def publish(self, channel: str, msg: Any) -> None:
        self.published.append((channel, msg.encode()))

    def publish_raw(self, channel: str, data: bytes) -> None:
        self.published.append((channel, bytes(data)))

    def drain(self, limit: int = 1_000_000) -> int:
        """Deliver what was fed since the last drain, in feeding order."""
        n = 0
        while self._pending and n < limit:
            ch, data, recv = self._pending.popleft()
            for pattern, handler in self._subs:
                if pattern.fullmatch(ch):
                    handler(ch, data, recv)
            n += 1
        self.delivered += n
        return n

    def handle(self, timeout_s: float = 0.0) -> bool:
        return self.drain() > 0

    def filenos(self) -> list[int]:
        return []

    def safety_filenos(self) -> list[int]:
        return []

    def close(self) -> None:
        pass

    # -- the harness's side ---------------------------------------------------------------------
    def feed(self, channel: str, data: bytes, recv_utime: int) -> None:
        """A recorded message, delivered at the next drain() with its receive time."""
        self._pending.append((channel, bytes(data), int(recv_utime)))

    def take(self) -> list[tuple[str, bytes]]:
        """What the node published since the last take()."""
        out, self.published = self.published, []
        return out
