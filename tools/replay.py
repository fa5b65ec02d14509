"""Replay an MCAP log onto LCM: the recorded bytes, byte for byte, with the original timing.

    python tools/replay.py LOG [LOG ...] [--speed F | --fast] [--include RE ...] [--exclude RE ...]
                           [--rename IN=OUT ...] [--start S] [--duration S] [--loop] [--paused]
                           [--lcm-url URL]

LOG may be a file, several files of a rotated series (merged by log time) or a directory of them.
Timing follows log_time (receive time). --start/--duration are seconds from the first message of the
log. --paused waits for Enter or space (terminal) or SIGUSR1 (kill -USR1 PID) before the first
message; during playback SIGUSR1 or space pauses/resumes, q stops. Damaged files are replayed up to
what is intact; exit code 1 then (2 if nothing could be read).
Replaying onto a live system also replays HEARTBEAT / PROCESS_TABLE; --exclude 'HEARTBEAT|PROCESS_TABLE'
keeps the live supervisor's view clean.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import select
import signal
import sys
import threading
import time
from pathlib import Path

from gentlegrasp import logs
from gentlegrasp.comms.bus import Bus, BusError, resolve_url
from gentlegrasp.node.runtime import handle_signals_in_thread


class Control:
    """Pause/resume/stop shared by the signal handler, the keyboard thread and the play loop."""

    def __init__(self, paused: bool) -> None:
        self.running = threading.Event()
        if not paused:
            self.running.set()
        self.stopped = threading.Event()
        self.paused_total = 0.0  # seconds spent paused since play started (shifts the schedule)
        self._paused_at = time.monotonic() if paused else None
        self._lock = threading.Lock()

    def toggle(self) -> None:
        with self._lock:
            if self.running.is_set():
                self.running.clear()
                self._paused_at = time.monotonic()
                _say("paused (space/Enter or SIGUSR1 resumes)")
            else:
                if self._paused_at is not None:
                    self.paused_total += time.monotonic() - self._paused_at
                self._paused_at = None
                self.running.set()
                _say("playing")

    def stop(self) -> None:
        self.stopped.set()
        self.running.set()

    def wait_running(self) -> None:
        while not self.running.wait(0.1):
            pass


_QUIET = False


def _say(text: str) -> None:
    if not _QUIET:
        print(f"replay: {text}", file=sys.stderr, flush=True)


def _keyboard(ctl: Control) -> None:
    """Space/Enter toggles pause, q stops. main() puts a terminal in cbreak mode (and restores it)."""
    fd = sys.stdin.fileno()
    while not ctl.stopped.is_set():
        r, _, _ = select.select([fd], [], [], 0.2)
        if not r:
            continue
        ch = os.read(fd, 1)
        if not ch:
            return  # stdin closed
        if ch in (b" ", b"\n", b"\r"):
            ctl.toggle()
        elif ch in (b"q", b"Q"):
            ctl.stop()


class Lateness:
    """How late each message went out against its schedule: max and a bounded random sample."""

    def __init__(self, keep: int = 100_000) -> None:
        self.keep = keep
        self.n = 0
        self.max = 0.0
        self.sample: list[float] = []
        self._rng = random.Random(1)

    def add(self, x: float) -> None:
        self.n += 1
        self.max = max(self.max, x)
        if len(self.sample) < self.keep:
            self.sample.append(x)
        else:
            j = self._rng.randrange(self.n)
            if j < self.keep:
                self.sample[j] = x

    def percentile(self, q: float) -> float:
        if not self.sample:
            return 0.0
        s = sorted(self.sample)
        return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]


def parse_renames(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        src, sep, dst = it.partition("=")
        if not sep or not src or not dst:
            raise SystemExit(f"replay: error: --rename wants IN=OUT, got {it!r}")
        out[src] = dst
    return out


class Player:
    def __init__(self, args: argparse.Namespace, bus: Bus, ctl: Control) -> None:
        self.args = args
        self.bus = bus
        self.ctl = ctl
        try:
            self.include = [re.compile(r) for r in args.include]
            self.exclude = [re.compile(r) for r in args.exclude]
        except re.error as exc:
            raise SystemExit(f"replay: error: bad regex: {exc}") from None
        self.renames = parse_renames(args.rename)
        self._route: dict[str, str | None] = {}
        self.published = 0
        self.publish_errors = 0
        self.lateness = Lateness()
        self.problems: list[logs.LogProblem] = []

    def route(self, channel: str) -> str | None:
        """Output channel for a recorded channel, or None to skip it (cached per channel)."""
        if channel not in self._route:
            ok = (not self.include or any(r.fullmatch(channel) for r in self.include)) and not any(
                r.fullmatch(channel) for r in self.exclude
            )
            self._route[channel] = self.renames.get(channel, channel) if ok else None
        return self._route[channel]

    def _report(self, p: logs.LogProblem) -> None:
        if p not in self.problems:
            self.problems.append(p)
            _say(("warning: " if not p.lost_data else "error: ") + str(p))

    def play_once(self) -> None:
        a = self.args
        fast = a.fast
        speed = a.speed
        reader = logs.LogReader(a.logs, decode=False, on_problem=self._report)
        t_first = None
        start_ns = int(a.start * 1e9)
        end_ns = None if a.duration is None else start_ns + int(a.duration * 1e9)
        base_log = base_wall = None
        paused_base = 0.0
        for m in reader:
            if self.ctl.stopped.is_set():
                return
            if t_first is None:
                t_first = m.log_time_ns
            rel = m.log_time_ns - t_first
            if rel < start_ns:
                continue
            if end_ns is not None and rel > end_ns:
                return
            out = self.route(m.channel)
            if out is None:
                continue
            if base_log is None:
                self.ctl.wait_running()
                if self.ctl.stopped.is_set():
                    return
                base_log, base_wall = m.log_time_ns, time.monotonic()
                paused_base = self.ctl.paused_total
            if not fast:
                while True:
                    if not self.ctl.running.is_set():
                        self.ctl.wait_running()
                    if self.ctl.stopped.is_set():
                        return
                    target = base_wall + (self.ctl.paused_total - paused_base) + (
                        (m.log_time_ns - base_log) * 1e-9 / speed
                    )
                    dt = target - time.monotonic()
                    if dt <= 0:
                        break
                    time.sleep(min(dt, 0.1))
                self.lateness.add(-dt)
            try:
                self.bus.publish_raw(out, m.data)  # in the channel's group
                self.published += 1
            except OSError:
                self.publish_errors += 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, help="speed factor (2 = twice as fast)")
    g.add_argument("--fast", action="store_true", help="as fast as possible")
    ap.add_argument("--include", action="append", default=[], metavar="RE", help="only channels matching")
    ap.add_argument("--exclude", action="append", default=[], metavar="RE", help="skip channels matching")
    ap.add_argument("--rename", action="append", default=[], metavar="IN=OUT", help="publish IN as OUT")
    ap.add_argument("--start", type=float, default=0.0, help="seconds into the log to start at")
    ap.add_argument("--duration", type=float, default=None, help="seconds of log to play")
    ap.add_argument("--loop", action="store_true", help="play again and again")
    ap.add_argument("--paused", action="store_true", help="wait for Enter/space or SIGUSR1 to start")
    ap.add_argument("--lcm-url", default=None, help="LCM URL (default: $LCM_DEFAULT_URL)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    global _QUIET
    args = build_parser().parse_args(argv)
    _QUIET = args.quiet
    if args.speed <= 0:
        raise SystemExit("replay: error: --speed must be > 0")
    missing = [str(p) for p in args.logs if not p.exists()]
    if missing:
        print(f"replay: error: no such log: {', '.join(missing)}", file=sys.stderr)
        return 2
    url = resolve_url(args.lcm_url)
    try:
        bus = Bus(url, name="replay")
    except BusError as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        return 2
    ctl = Control(paused=args.paused)
    handle_signals_in_thread({signal.SIGUSR1: lambda _s: ctl.toggle(), signal.SIGTERM: lambda _s: ctl.stop()})
    stdin_tty = sys.stdin is not None and sys.stdin.isatty()
    old_tty = None
    if stdin_tty:
        import termios
        import tty

        try:
            old_tty = termios.tcgetattr(sys.stdin.fileno())
            tty.setcbreak(sys.stdin.fileno())
        except termios.error:
            old_tty = None
    if stdin_tty or args.paused:
        try:
            threading.Thread(target=_keyboard, args=(ctl,), daemon=True).start()
        except (OSError, ValueError):
            pass
    if args.paused:
        _say(f"paused before the first message: press Enter/space, or kill -USR1 {os.getpid()}")
    player = Player(args, bus, ctl)
    t0 = time.monotonic()
    try:
        while True:
            player.play_once()
            if not args.loop or ctl.stopped.is_set() or player.published == 0:
                break
    except KeyboardInterrupt:
        pass
    finally:
        ctl.stopped.set()
        if old_tty is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, old_tty)
    dt = time.monotonic() - t0
    rate = player.published / dt if dt > 0 else 0.0
    late = player.lateness
    _say(
        f"published {player.published} messages in {dt:.2f} s ({rate:.0f} msg/s)"
        + (f"; lateness p50 {late.percentile(0.5) * 1e3:.2f} ms, p99 {late.percentile(0.99) * 1e3:.2f} ms, "
           f"max {late.max * 1e3:.2f} ms" if late.n else "")
        + (f"; {player.publish_errors} publish errors" if player.publish_errors else "")
    )
    if any(p.kind == "unreadable" for p in player.problems) and player.published == 0:
        return 2
    return 1 if any(p.lost_data for p in player.problems) or player.publish_errors else 0


if __name__ == "__main__":
    sys.exit(main())
