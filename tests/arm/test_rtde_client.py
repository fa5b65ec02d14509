"""The ur_rtde client: its pure helpers, and the timer slack connect() gives ur_rtde's threads (against the
emulated controller)."""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

import pytest

from gentlegrasp.arm.rtde_client import connect, receive_thread_slack_ns
from gentlegrasp.comms.bus import Bus
from gentlegrasp.node.runtime import Heartbeat, StopFlag, set_timer_slack


@pytest.mark.parametrize(("identity", "receive_hz", "slack_ms"), [
    ("UR5 (CB3, PolyScope 3.15.7)", 125.0, 3.2),  # the CB3's 125 Hz stream: 8 ms between packages
    ("UR5e (e-Series, PolyScope 5.11.0)", 125.0, 0.8),  # the control interface still streams at 500 Hz
    ("UR5e (e-Series, PolyScope 5.11.0)", -1.0, 0.8),  # -1: the controller's full rate
    ("UR5 (CB3, PolyScope 3.15.7)", 500.0, 0.8),  # a faster receive rate asked for: its period rules
])
def test_receive_threads_look_at_their_socket_twice_per_package(identity: str, receive_hz: float,
                                                                 slack_ms: float) -> None:
    assert receive_thread_slack_ns(identity, receive_hz) == pytest.approx(slack_ms * 1e6)


_NET = 10 + (os.getpid() + 91) % 200  # a loopback net of this run's own
_addr = iter(range(2, 250))


def _thread_slack_ns() -> int:
    return ctypes.CDLL(None, use_errno=True).prctl(30, 0, 0, 0, 0)  # 30 = PR_GET_TIMERSLACK


@pytest.mark.parametrize(("model", "slack_ns", "expected_ns"), [
    ("UR5", None, 3_200_000),  # the CB3's own: 0.4 of its 8 ms period
    ("UR5e", None, 800_000),  # the e-Series' 2 ms
    ("UR5", 1_234_000, 1_234_000),  # the executive's --timer-slack-us, whatever the controller
])
def test_connect_gives_its_thread_the_slack_that_ur_rtdes_threads_inherit(tmp_path: Path, procs, model: str,
                                                                        slack_ns: int | None,
                                                                        expected_ns: int) -> None:
    host = f"127.0.{_NET}.{next(_addr)}"
    procs.ur_emulator(host, tmp_path / "emulator.log", "--no-lcm", "--model", model)
    before = _thread_slack_ns()
    try:
        rcv, ctl, identity = connect(host, StopFlag(), Heartbeat(Bus("memq://"), "test"), 15.0, 125.0, slack_ns)
        try:
            assert model in identity
            assert _thread_slack_ns() == expected_ns
        finally:
            ctl.disconnect()
            rcv.disconnect()
    finally:
        set_timer_slack(before)
