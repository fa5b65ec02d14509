"""End to end: one simulated handover through launch.py with the default profile; every core channel logged."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import needs_real_time_session

from gentlegrasp.comms import channels
from gentlegrasp.logs import iter_messages

ROOT = Path(__file__).resolve().parents[2]
CORE = [
    *channels.TACTILE_CHANNELS, channels.HAND_STATE, channels.HAND_COMMAND, channels.GRASP_STATE,
    channels.GRASP_REQUEST, channels.ARUCO_MARKERS, channels.HANDOVER_TARGET, channels.ARM_STATE,
    channels.HANDOVER_STATUS, channels.HEARTBEAT, channels.PROCESS_TABLE,
]


@pytest.mark.system
@pytest.mark.timeout(400)
def test_one_simulated_handover_through_launch(tmp_path: Path, lcm_url: str) -> None:
    log = tmp_path / "run.mcap"
    r = subprocess.run(
        [sys.executable, "launch.py", "--no-colour", "--log", str(log), "--duration", "240"],
        cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True, timeout=380,
    )
    out = r.stdout + r.stderr
    tail = "\n".join(out.splitlines()[-60:])
    assert "handover finished" in out, tail  # it ended by itself, not by the duration limit
    m = re.search(r"OUTCOME: (\w[\w ]*); settle time ([\d.]+) s; peak motor current (\d+) mA", out)
    assert m, tail
    assert m.group(1) == "success", tail
    assert 0.2 < float(m.group(2)) < 8.0 and 0 < int(m.group(3)) < 750
    assert f"MCAP log: {log}" in out
    seen: dict[str, int] = {}
    for msg in iter_messages(log, decode=False):
        seen[msg.channel] = seen.get(msg.channel, 0) + 1
    missing = [c for c in CORE if not seen.get(c)]
    assert not missing, f"channels missing from the log: {missing}; seen {sorted(seen)}"
    events = [m.msg.kind for m in iter_messages(log, channels={channels.SIM_EVENT})]
    assert "placed" in events and "deposited" in events, events
    assert r.returncode == 0, tail


@pytest.mark.system
@pytest.mark.timeout(400)
@needs_real_time_session
def test_a_handover_slower_than_real_time_keeps_its_timing_in_run_time(tmp_path: Path, lcm_url: str) -> None:
    """What a machine too slow for real time gets (time_scale=auto picks it there): the same handover at
    half speed. Every process keeps the run's clock: the log's times (the kernel's arrival stamps) agree
    with the senders' utimes, the hand loop runs at its rate in run time, and the run took twice the
    wall time its log spans."""
    log = tmp_path / "run.mcap"
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "launch.py", "--no-colour", "--log", str(log), "--duration", "240", "--set", "time_scale=0.5"],
        cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True, timeout=380,
    )
    wall_s = time.monotonic() - t0
    out = r.stdout + r.stderr
    tail = "\n".join(out.splitlines()[-60:])
    m = re.search(r"OUTCOME: (\w[\w ]*); settle time ([\d.]+) s; .*the simulation ran at 0.5x real time", out)
    assert m and m.group(1) == "success", tail
    assert 0.2 < float(m.group(2)) < 8.0
    assert r.returncode == 0, tail
    hand = [(msg.log_time_ns, msg.publish_time_ns) for msg in iter_messages(log, channels={channels.HAND_STATE},
                                                                            decode=False)]
    lags_ms = sorted((t - u) / 1e6 for t, u in hand)
    assert -1.0 < lags_ms[len(lags_ms) // 2] < 5.0, lags_ms[len(lags_ms) // 2]  # wall stamps would be seconds off
    all_times = [msg.log_time_ns for msg in iter_messages(log, decode=False)]
    span_s = (max(all_times) - min(all_times)) / 1e9
    assert len(hand) / span_s > 800, len(hand) / span_s  # ~1 kHz of run time (500 Hz of wall time)
    assert span_s < 0.65 * wall_s, (span_s, wall_s)  # in real time the log spans all but start-up and stop
