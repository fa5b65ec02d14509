"""The machine facts the benchmarks print beside their figures."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import pytest

from gentlegrasp.system.hostinfo import cpu_model, proc_cpu_s, proc_usage, wake_cost_us


def test_cpu_model_names_something() -> None:
    assert cpu_model().strip()


def test_wake_cost_sleeps_for_its_window_and_reports_cpu_per_wake() -> None:
    t0 = time.monotonic()
    us = wake_cost_us(seconds=0.05, rate_hz=1000.0)
    assert time.monotonic() - t0 >= 0.05  # it slept its window, wake-up by wake-up
    assert math.isfinite(us) and 0.0 < us < 1000.0  # CPU per wake: more than nothing, less than a period


def test_proc_usage_counts_a_process_cpu_and_memory_and_says_when_it_is_gone() -> None:
    """Read as `ps` reads it: another process's CPU seconds grow with its work, its resident memory is
    what it holds; a process that has exited is an OSError, not a zero taken for an idle process."""
    child = subprocess.Popen([sys.executable, "-c", "import time\nt = time.process_time()\n"
                              "b = bytearray(64 << 20)\nwhile time.process_time() - t < 0.3: pass\ninput()"],
                             stdin=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30.0
        while (cpu := proc_cpu_s(child.pid)) < 0.3 and time.monotonic() < deadline:
            time.sleep(0.05)
        cpu, rss = proc_usage(child.pid)
        assert 0.3 <= cpu < 30.0
        assert rss >= 64 << 20  # the bytearray is touched (zeroed), so resident
    finally:
        child.communicate(b"\n", timeout=30)
    with pytest.raises(OSError):
        proc_usage(child.pid)
    assert proc_cpu_s(os.getpid()) > 0.0
