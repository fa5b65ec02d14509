"""The logger's `queue` counter: every message received and not yet written, the receive thread's
batch under way included, so that 'the queue is empty' means the recording holds what arrived."""

from __future__ import annotations

from pathlib import Path

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus
from gentlegrasp.logs import LogWriter
from gentlegrasp.logs.recorder import Recorder


def test_the_queue_counts_a_batch_not_yet_committed(tmp_path: Path) -> None:
    bus = Bus("memq://")
    writer = LogWriter(tmp_path / "q.mcap", exact_path=True)
    rec = Recorder(bus, writer, channels=".*", exclude=None, flush_s=0.25, max_queue_bytes=1 << 20, retry_s=1.0)
    data = msgs.hand_state_t().encode()
    for _ in range(3):  # what a drain hands the receive thread, before it commits the batch
        rec._on_message("HAND_STATE", data)
    assert rec.counters()["queue"] == 3
    rec._commit()  # now in the writer's queue: still not written
    assert rec.counters()["queue"] == 3
    writer.close()
    bus.close()
