"""The logger's order across multicast groups: the bus reads one group's socket after another, so a message
of one group that arrived while another was being read comes in the next drain. The receive thread
commits a batch only up to a horizon (what every socket had when the drain began), so that message is
still queued before the newer ones it arrived before."""

from __future__ import annotations

from pathlib import Path

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus
from gentlegrasp.logs import LogWriter
from gentlegrasp.logs.recorder import Recorder


def _recorder(tmp_path: Path) -> tuple[Bus, LogWriter, Recorder]:
    bus = Bus("memq://")
    writer = LogWriter(tmp_path / "o.mcap", exact_path=True)
    rec = Recorder(bus, writer, channels=".*", exclude=None, flush_s=0.25, max_queue_bytes=1 << 20, retry_s=1.0)
    return bus, writer, rec


def _arrive(rec: Recorder, bus: Bus, channel: str, stamp_ns: int) -> None:
    bus.arrival_ns = stamp_ns  # what the kernel stamped on the datagram
    data = (msgs.hand_state_t() if channel == "HAND_STATE" else msgs.hand_command_t()).encode()
    rec._on_message(channel, data)


def test_a_message_read_a_drain_late_is_queued_in_arrival_order(tmp_path: Path) -> None:
    bus, writer, rec = _recorder(tmp_path)
    # first drain: HAND_STATE's socket read (stamp 100), then HAND_COMMAND's (stamp 300); meanwhile another
    # HAND_STATE arrived (stamp 250), to be read in the next drain. The first drain began at 200.
    _arrive(rec, bus, "HAND_STATE", 100)
    _arrive(rec, bus, "HAND_COMMAND", 300)
    rec._commit(horizon_ns=200)
    assert [(m[0], m[2]) for m in rec.q] == [("HAND_STATE", 100)]
    assert rec.counters()["queue"] == 2  # the held one counts as received, not written
    _arrive(rec, bus, "HAND_STATE", 250)
    rec._commit(horizon_ns=400)
    assert [(m[0], m[2]) for m in rec.q] == [("HAND_STATE", 100), ("HAND_STATE", 250), ("HAND_COMMAND", 300)]
    writer.close()
    bus.close()


def test_without_a_horizon_everything_is_queued_and_times_never_step_back(tmp_path: Path) -> None:
    bus, writer, rec = _recorder(tmp_path)
    _arrive(rec, bus, "HAND_STATE", 100)
    _arrive(rec, bus, "HAND_COMMAND", 300)
    rec._commit()
    _arrive(rec, bus, "HAND_STATE", 250)  # came later than any horizon allowed for
    rec._commit()
    assert [(m[0], m[2]) for m in rec.q] == [("HAND_STATE", 100), ("HAND_COMMAND", 300), ("HAND_STATE", 300)]
    writer.close()
    bus.close()
