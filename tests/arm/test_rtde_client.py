"""The ur_rtde client's pure helpers."""

from __future__ import annotations

import pytest

from gentlegrasp.arm.rtde_client import receive_thread_slack_ns


@pytest.mark.parametrize(("identity", "receive_hz", "slack_ms"), [
    ("UR5 (CB3, PolyScope 3.15.7)", 125.0, 3.2),  # the CB3's 125 Hz stream: 8 ms between packages
    ("UR5e (e-Series, PolyScope 5.11.0)", 125.0, 0.8),  # the control interface still streams at 500 Hz
    ("UR5e (e-Series, PolyScope 5.11.0)", -1.0, 0.8),  # -1: the controller's full rate
    ("UR5 (CB3, PolyScope 3.15.7)", 500.0, 0.8),  # a faster receive rate asked for: its period rules
])
def test_receive_threads_look_at_their_socket_twice_per_package(identity: str, receive_hz: float,
                                                                 slack_ms: float) -> None:
    assert receive_thread_slack_ns(identity, receive_hz) == pytest.approx(slack_ms * 1e6)
