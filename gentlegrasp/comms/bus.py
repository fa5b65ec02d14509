"""The LCM bus layer: open a bus, typed publish/subscribe, counted decode failures, utime helpers.

A message that does not decode (wrong fingerprint, truncated) is counted per channel and logged
at a bounded rate; it never raises into a process loop.
"""

from __future__ import annotations

import logging
import os
import re
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import lcm

from gentlegrasp.comms import clock, udpm

from .channels import GROUPS, MAIN, SAFETY, SERVE_ORDER, group_of, groups_for_pattern

DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"
log = logging.getLogger("gentlegrasp.comms.bus")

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


def _test_clock_offset_us() -> int:
    """FOR TESTS ONLY: GENTLEGRASP_TEST_CLOCK_OFFSET_MS=N makes every utime this process stamps N ms off
    (a host whose clock is off; Linux time namespaces cannot offset CLOCK_REALTIME). docs/multihost.md."""
    text = os.environ.get("GENTLEGRASP_TEST_CLOCK_OFFSET_MS", "")
    try:
        return round(float(text) * 1000) if text else 0
    except ValueError:
        raise SystemExit(f"GENTLEGRASP_TEST_CLOCK_OFFSET_MS must be a number of ms (tests only), got {text!r}") \
            from None


_CLOCK_OFFSET_US = _test_clock_offset_us()


def now_utime() -> int:
    """The run's time as LCM utime (integer microseconds since the epoch): wall time, unless a simulated run
    is slower than real time (comms/clock.py)."""
    return time.time_ns() // 1000 + _CLOCK_OFFSET_US


def utime_to_s(utime: int) -> float:
    return utime * 1e-6


def age_s(utime: int, now: int | None = None) -> float:
    """Seconds since utime (negative if utime is in the future, e.g. clock skew)."""
    return ((now_utime() if now is None else now) - utime) * 1e-6


SAFETY_RX_PRIORITY = 60  # above every process's own (controller 50): the thread only passes ESTOPs on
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


def group_url(url: str, group: str) -> str:
    """The URL of one channel group (channels.GROUPS): a udpm URL with its port raised by the group's
    index (LCM's default 7667 for main, 7668 hand_state, ... 7679 grasp_slip_state), same address, ttl
    and options. The port, not the address, must differ: on Linux a socket bound to a port receives
    that port's datagrams of every group joined on the host. Other providers (memq://, file://) carry
    every group in one instance."""
    parts = urlsplit(url)
    if parts.scheme != "udpm" or group == MAIN:
        return url
    host, _, port = parts.netloc.rpartition(":")
    if not host:
        host, port = parts.netloc or "239.255.76.67", "7667"
    try:
        p = int(port) + GROUPS.index(group)
    except ValueError:
        raise BusError(f"cannot read the port of LCM URL {url!r}") from None
    if p > 65535:
        raise BusError(f"LCM URL {url!r}: the {group} group needs port {p}; choose a port below {65536 - len(GROUPS)}")
    return urlunsplit(parts._replace(netloc=f"{host}:{p}"))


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


class Subscription:
    """One subscription, joined in every group its channel regex needs (one LCM subscription each, or one
    entry of the polled dispatch table)."""

    def __init__(self, parts: list[tuple[Any, Any]]) -> None:
        self.parts = parts  # (lcm.LCM, lcm subscription) or (None, _PolledSub)

    def set_queue_capacity(self, n: int) -> None:
        for lc, sub in self.parts:
            if lc is not None:  # a polled subscription's queue is its socket's receive buffer
                sub.set_queue_capacity(n)


@dataclass
class _PolledSub:
    pattern: re.Pattern
    handler: Callable[[str, bytes], None]
    group: str


RECEIVE_MODES = ("poll", "thread")


class Bus:
    """The system's LCM groups (channels.GROUPS) behind one interface: typed publish/subscribe routed by
    the channel table, decode-failure accounting, and handling that serves the safety group first.

    Publishing goes through one LCM instance per group. Receiving has two modes:

    * ``poll`` (the default for udpm:// URLs): a socket per subscribed group (gentlegrasp.comms.udpm), read by
      the process's own loop in handle()/drain(). No receive thread and no wake-up per datagram: a
      process reads its messages when its loop is ready for them (a control cycle, a physics step, a
      frame). An ESTOP waits in the safety group's socket until the next drain, which every actuator
      loop makes at least once a cycle, and handle() serves that group first.
    * ``thread``: LCM's own receivers (a thread per group that queues subscribed messages); the only mode
      for other providers (memq://, file://). safety_priority > 0 then runs the safety group's receive
      thread at that SCHED_FIFO priority, so that an ESTOP is taken off the socket however busy the
      machine is."""

    def __init__(self, url: str | None = None, name: str = "", safety_priority: int = 0,
                 receive: str = "poll", arrival_times: bool = False) -> None:
        if receive not in RECEIVE_MODES:
            raise ValueError(f"receive must be one of {RECEIVE_MODES}, got {receive!r}")
        self.url = resolve_url(url)
        self.name = name
        self.safety_priority = safety_priority
        self.polled = receive == "poll" and urlsplit(self.url).scheme == "udpm"
        self.safety_note = "safety group read by the process's own loop (no receive thread)" if self.polled else ""
        self._by_url: dict[str, Any] = {}
        self._by_channel: dict[str, Any] = {}
        self._active: list[tuple[int, Any]] = []  # (GROUPS rank, instance) with a subscription, safety first
        self._instance(MAIN)  # opened now: a URL LCM cannot open fails here, not at the first publish
        self.stats: dict[str, ChannelStats] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # polled receiving
        self._receivers: dict[str, udpm.UdpmReceiver] = {}
        self._rx_order: list[tuple[str, udpm.UdpmReceiver]] = []  # (group, receiver), safety first
        self._polled: list[_PolledSub] = []
        self._dispatch: dict[tuple[str, str], list[Callable[[str, bytes], None]]] = {}  # (group, channel)
        self.malformed_logged = 0.0
        self._arrival_times = arrival_times
        self.arrival_ns = 0  # polled, arrival_times: the kernel's arrival time of the message being handled

    def _instance(self, group: str) -> Any:
        url = group_url(self.url, group)
        lc = self._by_url.get(url)
        if lc is None:
            try:
                lc = self._by_url[url] = lcm.LCM(with_recv_buffer(url, RECV_BUF_BYTES))
            except RuntimeError as exc:
                raise BusError(MULTICAST_HELP.format(url=url)) from exc
        return lc

    # -- publishing -------------------------------------------------------------------------
    def _publisher(self, channel: str) -> Any:
        lc = self._by_channel.get(channel)
        if lc is None:
            lc = self._by_channel[channel] = self._instance(group_of(channel))
        return lc

    def publish(self, channel: str, msg: Any) -> None:
        self._publisher(channel).publish(channel, msg.encode())

    def publish_raw(self, channel: str, data: bytes) -> None:
        self._publisher(channel).publish(channel, data)

    # -- subscribing ------------------------------------------------------------------------
    def subscribe(
        self, channel: str, msg_type: type, callback: Callable[[Any, str, int], None], queue: int = 30
    ) -> Subscription:
        """Call callback(msg, channel, recv_utime) for each message that decodes as msg_type.

        channel is an LCM regex (a plain name matches itself). Undecodable data is counted.
        """

        def handler(ch: str, data: bytes) -> None:
            st = self.stats.get(ch)
            if st is None:
                st = self.stats[ch] = ChannelStats()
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

        return self.subscribe_bytes(channel, handler, queue)

    def subscribe_bytes(self, channel: str, handler: Callable[[str, bytes], None], queue: int) -> Subscription:
        """handler(channel, data) for every message on channels matching the regex, in every group."""
        if self.polled:
            return self._subscribe_polled(channel, handler)
        parts: list[tuple[Any, Any]] = []
        for group in groups_for_pattern(channel):
            lc = self._instance(group)
            if any(lc is p[0] for p in parts):  # one provider carries several groups (memq://)
                continue
            first = all(lc is not a[1] for a in self._active)
            if group == SAFETY and first and self.safety_priority > 0:
                sub = self._subscribe_realtime(lc, channel, handler)
            else:
                sub = lc.subscribe(channel, handler)
            if sub is None:  # LCM can refuse under heavy load, without a reason
                raise BusError(f"LCM refused the subscription to {channel!r} on {group_url(self.url, group)}")
            sub.set_queue_capacity(queue)
            parts.append((lc, sub))
            if first:
                self._active.append((SERVE_ORDER.index(group), lc))
                self._active.sort(key=lambda a: a[0])  # safety first
        return Subscription(parts)

    def _subscribe_polled(self, channel: str, handler: Callable[[str, bytes], None]) -> Subscription:
        try:
            pattern = re.compile(channel)
        except re.error as exc:
            raise BusError(f"bad channel regex {channel!r}: {exc}") from None
        parts: list[tuple[Any, Any]] = []
        for group in groups_for_pattern(channel):
            self._receiver(group)
            sub = _PolledSub(pattern, handler, group)
            self._polled.append(sub)
            parts.append((None, sub))
        self._dispatch.clear()
        return Subscription(parts)

    def _receiver(self, group: str) -> udpm.UdpmReceiver:
        rx = self._receivers.get(group)
        if rx is None:
            url = with_recv_buffer(group_url(self.url, group), RECV_BUF_BYTES)
            try:
                rx = self._receivers[group] = udpm.UdpmReceiver(url, timestamps=self._arrival_times)
            except OSError as exc:
                raise BusError(f"cannot receive on {url}: {exc.strerror or exc}\n"
                               + MULTICAST_HELP.format(url=url)) from exc
            self._rx_order = [(g, self._receivers[g]) for g in SERVE_ORDER if g in self._receivers]
            if group == MAIN:
                self._self_test(rx)
        return rx

    def _self_test(self, rx: udpm.UdpmReceiver) -> None:
        """As LCM does on its first subscription: a message sent to the group must come back, or the host
        has no multicast route (the message names the fix)."""
        token = f"{os.getpid()}-{time.monotonic_ns()}".encode()
        self._instance(MAIN).publish("LCM_SELF_TEST", token)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            select.select([rx.fileno()], [], [], 0.05)
            for ch, data, _ns in rx.read(1000):
                if ch == "LCM_SELF_TEST" and data == token:
                    return
        raise BusError(MULTICAST_HELP.format(url=self.url))

    def _deliver(self, group: str, ch: str, data: bytes) -> int:
        """Hand one message of a group's socket to the subscriptions of that group that match it."""
        hs = self._dispatch.get((group, ch))
        if hs is None:
            hs = self._dispatch[(group, ch)] = [
                s.handler for s in self._polled if s.group == group and s.pattern.fullmatch(ch)]
        for h in hs:
            h(ch, data)
        return 1 if hs else 0

    def _subscribe_realtime(self, lc: Any, channel: str, handler: Callable[[str, bytes], None]) -> Any:
        """Subscribe from a helper thread at SCHED_FIFO safety_priority: LCM's receive thread, started by
        this first subscription, inherits the helper's scheduling (and no other thread is touched)."""
        out: dict[str, Any] = {}

        def tids() -> set[str]:
            try:
                return set(os.listdir("/proc/self/task"))
            except OSError:  # not Linux: the thread cannot be named (nor, here, made real-time)
                return set()

        def run() -> None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.safety_priority))
            except (PermissionError, OSError, AttributeError) as exc:
                out["error"] = getattr(exc, "strerror", None) or str(exc)
            before = tids()
            out["sub"] = lc.subscribe(channel, handler)
            out["tids"] = sorted(int(t) for t in tids() - before)

        t = threading.Thread(target=run, name="safety-subscribe")
        t.start()
        t.join()
        fifo = []
        for tid in out.get("tids", []):
            try:
                if os.sched_getscheduler(tid) == os.SCHED_FIFO:
                    fifo.append(tid)
            except (OSError, AttributeError):
                pass
        if fifo:
            self.safety_note = f"safety receive thread (tid {fifo[0]}) SCHED_FIFO {self.safety_priority}"
        else:
            why = out.get("error", "not inherited")
            self.safety_note = f"safety receive thread on normal scheduling (no SCHED_FIFO: {why})"
            log.warning("%s", self.safety_note)
        return out.get("sub")

    def subscribe_raw(self, channel: str, callback: Callable[[str, bytes, int], None], queue: int = 1000) -> Any:
        """callback(channel, data, recv_utime) for every message on matching channels."""

        def handler(ch: str, data: bytes) -> None:
            callback(ch, data, now_utime())

        return self.subscribe_bytes(channel, handler, queue)

    def unsubscribe(self, sub: Subscription) -> None:
        for lc, s in sub.parts:
            if lc is None:
                self._polled = [p for p in self._polled if p is not s]
                self._dispatch.clear()
            else:
                lc.unsubscribe(s)

    def _undecodable(self, ch: str, st: ChannelStats, err: str) -> None:
        st.undecodable += 1
        st.last_error = err
        now = time.monotonic()
        if now - st.last_logged > 1.0:  # bounded: one line a second per channel
            st.last_logged = now
            log.warning("%s: dropped undecodable message (%d so far): %s", ch, st.undecodable, err)

    @property
    def undecodable(self) -> int:
        return sum(s.undecodable for s in self.stats.values()) + self.malformed

    @property
    def malformed(self) -> int:
        """Datagrams on our ports that were not LCM's (polled mode), or fragmented messages never completed."""
        return sum(r.reassembler.malformed for r in self._receivers.values())

    # -- handling ---------------------------------------------------------------------------
    def handle(self, timeout_s: float = 0.0) -> bool:
        """Wait up to timeout_s for a message and handle what is waiting (polled mode: everything waiting
        in the first group that has any; thread mode: one message); True if one was handled. The safety
        group is served first.

        A signal arriving during the wait (EINTR) is not an error: it returns False."""
        if self.polled:
            return self._handle_polled(timeout_s)
        act = self._active
        try:
            if len(act) == 1:
                return act[0][1].handle_timeout(max(0, int(clock.wall_s(timeout_s) * 1000))) > 0
            if not act:
                if timeout_s > 0:
                    time.sleep(timeout_s)
                return False
            ready, _, _ = select.select([lc.fileno() for _, lc in act], [], [], max(0.0, timeout_s))
            for _, lc in act:
                if lc.fileno() in ready:
                    return lc.handle_timeout(0) > 0
            return False
        except OSError:
            return False

    def _handle_polled(self, timeout_s: float) -> bool:
        if not self._rx_order:
            if timeout_s > 0:
                time.sleep(timeout_s)
            return False
        try:
            ready, _, _ = select.select([rx for _, rx in self._rx_order], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return False
        for group, rx in self._rx_order:  # the first ready group only, safety first (drain() takes the rest)
            if rx in ready:
                return self._read(group, rx, 1_000_000) > 0
        return False

    def _read(self, group: str, rx: udpm.UdpmReceiver, limit: int) -> int:
        n = 0
        try:
            msgs_ = rx.read(limit)
        except OSError as exc:
            log.error("receive on %s failed: %s", rx.url, exc)
            return 0
        for ch, data, ns in msgs_:
            self.arrival_ns = clock.run_ns(ns) if ns else 0
            n += self._deliver(group, ch, data)
        if rx.reassembler.malformed and time.monotonic() - self.malformed_logged > 1.0:
            self.malformed_logged = time.monotonic()
            log.warning("dropped %d malformed datagrams on %s so far (%s)", rx.reassembler.malformed, rx.url,
                        rx.reassembler.last_error)
        return n

    def drain(self, limit: int = 1000) -> int:
        """Handle what is already waiting (never blocks); returns how many messages were handled. The
        safety group is drained first. The cap bounds one call's time in a 1 kHz loop during a flood (in
        polled mode it counts datagrams read, matching or not); a caller that judges ages from what it
        read (the executive, after a stall) must pass a limit above the backlog."""
        if self.polled:
            order = self._rx_order
            if len(order) > 1:  # one select for all the groups, then read only those with datagrams
                try:
                    ready = select.select([rx for _, rx in order], [], [], 0)[0]
                except (OSError, ValueError):
                    ready = [rx for _, rx in order]
                order = [(g, rx) for g, rx in order if rx in ready]
            n = 0
            for group, rx in order:
                n += self._read(group, rx, limit)
            return n
        n = 0
        for _, lc in self._active:
            try:
                while n < limit and lc.handle_timeout(0) > 0:
                    n += 1
            except OSError:
                pass
        return n

    def kernel_dropped(self) -> int | None:
        """Datagrams of the subscribed groups that the kernel dropped because a socket's buffer was full
        (this process read too late); None when the sockets cannot tell (arrival_times off, not Linux,
        or LCM's own receivers)."""
        rxs = [rx for _, rx in self._rx_order] if self.polled else []
        if not rxs or not all(rx.counts_drops for rx in rxs):
            return None
        return sum(rx.kernel_dropped for rx in rxs)

    def receive_buffers(self) -> list[tuple[str, int, int]]:
        """(group, bytes asked, bytes granted) of each subscribed group's socket (polled receivers only:
        LCM's own do not tell); granted < asked when net.core.rmem_max capped the request."""
        if not self.polled:
            return []
        return [(g, rx.rcvbuf_asked, rx.rcvbuf_bytes) for g, rx in self._rx_order]

    def filenos(self) -> list[int]:
        """The descriptors to select on: readable when a subscribed group has a message waiting."""
        if self.polled:
            return [rx.fileno() for _, rx in self._rx_order]
        return [lc.fileno() for _, lc in self._active]

    def safety_filenos(self) -> list[int]:
        """The descriptor(s) readable when an ESTOP is waiting (a loop may sleep on these alone)."""
        if self.polled:
            rx = self._receivers.get(SAFETY)
            return [rx.fileno()] if rx is not None else []
        lc = self._by_url.get(group_url(self.url, SAFETY))
        return [lc.fileno()] if lc is not None and any(lc is a[1] for a in self._active) else []

    def start_thread(self) -> None:
        """Handle messages in a background thread (callbacks then run in that thread)."""
        if self._thread:
            return

        def run() -> None:
            while not self._stop.is_set():
                if self.handle(0.05):
                    self.drain()

        self._thread = threading.Thread(target=run, name=f"lcm-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=1.0)
            self._thread = None
        for rx in self._receivers.values():
            rx.close()
        self._receivers.clear()
        self._rx_order = []


class Latest:
    """Keeps the newest message of each subscribed channel with its receive time (thread-safe).

    A channel tracked with ``lazy=True`` keeps the newest message's bytes and decodes them only when
    get() asks: a reader that looks at a 1 kHz channel 100 times a second decodes 100 messages, not
    1,000. An undecodable newest message is counted and logged as the bus does, and get() then gives
    the newest message that did decode.
    """

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self._lock = threading.Lock()
        self._msgs: dict[str, tuple[Any, int]] = {}
        self._raw: dict[str, tuple[type, bytes, int]] = {}  # lazy channels: newest bytes not yet decoded
        self.counts: dict[str, int] = {}

    def track(self, channel: str, msg_type: type, lazy: bool = False) -> Latest:
        if lazy:
            def on_bytes(ch: str, data: bytes) -> None:
                recv = now_utime()
                self.bus.stats.setdefault(ch, ChannelStats()).received += 1
                with self._lock:
                    self._raw[ch] = (msg_type, data, recv)
                    self.counts[ch] = self.counts.get(ch, 0) + 1

            self.bus.subscribe_bytes(re.escape(channel), on_bytes, 1000)
            return self

        def cb(msg: Any, ch: str, recv: int) -> None:
            with self._lock:
                self._msgs[ch] = (msg, recv)
                self.counts[ch] = self.counts.get(ch, 0) + 1

        self.bus.subscribe(re.escape(channel), msg_type, cb)
        return self

    def get(self, channel: str) -> tuple[Any, int] | tuple[None, None]:
        with self._lock:
            raw = self._raw.pop(channel, None)
            if raw is not None:
                msg_type, data, recv = raw
                try:
                    self._msgs[channel] = (decode(msg_type, data), recv)
                except ValueError as exc:
                    self.bus._undecodable(channel, self.bus.stats.setdefault(channel, ChannelStats()), str(exc))
            return self._msgs.get(channel, (None, None))
