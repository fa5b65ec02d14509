"""The duty cap: a real-time loop over its share of a core is told to rest until its window ends (and
counts the rest, which the driver's, the controller's and the world's heartbeats report as `rested`);
a loop within its share never is."""

from __future__ import annotations

import time

import pytest

from gentlegrasp.node.runtime import DutyCap, RateKeeper


def test_a_busy_loop_is_told_to_rest_until_its_window_ends() -> None:
    cap = DutyCap(0.25)
    end = time.monotonic() + 5.0  # CPU time, not wall time, trips it: a busy machine just takes longer
    rest = 0.0
    while not rest and time.monotonic() < end:
        now = time.monotonic()
        rest = cap.rest_until(now)
    assert rest, "a loop burning a whole core was never told to rest under a 25 % cap"
    assert now < rest <= now + DutyCap.WINDOW_S + 1e-6  # no longer than the rest of the window
    assert cap.rests == 1


def test_a_loop_within_its_share_never_rests() -> None:
    cap = DutyCap(0.5)
    for _ in range(200):  # ~0.4 s of 2 ms sleeps: well under half a core
        time.sleep(0.002)
        assert cap.rest_until(time.monotonic()) == 0.0
    assert cap.rests == 0


def test_a_rate_keeper_with_a_cap_counts_its_rests() -> None:
    rk = RateKeeper(1000.0, max_duty=0.3)
    for _ in range(300):  # each cycle computes 0.8 ms of its 1 ms: over a 30 % share
        rk.wait()
        t = time.thread_time()
        while time.thread_time() - t < 0.0008:
            pass
    assert rk.cap is not None and rk.cap.rests > 0


def test_a_cap_is_a_share_of_a_core() -> None:
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError):
            DutyCap(bad)
