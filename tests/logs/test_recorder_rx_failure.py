"""A logger whose receive thread fails must not go on heartbeating as if it recorded: it says so and
exits for the supervisor to restart it, after writing out what it had received."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

import gentlegrasp_msgs as msgs
import procs.logger as logger_proc
from gentlegrasp.comms.bus import Bus
from gentlegrasp.logs import LogWriter, iter_messages
from gentlegrasp.logs.recorder import Recorder


class FailingBus(Bus):
    """A memq bus whose receive path raises once `fail` is set (a bug in a subscriber, say)."""

    fail = False

    def handle(self, timeout_s: float = 0.0) -> bool:
        if self.fail:
            raise RuntimeError("receive path broken")
        return super().handle(timeout_s)


def _wait(cond, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def test_a_failed_receive_thread_is_reported_and_its_messages_kept(tmp_path: Path) -> None:
    bus = FailingBus("memq://")
    path = tmp_path / "rx.mcap"
    writer = LogWriter(path, exact_path=True)
    rec = Recorder(bus, writer, channels=".*", exclude=None, flush_s=0.05, max_queue_bytes=1 << 20, retry_s=1.0)
    rec.start()
    assert rec.receiving
    for _ in range(5):
        bus.publish("HAND_STATE", msgs.hand_state_t())
    assert _wait(lambda: rec.written == 5)
    bus.fail = True
    assert _wait(lambda: not rec.receiving), "a dead receive thread still counts as receiving"
    assert rec.writing  # the writer is fine: it is the receiving that stopped
    rec.stop()
    writer.close()
    assert sum(1 for m in iter_messages(path) if m.channel == "HAND_STATE") == 5
    bus.close()


def test_a_stopped_recorder_is_not_reported_as_failed(tmp_path: Path) -> None:
    bus = Bus("memq://")
    writer = LogWriter(tmp_path / "ok.mcap", exact_path=True)
    rec = Recorder(bus, writer, channels=".*", exclude=None, flush_s=0.05, max_queue_bytes=1 << 20, retry_s=1.0)
    rec.start()
    rec.stop()
    assert rec.receiving  # stopped on request, not failed
    writer.close()
    bus.close()


@pytest.mark.timeout(30)  # without the check the logger would record nothing, forever
def test_the_logger_exits_when_its_receive_thread_fails(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    bus = FailingBus("memq://")
    bus.fail = True
    t0 = time.monotonic()
    rc = logger_proc.main(["--out", str(tmp_path / "run.mcap")], bus=bus)
    assert rc == 1
    assert time.monotonic() - t0 < 5.0
    assert "the receive thread has stopped" in caplog.text, caplog.text
    bus.close()


def test_silence_is_the_time_since_the_receive_count_last_rose(tmp_path: Path) -> None:
    bus = Bus("memq://")
    writer = LogWriter(tmp_path / "s.mcap", exact_path=True)
    rec = Recorder(bus, writer, channels=".*", exclude=None, flush_s=0.05, max_queue_bytes=1 << 20, retry_s=1.0)
    t = time.monotonic()
    assert rec.silent_s(t) < 1.0
    assert rec.silent_s(t + 5.0) >= 5.0 - 1.0  # nothing came
    rec._on_message("HAND_STATE", msgs.hand_state_t().encode())
    assert rec.silent_s(t + 5.0) == 0.0
    assert rec.silent_s(t + 6.5) == 1.5
    writer.close()
    bus.close()


class StuckBus(Bus):
    """A memq bus whose receive path delivers nothing (a stuck socket, say), then fails after fail_after_s."""

    fail_after_s = 4.5

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.t0 = time.monotonic()

    def handle(self, timeout_s: float = 0.0) -> bool:
        if time.monotonic() - self.t0 > self.fail_after_s:
            raise RuntimeError("receive path broken")
        time.sleep(timeout_s)
        return False


@pytest.mark.timeout(30)
def test_a_logger_that_receives_nothing_says_so(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Every process heartbeats, the logger too, so a logger that receives nothing for SILENT_S is stuck:
    it says so (DEGRADED, and in its log) while it happens."""
    bus = StuckBus("memq://")
    rc = logger_proc.main(["--out", str(tmp_path / "run.mcap")], bus=bus)
    assert rc == 1  # the receive path failed at last: the exit for a restart
    assert re.search(r"nothing received for \d+ s", caplog.text), caplog.text
    bus.close()
