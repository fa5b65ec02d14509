"""What every process shell shares: signal-driven stop, heartbeat, a fixed-rate loop keeper."""

from __future__ import annotations

import argparse
import gc
import logging
import os
import select
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import clock
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import HEARTBEAT

STATE_NAMES = {
    msgs.heartbeat_t.STARTING: "starting",
    msgs.heartbeat_t.OK: "ok",
    msgs.heartbeat_t.DEGRADED: "degraded",
    msgs.heartbeat_t.FAULT: "fault",
    msgs.heartbeat_t.STOPPING: "stopping",
}


class StopFlag:
    """Set by SIGINT/SIGTERM so loops end cleanly; a second signal exits at once.

    The signal handler takes no lock. Python runs it in the main thread between two bytecodes, which
    may be inside this flag's own wait: a threading.Event's set() there deadlocks on the lock that its
    wait() holds, and the process then ignores every further SIGINT and SIGTERM. So the handler sets a
    plain attribute and writes a byte into a pipe, and wait() selects on the pipe."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._set = False
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)

    def install(self) -> StopFlag:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._on_signal)
        return self

    def set(self) -> None:
        """Stop (from any thread, or a signal handler): every wait() returns, now and from now on."""
        self._set = True
        try:
            os.write(self._w, b"\0")  # never read: the pipe stays readable
        except BlockingIOError:
            pass  # already full of earlier bytes: readable anyway

    def _on_signal(self, signum: int, _frame: object) -> None:
        if self._set:
            os._exit(128 + signum)
        self.signum = signum
        self.set()

    def __bool__(self) -> bool:
        return self._set

    def wait(self, timeout: float) -> bool:
        """Sleep up to timeout s or until set; True if set."""
        if not self._set:
            select.select([self._r], [], [], max(0.0, timeout))
        return self._set


def handle_signals_in_thread(handlers: dict[int, Callable[[int], None]]) -> None:
    """Run each signal's handler in a thread, not in the signal handler itself: Python runs a signal
    handler in the main thread between two bytecodes, possibly while that thread holds a lock the
    handler's work needs (a threading.Event's, inside its wait), which deadlocks. The handler only
    writes the signal's number into a pipe; a daemon thread reads it and calls handlers[signum](signum)."""
    r, w = os.pipe()
    os.set_blocking(w, False)

    def on_signal(signum: int, _frame: object) -> None:
        try:
            os.write(w, bytes([signum]))
        except BlockingIOError:
            pass  # 64 KB of signals not yet handled: this one can wait for them

    def run() -> None:
        while True:
            for signum in os.read(r, 64):
                handlers[signum](signum)

    threading.Thread(target=run, name="signals", daemon=True).start()
    for signum in handlers:
        signal.signal(signum, on_signal)


class GcWatch:
    """Counts the cyclic garbage collector's pauses (a full collection of a large heap stops the
    process's Python for tens of ms: a real-time loop must know). Installed by Heartbeat, reported
    in its counters: gc_full (generation-2 collections), gc_max_us (the longest pause of any
    generation), gc_over_1ms (pauses longer than 1 ms)."""

    def __init__(self) -> None:
        self.full = 0
        self.max_us = 0
        self.over_1ms = 0
        self._t0 = 0.0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        us = int((time.perf_counter() - self._t0) * 1e6)
        if us > self.max_us:
            self.max_us = us
        if us > 1000:
            self.over_1ms += 1
        if info.get("generation") == 2:
            self.full += 1

    def counters(self) -> dict[str, int]:
        return {"gc_full": self.full, "gc_max_us": self.max_us, "gc_over_1ms": self.over_1ms}


def heartbeat_counters(hb: msgs.heartbeat_t) -> dict[str, int]:
    """A heartbeat's counters by name (the message carries names and values as two arrays)."""
    return dict(zip(hb.counter_names, hb.counter_values, strict=False))


class Heartbeat:
    """A process's heartbeat on HEARTBEAT: name, pid, state, counters. Call poll() from the main loop,

    so that a stuck loop stops the heartbeat and the supervisor notices."""

    def __init__(self, bus: Bus, name: str, rate_hz: float = 4.0) -> None:
        self.bus = bus
        self.name = name
        self.period_us = int(1e6 / rate_hz)
        self.state = msgs.heartbeat_t.STARTING
        self.detail = ""
        self.counters: dict[str, int] = {}
        self.errors = 0
        self._next = 0
        self._host = socket.gethostname()
        self.gc = GcWatch()
        # What the process is for, as a rate: set target_hz once and keep events (a running total of
        # cycles, frames, round trips) current; each heartbeat then carries rate_mhz (over the last
        # RATE_WINDOW_S) and target_mhz, which the supervisor compares to say when a process falls behind.
        self.target_hz = 0.0
        self.events = 0
        self._rate_log: deque[tuple[int, int]] = deque()

    def set(self, state: int, detail: str = "") -> None:
        changed = state != self.state
        self.state, self.detail = state, detail
        if changed:
            self.send()

    def error(self, detail: str) -> None:
        self.errors += 1
        self.detail = detail

    def poll(self, now: int | None = None) -> None:
        now = now_utime() if now is None else now
        if now >= self._next:
            self.send(now)

    @property
    def due_utime(self) -> int:
        """When the next heartbeat is due: a fast loop updates its counters only then."""
        return self._next

    def _rate_mhz(self, now: int) -> int:
        log = self._rate_log
        log.append((now, self.events))
        while len(log) > 2 and now - log[0][0] > RATE_WINDOW_S * 1e6:
            log.popleft()
        (t0, e0), (t1, e1) = log[0], log[-1]
        return int(round((e1 - e0) * 1e9 / (t1 - t0))) if t1 > t0 else 0

    def send(self, now: int | None = None) -> None:
        now = now_utime() if now is None else now
        self._next = now + self.period_us
        hb = msgs.heartbeat_t()
        hb.utime = now
        hb.name = self.name
        hb.host = self._host
        hb.pid = os.getpid()
        hb.state = self.state
        hb.detail = self.detail[:200]
        counters = dict(self.counters)
        counters["undecodable"] = self.bus.undecodable
        if self.target_hz > 0:
            counters["rate_mhz"] = self._rate_mhz(now)
            counters["target_mhz"] = int(round(self.target_hz * 1000))
        counters.update(self.gc.counters())
        hb.num_counters = len(counters)
        hb.counter_names = list(counters)
        hb.counter_values = [int(v) for v in counters.values()]
        hb.errors = self.errors
        self.bus.publish(HEARTBEAT, hb)


RATE_WINDOW_S = 2.0


class DutyCap:
    """Keeps a loop's computing under a share of wall time (thread CPU time per window of WINDOW_S).

    A real-time loop that cannot keep up must not take the whole core: under SCHED_FIFO nothing of normal
    priority would run on it, and on a slow or busy machine the executive, the tracker and the sensors
    would starve. Past duty x window of CPU in the current window, rest_until() says to rest until the
    window ends; the loop then runs at a lower rate, which its heartbeat's rate reports. The windows are
    wall time even in a run slower than real time (comms/clock.py): the share is of the machine's core.
    The thread's CPU clock is a system call, so it is read every 4th call only."""

    WINDOW_S = 0.02

    def __init__(self, duty: float) -> None:
        if not 0.0 < duty <= 1.0:
            raise ValueError(f"a duty cap is a share of a core in (0, 1], got {duty}")
        self.duty = duty
        self.rests = 0  # windows cut short
        self._win_wall = clock.wall_monotonic()
        self._win_cpu = time.thread_time()
        self._n = 0

    def rest_until(self, now: float) -> float:
        """Call after each unit of work with time.monotonic(): the time.monotonic() to rest until, or 0.0
        to go on."""
        wall = clock.wall_monotonic()
        if wall - self._win_wall >= self.WINDOW_S:
            self._win_wall, self._win_cpu = wall, time.thread_time()
            return 0.0
        self._n += 1
        if self._n % 4:
            return 0.0
        if time.thread_time() - self._win_cpu > self.duty * self.WINDOW_S:
            self.rests += 1
            return now + (self._win_wall + self.WINDOW_S - wall) * clock.scale
        return 0.0


class RateKeeper:
    """Holds a fixed loop period: sleeps most of it, spins the last bit; measures period jitter.

    Absolute schedule: a cycle starts a period after the last one was due, whatever the cycle's work
    took, and a loop a whole period late starts afresh rather than bursting to catch up. `sleep` sleeps
    a number of seconds; a loop that must act on something during the wait (the executive serving an
    ESTOP) passes its own, which must not return early."""

    def __init__(self, rate_hz: float, spin_s: float = 0.0003, min_sleep_s: float = 0.0,
                 max_duty: float | None = None, sleep: Callable[[float], None] = time.sleep) -> None:
        self.period = 1.0 / rate_hz
        self.spin_s = spin_s
        self.min_sleep_s = min_sleep_s  # slept even when late: a real-time loop never takes the whole core
        self._sleep = sleep
        self.cap = DutyCap(max_duty) if max_duty else None
        self._next = time.perf_counter() + self.period
        self._last = time.perf_counter()
        self.last_period = self.period
        self.lagging = 0  # cycles that started more than one period late
        self.cycles = 0

    def wait(self) -> float:
        """Block until the next cycle starts; returns the measured period of the cycle that ended."""
        target = self._next
        if self.cap is not None:
            rest = self.cap.rest_until(time.monotonic())
            if rest:  # over its share of the core: skip the cycles until the window ends
                self._sleep(max(0.0, rest - time.monotonic()))
                target = max(target, time.perf_counter())
        remaining = target - time.perf_counter()
        if remaining > self.spin_s:
            self._sleep(remaining - self.spin_s)
        elif remaining <= 0 and self.min_sleep_s > 0:
            self._sleep(self.min_sleep_s)
        while time.perf_counter() < target:
            pass
        now = time.perf_counter()
        self.last_period = now - self._last
        self._last = now
        self._next += self.period
        if now - self._next > self.period:  # fell behind by a whole cycle: do not try to catch up
            self.lagging += 1
            self._next = now + self.period
        self.cycles += 1
        return self.last_period


def realtime_setup(priority: int = 0, cpu: int | None = None) -> str:
    """Best-effort: disable the cyclic GC in the loop, ask for SCHED_FIFO and a core. Returns notes."""
    notes = []
    gc.collect()
    gc.freeze()
    gc.disable()
    notes.append("gc off")
    if priority > 0:
        # The calling thread only: a Bus in thread mode has receive threads (started at the first
        # subscribe, before this) that stay on normal scheduling, real-time they would wake for every
        # datagram (docs/decisions/0002-process-scheduling.md); in the default polled mode this thread
        # reads the sockets itself.
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            notes.append(f"SCHED_FIFO {priority}")
        except (PermissionError, OSError) as exc:
            notes.append(f"no SCHED_FIFO ({exc.strerror})")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            notes.append(f"cpu {cpu}")
        except OSError as exc:
            notes.append(f"no affinity ({exc.strerror})")
    return ", ".join(notes)


def thread_fifo(priority: int) -> str:
    """SCHED_FIFO for the calling thread only, with SCHED_RESET_ON_FORK (threads it starts later begin
    on normal scheduling). For the executive: its main thread answers the ESTOP, while ur_rtde's polling
    threads and LCM's receive threads for the busy groups stay normal: real-time, they would wake for
    every datagram and every poll and take the CPU the normal processes need
    (docs/decisions/0002-process-scheduling.md). The ESTOP arrives through the safety group's receive
    thread, which Bus makes real-time itself."""
    if priority <= 0:
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return f"no SCHED_FIFO ({exc.strerror})"
    return f"main thread SCHED_FIFO {priority}, not inherited"


def base_parser(description: str, name: str) -> argparse.ArgumentParser:
    """Options every process shell takes: its name, the LCM URL, log level."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--name", default=name, help="process name (heartbeat, logs)")
    ap.add_argument("--lcm-url", default=None, help="LCM URL (default: $LCM_DEFAULT_URL or LCM's default)")
    ap.add_argument("--log-level", default="INFO")
    return ap


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def parse_kv(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        out[k] = v
    return out


def die_with_parent() -> None:
    """For subprocess's preexec_fn: the child gets SIGTERM when its parent dies (Linux prctl
    PR_SET_PDEATHSIG), so a launch started by a test or a tool that is killed does not live on."""
    import ctypes
    import signal as _signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(_signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: nothing to do


def set_timer_slack(ns: int) -> bool:
    """Let this thread's timed waits (sleep, select and poll timeouts) end up to `ns` late (Linux prctl
    PR_SET_TIMERSLACK); threads created afterwards inherit it. Waking on data is not delayed.

    For processes whose libraries poll: ur_rtde's receive threads test the socket and sleep ~0.1 ms in a
    loop; with slack those sleeps end later, and the thread wakes less often
    (gentlegrasp.arm.rtde_client.receive_thread_slack_ns). 0 resets the kernel's default. True if it took."""
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl(29, int(ns), 0, 0, 0) == 0  # 29 = PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False
