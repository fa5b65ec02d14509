"""The LCM bus layer: open a bus, typed publish/subscribe, counted decode failures, utime helpers.

A message that does not decode (wrong fingerprint, truncated) is counted per channel and logged
at a bounded rate; it never raises into a process loop.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import lcm

DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"
log = logging.getLogger("gentlegrasp.bus")

MULTICAST_HELP = """\
LCM could not open {url!r}: no usable multicast route.
On Linux, route multicast through loopback (this host only):
    sudo ip link set lo multicast on
    sudo ip route add 224.0.0.0/4 dev lo
or run inside a private network namespace (tools/netns.sh COMMAND), or choose another
transport with LCM_DEFAULT_URL (e.g. memq:// for a single process).
To span several hosts use ttl=1 on a LAN whose switches pass multicast."""


class BusError(RuntimeError):
    """The bus could not be opened; the message says how to fix it."""


def now_utime() -> int:
    """Wall-clock time as LCM utime (integer microseconds since the epoch)."""
    return time.time_ns() // 1000


def utime_to_s(utime: int) -> float:
    return utime * 1e-6


def age_s(utime: int, now: int | None = None) -> float:
    """Seconds since utime (negative if utime is in the future, e.g. clock skew)."""
    return ((now_utime() if now is None else now) - utime) * 1e-6


RECV_BUF_BYTES = 2 * 1024 * 1024  # per process: seconds of the simulated system's ~2,600 messages/s


def with_recv_buffer(url: str, size: int) -> str:
    """A udpm URL with recv_buf_size set (unless the URL already sets it). LCM's default socket buffer
    (the kernel's 208 KiB) holds well under a second of this system's traffic: a process starved for
    longer loses datagrams, and the lost one can be the single ESTOP message."""
    parts = urlsplit(url)
    if parts.scheme != "udpm" or size <= 0:
        return url
    q = dict(parse_qsl(parts.query))
    q.setdefault("recv_buf_size", str(size))
    return urlunsplit(parts._replace(query=urlencode(q)))


def resolve_url(url: str | None = None) -> str:
    """An explicit URL, else LCM_DEFAULT_URL (LCM's own convention), else LCM's default."""
    return url or os.environ.get("LCM_DEFAULT_URL") or DEFAULT_URL


def decode(msg_type: type, data: bytes) -> Any:
    """Decode with a clear ValueError for a wrong fingerprint or truncated data."""
    try:
        return msg_type.decode(data)
    except ValueError:
        raise
    except Exception as exc:  # struct.error on truncation, IndexError, UnicodeDecodeError
        raise ValueError(f"cannot decode {msg_type.__name__}: {exc}") from exc


@dataclass
class ChannelStats:
    received: int = 0
    undecodable: int = 0
    last_error: str = ""
    last_logged: float = field(default=0.0)


class Bus:
    """One LCM instance with typed subscriptions and decode-failure accounting."""

    def __init__(self, url: str | None = None, name: str = "") -> None:
        self.url = resolve_url(url)
        self.name = name
        try:
            self.lc = lcm.LCM(with_recv_buffer(self.url, RECV_BUF_BYTES))
        except RuntimeError as exc:
            raise BusError(MULTICAST_HELP.format(url=self.url)) from exc
        self.stats: dict[str, ChannelStats] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- publishing -------------------------------------------------------------------------
    def publish(self, channel: str, msg: Any) -> None:
        self.lc.publish(channel, msg.encode())

    def publish_raw(self, channel: str, data: bytes) -> None:
        self.lc.publish(channel, data)

    # -- subscribing ------------------------------------------------------------------------
    def subscribe(
        self, channel: str, msg_type: type, callback: Callable[[Any, str, int], None], queue: int = 30
    ) -> Any:
        """Call callback(msg, channel, recv_utime) for each message that decodes as msg_type.

        channel is an LCM regex (a plain name matches itself). Undecodable data is counted.
        """

        def handler(ch: str, data: bytes) -> None:
            st = self.stats.setdefault(ch, ChannelStats())
            st.received += 1
            recv = now_utime()
            try:
                msg = decode(msg_type, data)
            except ValueError as exc:
                self._undecodable(ch, st, str(exc))
                return
            try:
                callback(msg, ch, recv)
            except Exception:  # a bug in one handler must not kill the process loop
                log.exception("handler for %s failed", ch)

        return self._subscribe(channel, handler, queue)

    def _subscribe(self, channel: str, handler: Callable[[str, bytes], None], queue: int) -> Any:
        sub = self.lc.subscribe(channel, handler)
        if sub is None:  # seen once under heavy load; LCM gives no reason
            raise BusError(f"LCM refused the subscription to {channel!r} on {self.url}")
        sub.set_queue_capacity(queue)
        return sub

    def subscribe_raw(self, channel: str, callback: Callable[[str, bytes, int], None], queue: int = 1000) -> Any:
        """callback(channel, data, recv_utime) for every message on matching channels."""

        def handler(ch: str, data: bytes) -> None:
            callback(ch, data, now_utime())

        return self._subscribe(channel, handler, queue)

    def unsubscribe(self, sub: Any) -> None:
        self.lc.unsubscribe(sub)

    def _undecodable(self, ch: str, st: ChannelStats, err: str) -> None:
        st.undecodable += 1
        st.last_error = err
        now = time.monotonic()
        if now - st.last_logged > 1.0:  # bounded: one line a second per channel
            st.last_logged = now
            log.warning("%s: dropped undecodable message (%d so far): %s", ch, st.undecodable, err)

    @property
    def undecodable(self) -> int:
        return sum(s.undecodable for s in self.stats.values())

    # -- handling ---------------------------------------------------------------------------
    def handle(self, timeout_s: float = 0.0) -> bool:
        """Handle at most one message, waiting up to timeout_s; True if one was handled.

        A signal arriving during the wait (EINTR) is not an error: it returns False."""
        try:
            return self.lc.handle_timeout(max(0, int(timeout_s * 1000))) > 0
        except OSError:
            return False

    def drain(self, limit: int = 1000) -> int:
        """Handle what is already waiting, at most limit messages (never blocks); returns how many. The
        cap bounds one call's time in a 1 kHz loop during a flood; a caller that judges ages from what it
        read (the executive, after a stall) must pass a limit above the backlog."""
        n = 0
        while n < limit and self.handle(0):
            n += 1
        return n

    def fileno(self) -> int:
        return self.lc.fileno()

    def start_thread(self) -> None:
        """Handle messages in a background thread (callbacks then run in that thread)."""
        if self._thread:
            return

        def run() -> None:
            while not self._stop.is_set():
                self.handle(0.05)

        self._thread = threading.Thread(target=run, name=f"lcm-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=1.0)
            self._thread = None


class Latest:
    """Keeps the newest message of each subscribed channel with its receive time (thread-safe)."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self._lock = threading.Lock()
        self._msgs: dict[str, tuple[Any, int]] = {}
        self.counts: dict[str, int] = {}

    def track(self, channel: str, msg_type: type) -> Latest:
        def cb(msg: Any, ch: str, recv: int) -> None:
            with self._lock:
                self._msgs[ch] = (msg, recv)
                self.counts[ch] = self.counts.get(ch, 0) + 1

        self.bus.subscribe(re.escape(channel), msg_type, cb)
        return self

    def get(self, channel: str) -> tuple[Any, int] | tuple[None, None]:
        with self._lock:
            return self._msgs.get(channel, (None, None))
