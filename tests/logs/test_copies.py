"""Adding JSON copies and Foxglove views to a finished recording (gentlegrasp/logs/copies.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp import logs as ml
from gentlegrasp.comms.channels import HAND_STATE
from gentlegrasp.logs.copies import CopyPolicy, add_copies


def _record(path: Path, n: int) -> None:
    with ml.LogWriter(path, exact_path=True, chunk_kb=4) as w:
        for i in range(n):
            m = msgs.hand_state_t()
            m.utime, m.seq = 1_700_000_000_000_000 + i * 1000, i
            w.write(HAND_STATE, m.encode(), m.utime * 1000, sequence=i)


def test_copies_are_added_and_the_raw_messages_kept(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _record(path, 200)
    before = [(m.channel, m.log_time_ns, m.sequence, m.data) for m in ml.iter_messages(path)]
    raw, n_json, _ = add_copies(path, json=True, views=False, policy=CopyPolicy(max_hz=100))
    after = list(ml.iter_messages(path, include_json=True))
    assert raw == 200 and [(m.channel, m.log_time_ns, m.sequence, m.data) for m in after
                           if m.channel == HAND_STATE] == before
    js = [m for m in after if m.channel == HAND_STATE + ml.JSON_SUFFIX]
    assert len(js) == n_json == 20  # 0.2 s of log time at 100 copies a second
    assert dict(ml.read_metadata(path))[ml.META_LOG]["json"] == "true"


def test_a_damaged_file_keeps_its_raw_recording(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _record(path, 3000)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a recording cut short (a full disk, a killed writer)
    damaged = path.read_bytes()
    with pytest.raises(ValueError):
        add_copies(path, json=True, views=False)
    assert path.read_bytes() == damaged  # untouched
    assert not list(tmp_path.glob(".*.copies"))  # no partial copy left
