"""The machine a benchmark runs on, for its report (figures in docs/ name the machine beside the command),
and what a process costs it, read from /proc as the supervisor and the benchmarks read it."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name as Linux reports it (/proc/cpuinfo), else what platform knows, else '?'."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "?"


_TICK = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def proc_usage(pid: int) -> tuple[float, int]:
    """(CPU seconds, resident bytes) of a process from /proc/<pid>/stat: the user and system time of all
    its threads, counted by the kernel, whatever the process says of itself. OSError once it is gone."""
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    try:
        return (int(parts[11]) + int(parts[12])) / _TICK, int(parts[21]) * _PAGE
    except (IndexError, ValueError) as exc:
        raise OSError(f"/proc/{pid}/stat unreadable: {exc}") from exc


def proc_cpu_s(pid: int) -> float:
    """CPU seconds of a process so far (proc_usage)."""
    return proc_usage(pid)[0]


def wake_cost_us(seconds: float = 2.0, rate_hz: float = 1000.0) -> float:
    """What this machine charges the calling thread for one wake-up, in us of CPU: the thread sleeps to the
    next period at rate_hz for `seconds`, doing nothing else. On a virtual machine the timer and the
    switch cost far more than the Python around them, and the simulated system wakes its processes
    thousands of times a second (docs/perf-system.md). Call it while no other thread of the process runs:
    process CPU time counts them all."""
    period = 1.0 / rate_hz
    nxt = time.monotonic()
    end = nxt + seconds
    wakes = 0
    c0 = time.process_time()
    while (now := time.monotonic()) < end:
        nxt += period
        if nxt > now:
            time.sleep(nxt - now)
        wakes += 1
    return (time.process_time() - c0) / max(1, wakes) * 1e6
