"""The executive's RTDE watchdog kicks: ten per watchdog period, whatever the loop's rate, so a stalled
cycle keeps nearly the whole period before the controller stops the arm; none with the watchdog off."""

from __future__ import annotations

from gentlegrasp.handover.executive_node import WatchdogKicks


def kick_times(hz: float, loop_hz: float, seconds: float) -> list[float]:
    kicks = WatchdogKicks(hz)
    n = int(seconds * loop_hz)
    return [k / loop_hz for k in range(n) if kicks.due(k / loop_hz)]


def test_ten_kicks_per_watchdog_period_at_the_executive_rate() -> None:
    t = kick_times(hz=2.0, loop_hz=100.0, seconds=2.0)
    assert t[0] == 0.0  # the first cycle kicks at once
    gaps = [b - a for a, b in zip(t, t[1:], strict=False)]
    # 0.1 / 2 Hz = 0.05 s, i.e. every fifth 100 Hz cycle, at most one cycle later: far inside the 0.5 s
    # the watchdog allows, and not every cycle
    assert 0.05 - 1e-9 <= min(gaps) and max(gaps) <= 0.06 + 1e-9, gaps
    assert 33 <= len(t) <= 40


def test_a_slow_loop_kicks_every_cycle_it_gets() -> None:
    t = kick_times(hz=10.0, loop_hz=50.0, seconds=1.0)  # 0.01 s between kicks wanted, 0.02 s cycles
    assert len(t) == 50


def test_no_kicks_with_the_watchdog_off() -> None:
    assert kick_times(hz=0.0, loop_hz=100.0, seconds=5.0) == []
