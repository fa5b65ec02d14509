"""The rate keeper's schedule, on a clock the test moves: cycles start a period apart whatever their work
took, a loop a whole period late starts afresh instead of bursting, and a loop's own sleep (the
executive's, which serves an ESTOP while it waits) is the one used."""

from __future__ import annotations

import pytest

from gentlegrasp.node import runtime
from gentlegrasp.node.runtime import RateKeeper


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0
        self.slept: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s >= 0.0
        self.slept.append(s)
        self.t += s


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    c = FakeClock()
    monkeypatch.setattr(runtime.time, "perf_counter", c.now)
    monkeypatch.setattr(runtime.time, "monotonic", c.now)
    return c


def test_cycles_start_a_period_apart_whatever_the_work_took(clock: FakeClock) -> None:
    rk = RateKeeper(100.0, spin_s=0.0, sleep=clock.sleep)
    starts = []
    for work in (0.003, 0.008, 0.0, 0.005, 0.009, 0.001):
        rk.wait()
        starts.append(clock.t)
        clock.t += work
    gaps = [round(b - a, 9) for a, b in zip(starts, starts[1:], strict=False)]
    assert gaps == [0.01] * 5, gaps  # a relative wait (sleep a period after the work) drifts by the work
    assert clock.slept, "the loop's own sleep was not used"
    assert rk.lagging == 0


def test_a_stalled_loop_starts_afresh_without_a_burst(clock: FakeClock) -> None:
    rk = RateKeeper(100.0, spin_s=0.0, sleep=clock.sleep)
    rk.wait()
    clock.t += 0.055  # a stall of five and a half periods
    rk.wait()  # late: starts at once
    stall_end = clock.t
    rk.wait()
    rk.wait()
    assert rk.lagging == 1
    assert round(clock.t - stall_end, 9) == 0.02, "after a stall the cycles burst to catch up"


def test_a_late_cycle_does_not_sleep_unless_asked_to(clock: FakeClock) -> None:
    rk = RateKeeper(100.0, spin_s=0.0, sleep=clock.sleep, min_sleep_s=0.002)
    rk.wait()
    clock.slept.clear()
    clock.t += 0.012  # over its period
    rk.wait()
    assert clock.slept == [0.002]  # a real-time loop still gives the core up for min_sleep_s
