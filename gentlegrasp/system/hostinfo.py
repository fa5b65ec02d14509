"""The machine a benchmark runs on, for its report: figures in docs/ name the machine beside the command."""

from __future__ import annotations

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
