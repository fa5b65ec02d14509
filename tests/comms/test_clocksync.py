"""Another host's clock judged from its messages: corrected when ahead, reported when behind, never loosened."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gentlegrasp.comms.clocksync import AHEAD, BEHIND, BEYOND, SYNCED, ClockConfig, ClockWatch, SenderClock

T0 = 1_800_000_000_000_000
FRAME_US = 33_333


def feed(clock: SenderClock, offset_us: int, n: int, delay=lambda k: 300, t0: int = T0) -> list[tuple[int, int]]:
    """n messages from a sender whose clock is offset_us ahead, each delay(k) µs in transit; returns
    (true send time on our clock, the sender's stamp)."""
    out = []
    for k in range(n):
        true = t0 + k * FRAME_US
        stamp = true + offset_us
        assert clock.observe(stamp, true + delay(k))
        out.append((true, stamp))
    return out


def test_synchronised_hosts_keep_their_own_stamps() -> None:
    c = SenderClock()
    delay = lambda k: 200 + (k * 7919) % 3000  # noqa: E731
    feed(c, 0, 100, delay=delay)
    assert c.status == SYNCED and c.correction_us == 0
    in_window = [delay(k) for k in range(100) if (99 - k) * FRAME_US <= 2_000_000]
    assert c.bound_us == -min(in_window)  # the quickest delivery in the window: a clock at most that behind
    assert c.correct(T0 + 5) == T0 + 5


def test_a_clock_40_ms_ahead_is_corrected_to_within_the_quickest_delivery() -> None:
    c = SenderClock()
    rng = random.Random(3)
    sent = feed(c, 40_000, 90, delay=lambda k: 150 + int(rng.expovariate(1 / 2000)))
    assert c.status == AHEAD
    assert 40_000 - 2_000 < c.correction_us <= 40_000  # a lower bound of the true offset
    true, stamp = sent[-1]
    assert true <= c.correct(stamp) < true + 2_000  # never earlier than the truth, and close to it


def test_a_clock_behind_is_reported_not_corrected() -> None:
    """A late message cannot tell a clock behind from a slow link: correcting would hide the link."""
    c = SenderClock()
    feed(c, -40_000, 60)
    assert c.status == BEHIND and c.correction_us == 0 and c.bound_us == -40_300
    c2 = SenderClock()
    feed(c2, -10_000, 60)  # within behind_warn_s: not even reported
    assert c2.status == SYNCED


def test_a_lead_beyond_the_bound_is_refused_and_reported() -> None:
    c = SenderClock(ClockConfig(max_lead_s=0.5))
    feed(c, 0, 10)
    assert not c.observe(T0 + 60_000_000, T0 + 400_000)  # one frame 60 s ahead
    assert c.status == BEYOND and c.refused == 1 and c.correction_us == 0  # the bound is untouched
    feed(c, 0, 10, t0=T0 + 500_000)
    assert c.status == SYNCED


def test_a_clock_step_forward_is_followed_at_once_and_a_step_back_after_the_window() -> None:
    c = SenderClock(ClockConfig(window_s=2.0))
    feed(c, 40_000, 60)
    t1 = T0 + 60 * FRAME_US
    assert c.observe(t1 + 100_000, t1 + 300)  # the sender's clock stepped 60 ms further ahead
    assert c.correction_us == 100_000 - 300
    t2 = t1 + FRAME_US
    assert c.observe(t2, t2 + 300)  # ... and now back to agreeing with ours
    assert c.correct(t2) == t2 - 99_700  # meanwhile its stamps look older: the controller holds, never less
    for k in range(1, 70):
        t = t2 + k * FRAME_US
        c.observe(t, t + 300)
    assert c.status == SYNCED and c.correction_us == 0


@settings(max_examples=200, deadline=None)
@given(offset_ms=st.floats(-300, 95), delays=st.lists(st.integers(0, 50_000), min_size=1, max_size=80),
       deadband_ms=st.floats(0, 5))
def test_a_corrected_stamp_is_never_earlier_than_the_truth_nor_later_than_the_stamp(
        offset_ms: float, delays: list[int], deadband_ms: float) -> None:
    """The safety property: ages judged from corrected stamps are never younger than the true ones would
    be... except by what the raw stamp itself claims; so no staleness check is loosened by the correction."""
    c = SenderClock(ClockConfig(deadband_s=deadband_ms * 1e-3))
    off = int(offset_ms * 1000)
    for k, d in enumerate(delays):
        true = T0 + k * FRAME_US
        stamp = true + off
        assert c.observe(stamp, true + d)
        corrected = c.correct(stamp)
        assert corrected <= stamp
        if off > c.cfg.deadband_s * 1e6:
            assert corrected >= true
        assert c.correction_us <= max(0, off)


def test_watch_reports_counters_a_line_per_change_and_a_note() -> None:
    w = ClockWatch(("thumb", "ring"), log_every_s=10.0, settle=30)
    feed(w[0], -30_000, 29)
    feed(w[1], 40_000, 29)
    assert w.report(-1.0) == ({"clock_thumb_us": -30_300, "clock_ring_us": 39_700}, [], "")  # not settled yet
    feed(w[0], 0, 1, t0=T0 + 29 * FRAME_US)
    feed(w[1], 40_000, 1, t0=T0 + 29 * FRAME_US)
    counters, lines, note = w.report(0.0, "TACTILE_{NAME}")
    assert counters["clock_thumb_us"] == -300 and counters["clock_ring_us"] == 39_700
    assert len(lines) == 1 and lines[0].startswith("TACTILE_RING: its host's clock is 39.7 ms ahead")
    assert note == "clocks: ring ahead (corrected)"
    assert w.report(1.0)[1] == []  # said once
    feed(w[1], 0, 90, t0=T0 + 10_000_000)
    assert w.report(5.0)[1] == []  # a change within log_every_s waits
    _, lines, note = w.report(11.0, "TACTILE_{NAME}")
    assert lines == ["TACTILE_RING: its host's clock agrees with this one's (-0.3 ms)"] and note == ""


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="window"):
        SenderClock(ClockConfig(window_s=0))
    with pytest.raises(ValueError, match="deadband"):
        SenderClock(ClockConfig(max_lead_s=0.01, deadband_s=0.02))
