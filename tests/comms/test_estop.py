"""The ESTOP as a state: a process's latch tells news from the supervisor's repeats; the repeater
repeats an engagement, and nothing else, for processes that start during it."""

from __future__ import annotations

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.estop import REPEAT_S, EstopLatch, EstopRepeater


def e(engaged: bool, utime: int, source: str = "button") -> msgs.estop_t:
    m = msgs.estop_t()
    m.utime, m.engaged, m.source, m.reason = utime, engaged, source, "test"
    return m


def test_a_process_started_during_an_estop_learns_it_from_the_repeat() -> None:
    rep = EstopRepeater()
    rep.on_message(e(True, 1000), now=10.0)
    assert rep.due(10.0) is None  # the original just went out
    late_joiner = EstopLatch()
    m = rep.due(10.0 + REPEAT_S)
    assert m is not None and m.utime == 1000 and m.engaged  # repeated unchanged
    assert late_joiner.update(m) and late_joiner.engaged
    assert rep.due(10.0 + REPEAT_S + 0.01) is None and rep.due(10.0 + 2 * REPEAT_S) is not None


def test_repeats_change_nothing_and_stop_with_the_release() -> None:
    rep, latch = EstopRepeater(), EstopLatch()
    eng = e(True, 1000)
    assert latch.update(eng)
    rep.on_message(eng, 0.0)
    for k in range(1, 4):
        r = rep.due(k * REPEAT_S)
        rep.on_message(r, k * REPEAT_S)  # the supervisor hears its own repeat
        assert not latch.update(r) and latch.engaged
    rel = e(False, 2000)
    rep.on_message(rel, 1.0)
    assert latch.update(rel) and not latch.engaged
    assert all(rep.due(1.0 + k * REPEAT_S) is None for k in range(1, 20))  # releases are not repeated


def test_a_repeat_that_crossed_the_release_does_not_stop_again() -> None:
    latch = EstopLatch()
    eng = e(True, 1000)
    latch.update(eng)
    latch.update(e(False, 2000))
    assert not latch.update(eng) and not latch.engaged  # the same engagement, already released


def test_an_old_release_never_cancels_a_new_estop() -> None:
    latch = EstopLatch()
    latch.update(e(True, 1000))
    old_release = e(False, 2000)
    latch.update(old_release)
    assert latch.update(e(True, 3000)) and latch.engaged
    assert not latch.update(old_release) and latch.engaged  # a stale copy of the release


def test_a_new_estop_from_a_host_whose_clock_lags_is_still_news() -> None:
    latch = EstopLatch()
    latch.update(e(True, 5000, "a"))
    latch.update(e(False, 6000, "a"))
    assert latch.update(e(True, 4000, "b")) and latch.engaged  # b's clock is behind a's
    # a release older than the engagement it would end is ignored: the safe side
    assert not latch.update(e(False, 3999, "b")) and latch.engaged
    assert latch.update(e(False, 4001, "b")) and not latch.engaged


def test_a_release_before_any_engagement_changes_nothing() -> None:
    rep, latch = EstopRepeater(), EstopLatch()
    rel = e(False, 10)
    assert not latch.update(rel) and not latch.engaged
    rep.on_message(rel, 0.0)
    assert rep.due(5.0) is None
