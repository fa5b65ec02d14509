"""Bus monitor in the terminal, lcm-spy style: every channel's type, count, rate, jitter, bandwidth and
undecodable count; the decoded latest message of a selected channel; the supervisor's process table
(PROCESS_TABLE) and every process's heartbeat (HEARTBEAT).

    python tools/monitor.py [--channel NAME] [--lcm-url URL]          full screen (works over SSH)
    python tools/monitor.py --once [--seconds S] [--channel NAME]     listen S seconds, print, exit

Keys: Up/Down (or k/j) select a channel, PgUp/PgDn, Home/End, Tab switches the lower pane between the
selected channel's message and the processes (both are shown side by side on wide terminals),
r resets the counters, q quits.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import threading
import time
from typing import Any

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, BusError, now_utime
from gentlegrasp.comms.channels import HEARTBEAT, PROCESS_TABLE
from gentlegrasp.system import monitorstats as ms


class Monitor:
    """Listens to every channel in a background thread and keeps the statistics."""

    def __init__(self, url: str | None, window_s: float) -> None:
        self.bus = Bus(url, name="monitor")
        self.lock = threading.Lock()
        self.table = ms.TrafficTable(window_s)
        self.heartbeats: dict[tuple[str, str], Any] = {}
        self.process_tables: dict[str, Any] = {}  # by host: each host's launch.py publishes its own
        self.started = time.monotonic()
        self.bus.subscribe_bytes(".*", self._on_message, 10_000)  # every group
        self.bus.start_thread()

    def _on_message(self, channel: str, data: bytes) -> None:
        t = time.monotonic()
        with self.lock:
            st = self.table.on_message(channel, data, t)
            m = st.latest_msg
            if channel == HEARTBEAT and isinstance(m, msgs.heartbeat_t):
                self.heartbeats[(m.name, m.host)] = m
            elif channel == PROCESS_TABLE and isinstance(m, msgs.process_table_t):
                self.process_tables[m.host] = m

    def rows(self) -> list[ms.ChannelRow]:
        with self.lock:
            return self.table.rows(time.monotonic())

    def latest(self, channel: str) -> Any:
        with self.lock:
            return self.table.latest(channel)

    def message_view(self, channel: str | None, width: int) -> list[str]:
        if not channel:
            return ["(no channel selected)"]
        with self.lock:
            st = self.table.channels.get(channel)
            if st is None:
                return [f"{channel}: nothing received"]
            msg = self.table.latest(channel)
            age = ms.fmt_age(time.monotonic() - st.latest_t)
            lines = [f"{channel}  {st.type_name}  {len(st.latest_data)} bytes, {age} ago"]
            if msg is None:
                lines.append(f"undecodable: {st.last_error or 'unknown type'}")
                lines.append(ms._scalar(st.latest_data))  # noqa: SLF001 - raw bytes preview
            else:
                lines += ms.message_lines(msg)
        return [ms._fit(x, width) for x in lines]  # noqa: SLF001

    def process_view(self, width: int) -> list[str]:
        with self.lock:
            tables = [self.process_tables[h] for h in sorted(self.process_tables)] or [None]
            beats = list(self.heartbeats.values())
        now = now_utime()
        lines = [ln for pt in tables for ln in ms.process_table(pt, now, width)]
        return lines + [""] + ms.heartbeat_table(beats, now, width)

    def summary(self, rows: list[ms.ChannelRow]) -> str:
        rate = sum(r.stats.rate_hz for r in rows)
        bw = sum(r.stats.bandwidth_Bps for r in rows)
        return f"{len(rows)} channels, {rate:.0f} msg/s, {ms.fmt_bytes_rate(bw)}"

    def close(self) -> None:
        self.bus.close()


def print_once(mon: Monitor, channel: str | None, width: int) -> None:
    rows = mon.rows()
    print(f"== channels ({mon.summary(rows)}) ==")
    print("\n".join(ms.channel_table(rows, width)))
    print("\n== processes ==")
    print("\n".join(mon.process_view(width)))
    if channel:
        print(f"\n== latest {channel} ==")
        print("\n".join(mon.message_view(channel, width)))


def _putter(scr: Any, h: int, w: int) -> Any:
    """addnstr that clips to the screen and never raises (curses errors at the bottom-right cell)."""
    import curses

    def put(y: int, x: int, text: str, attr: int = 0) -> None:
        if 0 <= y < h and x < w:
            try:
                scr.addnstr(y, x, text, max(0, w - x - (1 if y == h - 1 else 0)), attr)
            except curses.error:
                pass

    return put


def run_curses(mon: Monitor, channel: str | None, url: str) -> None:
    import curses

    def ui(scr: Any) -> None:
        curses.curs_set(0)
        scr.timeout(250)
        try:
            curses.use_default_colors()
        except curses.error:
            pass
        selected = channel
        top = 0
        pane = "message"
        while True:
            rows = mon.rows()
            names = [r.name for r in rows]
            if names and selected not in names:
                selected = selected if selected and not names else names[0]
            idx = names.index(selected) if selected in names else 0
            h, w = scr.getmaxyx()
            scr.erase()
            put = _putter(scr, h, w)

            title = f" gentlegrasp monitor  {url}  |  {mon.summary(rows)}  |  Up/Down select  Tab pane  r reset  q quit"
            put(0, 0, title.ljust(w), curses.A_REVERSE)
            table = ms.channel_table(rows, w)
            list_h = max(3, min(len(rows), h // 2 - 2))
            if idx < top:
                top = idx
            elif idx >= top + list_h:
                top = idx - list_h + 1
            put(1, 0, table[0], curses.A_BOLD)
            for i, line in enumerate(table[1 + top:1 + top + list_h]):
                put(2 + i, 0, line, curses.A_REVERSE if top + i == idx else 0)
            y0 = 2 + list_h + 1
            wide = w >= 150
            if wide:
                half = w // 2
                left = mon.message_view(selected, half - 1)
                right = mon.process_view(w - half - 1)
                put(y0 - 1, 0, "-" * w)
                for i in range(h - y0):
                    if i < len(left):
                        put(y0 + i, 0, left[i])
                    if i < len(right):
                        put(y0 + i, half + 1, right[i])
            else:
                label = "message (Tab: processes)" if pane == "message" else "processes (Tab: message)"
                put(y0 - 1, 0, f"-- {label} ".ljust(w, "-"))
                lines = mon.message_view(selected, w) if pane == "message" else mon.process_view(w)
                for i, line in enumerate(lines[: h - y0]):
                    put(y0 + i, 0, line)
            scr.refresh()
            key = scr.getch()
            if key in (ord("q"), ord("Q"), 27):
                return
            if key in (curses.KEY_DOWN, ord("j")) and names:
                selected = names[min(len(names) - 1, idx + 1)]
            elif key in (curses.KEY_UP, ord("k")) and names:
                selected = names[max(0, idx - 1)]
            elif key == curses.KEY_NPAGE and names:
                selected = names[min(len(names) - 1, idx + list_h)]
            elif key == curses.KEY_PPAGE and names:
                selected = names[max(0, idx - list_h)]
            elif key == curses.KEY_HOME and names:
                selected = names[0]
            elif key == curses.KEY_END and names:
                selected = names[-1]
            elif key == ord("\t"):
                pane = "processes" if pane == "message" else "message"
            elif key in (ord("r"), ord("R")):
                with mon.lock:
                    mon.table.reset()

    os.environ.setdefault("ESCDELAY", "25")
    curses.wrapper(ui)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--once", action="store_true", help="listen, print the tables, exit")
    ap.add_argument("--seconds", type=float, default=2.0, help="how long --once listens (default 2)")
    ap.add_argument("--channel", default=None, help="channel whose latest message is shown")
    ap.add_argument("--window", type=float, default=2.0, help="statistics window, seconds")
    ap.add_argument("--width", type=int, default=0, help="--once line width (default: terminal width)")
    ap.add_argument("--lcm-url", default=None, help="LCM URL (default: $LCM_DEFAULT_URL)")
    args = ap.parse_args(argv)
    if args.channel and not re.fullmatch(r"[\x21-\x7e]{1,63}", args.channel):
        ap.error(f"not a channel name: {args.channel!r}")
    try:
        mon = Monitor(args.lcm_url, args.window)
    except BusError as exc:
        print(f"monitor: {exc}", file=sys.stderr)
        return 2
    try:
        if args.once:
            time.sleep(max(0.0, args.seconds))
            width = args.width or max(100, shutil.get_terminal_size((140, 40)).columns)
            print_once(mon, args.channel, width)
        else:
            if not sys.stdout.isatty():
                print("monitor: stdout is not a terminal; use --once for scripts", file=sys.stderr)
                return 2
            run_curses(mon, args.channel, mon.bus.url)
    except KeyboardInterrupt:
        pass
    finally:
        mon.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
