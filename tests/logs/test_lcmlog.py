"""tools/lcmlog.py: lcm-logger event logs <-> MCAP, identical event for event (and byte for byte)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import lcm
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp import logs as ml
from gentlegrasp.comms.bus import now_utime

ROOT = Path(__file__).resolve().parents[2]


def lcmlog(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "tools/lcmlog.py"), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)


def lcm_logger_bin() -> str:
    return os.path.realpath(os.path.join(lcm.LCM_BIN_DIR, "lcm-logger"))


def test_real_lcm_logger_log_round_trips_byte_for_byte(lcm_url, tmp_path):
    src = tmp_path / "real.lcm"
    logger = subprocess.Popen([lcm_logger_bin(), "-q", "-f", "--lcm-url", lcm_url, str(src)])
    try:
        time.sleep(0.5)
        lc = lcm.LCM(lcm_url)
        for i in range(200):
            m = msgs.hand_state_t()
            m.utime, m.seq = now_utime(), i
            lc.publish("HAND_STATE", m.encode())
            if i % 20 == 0:
                lc.publish("JUNK", os.urandom(i + 1))
            if i % 50 == 0:
                big = msgs.tactile_preview_t()
                big.utime, big.size, big.data = now_utime(), 80_000, os.urandom(80_000)
                lc.publish("TACTILE_PREVIEW_RING", big.encode())
            time.sleep(0.001)
        time.sleep(0.5)
    finally:
        logger.send_signal(signal.SIGTERM)
        logger.wait(10)
    events = list(ml.iter_lcm_log(src))
    assert len(events) == 200 + 10 + 4
    mc, back = tmp_path / "real.mcap", tmp_path / "back.lcm"
    r = lcmlog("to-mcap", str(src), str(mc))
    assert r.returncode == 0, r.stderr
    r = lcmlog("to-lcm", str(mc), str(back))
    assert r.returncode == 0, r.stderr
    assert back.read_bytes() == src.read_bytes()
    r = lcmlog("compare", str(src), str(mc))
    assert r.returncode == 0 and f"identical: {len(events)} events" in r.stdout
    # the MCAP is a normal gentlegrasp log: typed channels, utime as log_time
    got = list(ml.iter_messages(mc))
    assert [(m.channel, m.data, m.log_time_ns) for m in got] == [(e.channel, e.data, e.utime * 1000) for e in events]
    assert {m.type_name for m in got} == {"gentlegrasp_msgs.hand_state_t", "gentlegrasp_msgs.tactile_preview_t",
                                          "unknown"}


def test_odd_event_numbers_and_backward_utimes_survive(tmp_path):
    src = tmp_path / "odd.lcm"
    with ml.LcmLogWriter(src) as w:
        for i in range(100):
            w.write(10_000_000 - i * 37 if i % 7 else 5, f"CH_{i % 4}", os.urandom(i), eventnum=1000 + 3 * i)
    mc, back = tmp_path / "odd.mcap", tmp_path / "odd_back.lcm"
    assert lcmlog("to-mcap", str(src), str(mc), "--json").returncode == 0
    assert lcmlog("to-lcm", str(mc), str(back)).returncode == 0
    assert back.read_bytes() == src.read_bytes()


def test_logger_mcap_to_lcm_numbers_events_like_lcm_logger(tmp_path):
    mc = tmp_path / "run.mcap"
    w = ml.LogWriter(mc)
    sent = []
    for i in range(50):
        m = msgs.hand_command_t()
        m.utime, m.reference = 1_700_000_000_000_000 + i, i
        t = 1_700_000_000_000_000_123 + i * 1_000_001
        w.write("HAND_COMMAND", m.encode(), t, sequence=i * 2)  # logger sequences are per channel
        sent.append((t // 1000, m.encode()))
    w.close()
    out = tmp_path / "run.lcm"
    r = lcmlog("to-lcm", str(mc), str(out))
    assert r.returncode == 0, r.stderr
    evs = list(lcm.EventLog(str(out), "r"))
    assert [e.eventnum for e in evs] == list(range(50))
    assert [(e.timestamp, e.data) for e in evs] == sent and {e.channel for e in evs} == {"HAND_COMMAND"}


def test_existing_output_damaged_input_and_differences(tmp_path):
    src = tmp_path / "a.lcm"
    with ml.LcmLogWriter(src) as w:
        for i in range(20):
            w.write(i, "A", b"x" * i)
    mc = tmp_path / "a.mcap"
    assert lcmlog("to-mcap", str(src), str(mc)).returncode == 0
    r = lcmlog("to-mcap", str(src), str(mc))
    assert r.returncode != 0 and "exists" in r.stderr and "--force" in r.stderr
    assert lcmlog("to-mcap", str(src), str(mc), "--force").returncode == 0
    cut = tmp_path / "cut.lcm"
    cut.write_bytes(src.read_bytes()[:-3])
    r = lcmlog("to-mcap", str(cut), str(tmp_path / "cut.mcap"))
    assert r.returncode == 1 and "truncated" in r.stderr and "19 events" in r.stderr
    other = tmp_path / "b.lcm"
    with ml.LcmLogWriter(other) as w:
        for i in range(20):
            w.write(i, "A", b"x" * i if i != 12 else b"y")
    r = lcmlog("compare", str(src), str(other))
    assert r.returncode == 1 and "differ at event 12" in r.stdout
    r = lcmlog("to-mcap", str(tmp_path / "missing.lcm"), str(tmp_path / "m.mcap"))
    assert r.returncode != 0 and "no such file" in r.stderr


@pytest.mark.parametrize("n", [0, 1])
def test_tiny_logs(tmp_path, n):
    src = tmp_path / "t.lcm"
    with ml.LcmLogWriter(src) as w:
        for i in range(n):
            w.write(i, "A", b"")
    mc, back = tmp_path / "t.mcap", tmp_path / "t_back.lcm"
    assert lcmlog("to-mcap", str(src), str(mc)).returncode == 0
    assert lcmlog("to-lcm", str(mc), str(back)).returncode == 0
    assert back.read_bytes() == src.read_bytes()
