"""gentlegrasp.comms.fastcodec gives exactly lcm-gen's bytes and objects for the hand loop's messages."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.fastcodec import FixedCodec
from gentlegrasp.grasp.control import (
    GRASP,
    ControlInputs,
    GraspController,
    state_bytes,
    state_message,
)

i64 = st.integers(-(2**63), 2**63 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
i8 = st.integers(-128, 127)
f64 = st.floats(allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.tuples(i64, i64, st.lists(i32, min_size=3, max_size=3), st.lists(i32, min_size=2, max_size=2),
                 st.booleans(), i32, i64, i64, i8, st.booleans(), i64, i64, f64))
def test_hand_state_both_ways(v) -> None:
    m = msgs.hand_state_t()
    (m.utime, m.seq, m.position, m.current_ma, m.active, m.reference, m.command_utime, m.tactile_utime,
     m.current_level, m.command_fresh, m.timeouts, m.bad_frames, m.round_trip_us) = v
    codec = FixedCodec(msgs.hand_state_t)
    data = m.encode()
    assert codec.encode(m) == data
    fast, slow = codec.decode(data), msgs.hand_state_t.decode(data)
    assert {k: getattr(fast, k) for k in slow.__slots__} == {k: getattr(slow, k) for k in slow.__slots__}
    assert type(fast.active) is bool and type(fast.position) is tuple


def test_decode_refuses_other_types_and_truncation() -> None:
    codec = FixedCodec(msgs.hand_command_t)
    data = msgs.hand_command_t().encode()
    with pytest.raises(ValueError):
        codec.decode(data[:-1])
    with pytest.raises(ValueError):
        codec.decode(msgs.hand_state_t().encode()[: len(data)])
    with pytest.raises(ValueError, match="not a fixed-size primitive"):
        FixedCodec(msgs.heartbeat_t)  # strings and variable arrays: lcm-gen's codec only


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=5, max_size=5), st.floats(0, 19000), st.integers(0, 2000),
       st.integers(0, 3), st.booleans(), st.integers(0, 10**6))
def test_state_bytes_is_state_message_encoded(defs, pos, cur, mode, estop, seq) -> None:
    now = 1_800_000_000_000_000
    x = ControlInputs(now_utime=now, deformation=tuple(defs), tactile_utimes=(now - 9000,) * 4 + (0,),
                      position=pos, hand_utime=now - 700, current_ma=cur, mode=mode or GRASP, estop=estop)
    y = GraspController().step(x)
    assert state_bytes(x, y, seq, 1003.5) == state_message(x, y, seq, 1003.5).encode()
