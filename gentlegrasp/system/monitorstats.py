"""Traffic statistics and text tables for the bus monitor (tools/monitor.py), lcm-spy style.

Pure: every function takes the clock as an argument, so the numbers are exact in tests and the
monitor's --once output and its full-screen view are built from the same code.

Definitions (over a sliding window, default 2 s, always keeping the last two messages so that slow
channels still have a rate):
- rate_hz = (n - 1) / (t_last - t_first) over the n messages in the window; 0 once the channel has
  been silent for longer than max(window, 3 periods) (stale).
- period_s = 1 / rate_hz; jitter_s = standard deviation of the intervals; spread_s = max - min
  interval (what lcm-spy calls jitter); max_gap_s = the largest interval.
- bandwidth_Bps = bytes of the messages after the first / (t_last - t_first).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from gentlegrasp.comms.bus import decode as lcm_decode
from gentlegrasp.comms.channels import TYPES_BY_FINGERPRINT
from gentlegrasp.node.runtime import heartbeat_counters


@dataclass(frozen=True)
class Snapshot:
    count: int = 0  # messages since start (or reset)
    rate_hz: float = 0.0
    period_s: float = 0.0
    jitter_s: float = 0.0
    spread_s: float = 0.0
    max_gap_s: float = 0.0
    bandwidth_Bps: float = 0.0
    age_s: float | None = None  # since the last message; None = never seen
    stale: bool = False


class RateWindow:
    """Arrival times and sizes of one channel's messages over a sliding window."""

    def __init__(self, window_s: float = 2.0, max_events: int = 200_000) -> None:
        if window_s <= 0:
            raise ValueError("window_s must be > 0")
        self.window_s = window_s
        self.events: deque[tuple[float, int]] = deque(maxlen=max_events)
        self.count = 0
        self.bytes = 0

    def add(self, t: float, size: int) -> None:
        self.events.append((t, size))
        self.count += 1
        self.bytes += size
        self._trim(t)

    def _trim(self, now: float) -> None:
        ev = self.events
        cutoff = now - self.window_s
        while len(ev) > 2 and ev[0][0] < cutoff:
            ev.popleft()

    def snapshot(self, now: float) -> Snapshot:
        self._trim(now)
        ev = self.events
        if not ev:
            return Snapshot(count=self.count)
        age = now - ev[-1][0]
        if len(ev) < 2:
            return Snapshot(count=self.count, age_s=age)
        times = [t for t, _ in ev]
        span = times[-1] - times[0]
        if span <= 0:
            return Snapshot(count=self.count, age_s=age)
        intervals = [b - a for a, b in zip(times, times[1:], strict=False)]
        n = len(intervals)
        mean = span / n
        var = sum((x - mean) ** 2 for x in intervals) / n
        stale = age > max(self.window_s, 3 * mean)
        rate = 0.0 if stale else n / span
        bw = 0.0 if stale else sum(s for _, s in list(ev)[1:]) / span
        return Snapshot(
            count=self.count, rate_hz=rate, period_s=mean, jitter_s=math.sqrt(var),
            spread_s=max(intervals) - min(intervals), max_gap_s=max(intervals), bandwidth_Bps=bw,
            age_s=age, stale=stale,
        )


@dataclass
class ChannelState:
    name: str
    type_name: str = "?"
    window: RateWindow = field(default_factory=RateWindow)
    undecodable: int = 0
    last_error: str = ""
    latest_data: bytes = b""
    latest_msg: Any = None
    latest_t: float = 0.0


@dataclass(frozen=True)
class ChannelRow:
    name: str
    type_name: str
    stats: Snapshot
    undecodable: int


def short_type(type_name: str) -> str:
    return type_name.rpartition(".")[2]


class TrafficTable:
    """Every channel seen: type (by fingerprint), rate statistics, undecodable count, latest message.
    Not thread-safe; the monitor guards it with a lock."""

    def __init__(self, window_s: float = 2.0, types: dict[bytes, type] | None = None) -> None:
        self.window_s = window_s
        self.types = TYPES_BY_FINGERPRINT if types is None else types
        self.channels: dict[str, ChannelState] = {}

    def on_message(self, channel: str, data: bytes, t: float, decode: bool = True) -> ChannelState:
        st = self.channels.get(channel)
        if st is None:
            st = self.channels[channel] = ChannelState(channel, window=RateWindow(self.window_s))
        st.window.add(t, len(data))
        st.latest_data, st.latest_t = data, t
        cls = self.types.get(bytes(data[:8]))
        if cls is None:
            st.undecodable += 1
            st.type_name = "unknown"
            st.last_error = f"unknown fingerprint {bytes(data[:8]).hex()}"
            st.latest_msg = None
            return st
        st.type_name = f"{cls.__module__.split('.')[0]}.{cls.__name__}"
        if decode:
            try:
                st.latest_msg = lcm_decode(cls, data)
            except ValueError as exc:
                st.undecodable += 1
                st.last_error = str(exc)
                st.latest_msg = None
        return st

    def latest(self, channel: str) -> Any:
        """The decoded latest message of a channel (decoded now if it was not yet), or None."""
        st = self.channels.get(channel)
        if st is None:
            return None
        if st.latest_msg is None and st.latest_data:
            cls = self.types.get(bytes(st.latest_data[:8]))
            if cls is not None:
                try:
                    st.latest_msg = lcm_decode(cls, st.latest_data)
                except ValueError:
                    pass
        return st.latest_msg

    def rows(self, now: float) -> list[ChannelRow]:
        return [
            ChannelRow(st.name, st.type_name, st.window.snapshot(now), st.undecodable)
            for st in sorted(self.channels.values(), key=lambda s: s.name)
        ]

    def reset(self) -> None:
        for st in self.channels.values():
            st.window = RateWindow(self.window_s)
            st.undecodable = 0


# ----------------------------------------------------------------------------------------------
# text formatting (shared by --once and the full-screen view)
# ----------------------------------------------------------------------------------------------


def fmt_bytes_rate(bps: float) -> str:
    if bps >= 1e6:
        return f"{bps / 1e6:.2f} MB/s"
    if bps >= 1e3:
        return f"{bps / 1e3:.1f} kB/s"
    return f"{bps:.0f} B/s"


def fmt_age(age: float | None) -> str:
    if age is None:
        return "-"
    if age < 10:
        return f"{age:.1f}s"
    if age < 600:
        return f"{age:.0f}s"
    return f"{age / 60:.0f}m"


def _fit(text: str, width: int) -> str:
    if width <= 0:
        return ""
    return text if len(text) <= width else text[: max(0, width - 1)] + "~"


CHANNEL_HEADER = ("CHANNEL", "TYPE", "MSGS", "HZ", "PERIOD", "JITTER", "MAXGAP", "BANDWIDTH", "UNDEC", "AGE")


_COLUMN_W = {"MSGS": 8, "HZ": 7, "PERIOD": 8, "JITTER": 8, "MAXGAP": 8, "BANDWIDTH": 10, "UNDEC": 5, "AGE": 5}
_DROP_FIRST = ("MAXGAP", "PERIOD", "AGE")  # left out, in this order, when the screen is too narrow


def channel_table(rows: Sequence[ChannelRow], width: int = 120) -> list[str]:
    """The channel table as text lines (header first). The type column takes what width is left; on
    narrow screens MAXGAP, then PERIOD, then AGE are left out so that the rest stays readable."""
    name_w = min(28, max([7] + [len(r.name) for r in rows]))
    cols = list(CHANNEL_HEADER[2:])
    min_type = 12

    def need(cs: list[str]) -> int:
        return name_w + min_type + sum(_COLUMN_W[c] + 1 for c in cs) + 1

    for c in _DROP_FIRST:
        if need(cols) <= width:
            break
        cols.remove(c)
    type_w = max(8, min(26, width - need(cols) + min_type))

    def line(cells: dict[str, str]) -> str:
        parts = [_fit(cells["CHANNEL"], name_w).ljust(name_w), _fit(cells["TYPE"], type_w).ljust(type_w)]
        parts += [_fit(cells[c], _COLUMN_W[c]).rjust(_COLUMN_W[c]) for c in cols]
        return " ".join(parts)[:width]

    out = [line({c: c for c in CHANNEL_HEADER})]
    for r in rows:
        s = r.stats
        ms = lambda x: f"{x * 1e3:.1f}ms" if x else "-"  # noqa: E731
        out.append(line({
            "CHANNEL": r.name, "TYPE": short_type(r.type_name), "MSGS": str(s.count),
            "HZ": f"{s.rate_hz:.1f}" if not s.stale else "stale", "PERIOD": ms(s.period_s),
            "JITTER": ms(s.jitter_s), "MAXGAP": ms(s.max_gap_s), "BANDWIDTH": fmt_bytes_rate(s.bandwidth_Bps),
            "UNDEC": str(r.undecodable), "AGE": fmt_age(s.age_s),
        }))
    return out


def process_table(table: Any, now_utime: int | None = None, width: int = 120) -> list[str]:
    """A process_table_t as text lines."""
    if table is None:
        return ["(no PROCESS_TABLE yet: is the supervisor running?)"]
    head = f"supervisor on {table.host or '?'}, profile {table.profile or '?'}"
    if now_utime is not None and table.utime:
        head += f", {fmt_age((now_utime - table.utime) * 1e-6)} ago"
    out = [_fit(head, width)]
    hdr = (f"{'PROCESS':<20} {'STATE':<10} {'PID':>7} {'RESTARTS':>8} {'EXIT':>5} {'HB AGE':>7} "
           f"{'CPU%':>6} {'RSS MB':>7} {'UPTIME':>8}")
    out.append(hdr[:width])
    for p in table.processes:
        hb = "-" if p.heartbeat_age_s < 0 else f"{p.heartbeat_age_s:.1f}s"
        line = (f"{_fit(p.name, 20):<20} {_fit(p.state, 10):<10} {p.pid:>7} {p.restarts:>8} {p.exit_code:>5} "
                f"{hb:>7} {p.cpu_percent:>6.1f} {p.rss_bytes / 1e6:>7.1f} {p.uptime_s:>7.0f}s")
        out.append(line[:width])
    return out


HEARTBEAT_STATES = {0: "starting", 1: "ok", 2: "degraded", 3: "fault", 4: "stopping"}


def heartbeat_table(beats: Iterable[Any], now_utime: int, width: int = 120) -> list[str]:
    """Latest heartbeat of each process as text lines (sorted by name)."""
    beats = sorted(beats, key=lambda h: (h.name, h.host))
    if not beats:
        return ["(no HEARTBEAT yet)"]
    out = [f"{'NAME':<20} {'STATE':<9} {'PID':>7} {'AGE':>6} {'ERRORS':>6}  DETAIL / COUNTERS"[:width]]
    for h in beats:
        state = HEARTBEAT_STATES.get(h.state, str(h.state))
        counters = " ".join(f"{n}={v}" for n, v in heartbeat_counters(h).items())
        tail = " | ".join(x for x in (h.detail, counters) if x)
        line = (f"{_fit(h.name, 20):<20} {state:<9} {h.pid:>7} {fmt_age((now_utime - h.utime) * 1e-6):>6} "
                f"{h.errors:>6}  {tail}")
        out.append(_fit(line, width))
    return out


def _scalar(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, bytes | bytearray):
        head = bytes(v[:16]).hex(" ")
        return f"<{len(v)} bytes: {head}{' ...' if len(v) > 16 else ''}>"
    if isinstance(v, str):
        return repr(v)
    return str(v)


def message_lines(msg: Any, max_items: int = 16, indent: str = "") -> list[str]:
    """A decoded LCM message as an indented tree of 'field: value' lines (lcm-spy's object view)."""
    if msg is None:
        return [indent + "(nothing decoded)"]
    out: list[str] = []
    slots = getattr(msg, "__slots__", None)
    if slots is None:
        return [indent + _scalar(msg)]
    for name in slots:
        v = getattr(msg, name)
        if hasattr(v, "__slots__"):
            out.append(f"{indent}{name}:")
            out += message_lines(v, max_items, indent + "  ")
        elif isinstance(v, list | tuple):
            if v and hasattr(v[0], "__slots__"):
                for i, item in enumerate(v[:max_items]):
                    out.append(f"{indent}{name}[{i}]:")
                    out += message_lines(item, max_items, indent + "  ")
                if len(v) > max_items:
                    out.append(f"{indent}{name}: ... {len(v) - max_items} more")
            else:
                items = ", ".join(
                    ("[" + ", ".join(_scalar(y) for y in x) + "]") if isinstance(x, list | tuple) else _scalar(x)
                    for x in v[:max_items]
                )
                more = f", ... ({len(v)} items)" if len(v) > max_items else ""
                out.append(f"{indent}{name}: [{items}{more}]")
        else:
            out.append(f"{indent}{name}: {_scalar(v)}")
    return out
