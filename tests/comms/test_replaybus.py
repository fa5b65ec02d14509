"""The replay bus: fed messages reach the matching subscriptions at the next drain, decoded as Bus does."""

from __future__ import annotations

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.fastcodec import FixedCodec
from gentlegrasp.comms.replaybus import ReplayBus


def test_fed_messages_are_delivered_in_order_at_the_next_drain_with_their_receive_time() -> None:
    bus = ReplayBus()
    got: list[tuple[str, int, int]] = []
    def on(m, ch: str, recv: int) -> None:
        got.append((ch, m.utime, recv))

    bus.subscribe("TACTILE_.*", msgs.tactile_state_t, on)
    bus.subscribe(channels.HAND_STATE, FixedCodec(msgs.hand_state_t), on)
    t = msgs.tactile_state_t()
    t.utime = 5
    h = msgs.hand_state_t()
    h.utime = 7
    bus.feed("TACTILE_RING", t.encode(), 100)
    bus.feed(channels.HAND_STATE, h.encode(), 101)
    bus.feed("TACTILE_PREVIEW_RING", b"not this one", 102)  # no subscription matches the whole name
    assert got == []
    assert bus.drain() == 3
    assert got == [("TACTILE_RING", 5, 100), (channels.HAND_STATE, 7, 101)]


def test_undecodable_data_is_counted_and_publishes_are_kept() -> None:
    bus = ReplayBus()
    bus.subscribe(channels.ESTOP, msgs.estop_t, lambda m, ch, recv: None)
    bus.feed(channels.ESTOP, b"\x00" * 3, 1)
    bus.drain()
    assert bus.undecodable == 1
    e = msgs.estop_t()
    bus.publish(channels.ESTOP, e)
    bus.publish_raw(channels.GRASP_STATE, b"xyz")
    assert bus.take() == [(channels.ESTOP, e.encode()), (channels.GRASP_STATE, b"xyz")] and bus.take() == []
