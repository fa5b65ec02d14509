"""The machine facts the benchmarks print beside their figures."""

from __future__ import annotations

import math
import time

from gentlegrasp.system.hostinfo import cpu_model, wake_cost_us


def test_cpu_model_names_something() -> None:
    assert cpu_model().strip()


def test_wake_cost_sleeps_for_its_window_and_reports_cpu_per_wake() -> None:
    t0 = time.monotonic()
    us = wake_cost_us(seconds=0.05, rate_hz=1000.0)
    assert time.monotonic() - t0 >= 0.05  # it slept its window, wake-up by wake-up
    assert math.isfinite(us) and 0.0 < us < 1000.0  # CPU per wake: more than nothing, less than a period
