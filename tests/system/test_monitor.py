"""gentlegrasp.system.monitorstats (exact, with a given clock) and tools/monitor.py (--once, and the full-screen
view driven through tmux)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import HAND_STATE, HEARTBEAT, PROCESS_TABLE
from gentlegrasp.system import monitorstats as ms

ROOT = Path(__file__).resolve().parents[2]

# ---------------------------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------------------------


def test_periodic_channel():
    w = ms.RateWindow(window_s=2.0)
    for i in range(100):  # 10 Hz, 100 bytes, for 9.9 s
        w.add(i * 0.1, 100)
    s = w.snapshot(9.9)
    assert s.count == 100
    assert s.rate_hz == pytest.approx(10.0)
    assert s.period_s == pytest.approx(0.1)
    assert s.jitter_s == pytest.approx(0.0, abs=1e-9) and s.spread_s == pytest.approx(0.0, abs=1e-9)
    assert s.bandwidth_Bps == pytest.approx(1000.0)
    assert s.age_s == pytest.approx(0.0) and not s.stale


def test_jitter_is_the_std_dev_of_intervals_and_spread_is_max_minus_min():
    w = ms.RateWindow(window_s=10.0)
    t = 0.0
    for i in range(21):  # intervals alternate 0.05 / 0.15 s: mean 0.1, std 0.05
        w.add(t, 10)
        t += 0.05 if i % 2 == 0 else 0.15
    s = w.snapshot(2.0)
    assert s.rate_hz == pytest.approx(10.0)
    assert s.jitter_s == pytest.approx(0.05)
    assert s.spread_s == pytest.approx(0.10) and s.max_gap_s == pytest.approx(0.15)


def test_window_slides_and_a_silent_channel_goes_stale():
    w = ms.RateWindow(window_s=1.0)
    for i in range(50):  # 100 Hz for 0.5 s, then 20 Hz
        w.add(i * 0.01, 1)
    for i in range(1, 41):
        w.add(0.49 + i * 0.05, 1)
    s = w.snapshot(2.49)
    assert s.rate_hz == pytest.approx(20.0)  # only the last second counts
    s = w.snapshot(2.49 + 0.9)
    assert not s.stale and s.age_s == pytest.approx(0.9)
    s = w.snapshot(2.49 + 1.5)  # silent longer than the window
    assert s.stale and s.rate_hz == 0 and s.bandwidth_Bps == 0 and s.count == 90
    assert s.period_s == pytest.approx(0.05)  # the last two messages are kept


def test_slow_channel_still_has_a_rate():
    w = ms.RateWindow(window_s=2.0)
    for i in range(5):  # 0.5 Hz: never two messages in one window
        w.add(i * 2.0, 1)
    s = w.snapshot(8.5)
    assert s.rate_hz == pytest.approx(0.5) and not s.stale


def test_empty_and_single():
    w = ms.RateWindow()
    assert w.snapshot(1.0) == ms.Snapshot()
    w.add(0.5, 3)
    s = w.snapshot(1.0)
    assert s.count == 1 and s.rate_hz == 0 and s.age_s == pytest.approx(0.5)
    with pytest.raises(ValueError):
        ms.RateWindow(0)


def test_traffic_table_types_and_undecodable():
    tt = ms.TrafficTable(window_s=2.0)
    hs = msgs.hand_state_t()
    hs.seq = 7
    good = hs.encode()
    tt.on_message(HAND_STATE, good, 0.0)
    tt.on_message(HAND_STATE, good[:-5], 0.1)  # right fingerprint, truncated
    tt.on_message("JUNK", b"abcdefgh1234", 0.2)
    rows = {r.name: r for r in tt.rows(0.3)}
    assert rows[HAND_STATE].type_name == "gentlegrasp_msgs.hand_state_t" and rows[HAND_STATE].undecodable == 1
    assert rows["JUNK"].type_name == "unknown" and rows["JUNK"].undecodable == 1
    assert rows[HAND_STATE].stats.count == 2
    tt.on_message(HAND_STATE, good, 0.2, decode=False)
    assert tt.latest(HAND_STATE).seq == 7  # decoded on demand
    assert tt.latest("nothing") is None
    tt.reset()
    assert all(r.undecodable == 0 and r.stats.count == 0 for r in tt.rows(1.0))


def test_tables_and_message_tree():
    tt = ms.TrafficTable()
    for i in range(11):
        tt.on_message(HAND_STATE, msgs.hand_state_t().encode(), i * 0.002)
    lines = ms.channel_table(tt.rows(0.02), width=100)
    assert lines[0].split()[:4] == ["CHANNEL", "TYPE", "MSGS", "HZ"]
    assert lines[1].split()[:4] == [HAND_STATE, "hand_state_t", "11", "500.0"]
    assert all(len(x) <= 100 for x in lines)
    narrow = ms.channel_table(tt.rows(0.02), width=80)
    assert all(len(x) <= 80 for x in narrow)
    assert narrow[0].split() == ["CHANNEL", "TYPE", "MSGS", "HZ", "JITTER", "BANDWIDTH", "UNDEC", "AGE"]
    assert narrow[1].split()[1] == "hand_state_t"  # the type still fits
    assert all(len(x) <= 60 for x in ms.channel_table(tt.rows(0.02), width=60))

    pt = msgs.process_table_t()
    pt.utime, pt.host, pt.profile = 1_000_000, "rig", "sim"
    p = msgs.process_info_t()
    p.name, p.state, p.pid, p.heartbeat_age_s, p.rss_bytes = "hand_driver", "running", 42, -1, 25_000_000
    pt.processes, pt.num_processes = [p], 1
    text = "\n".join(ms.process_table(pt, now_utime=3_000_000))
    assert "profile sim" in text and "2.0s ago" in text
    row = [x for x in text.splitlines() if x.startswith("hand_driver")][0].split()
    assert row[:3] == ["hand_driver", "running", "42"] and row[5] == "-" and row[7] == "25.0"
    assert "no PROCESS_TABLE" in ms.process_table(None)[0]

    hb = msgs.heartbeat_t()
    hb.utime, hb.name, hb.state, hb.detail, hb.pid = 1_000_000, "logger", 3, "disk full", 9
    hb.num_counters, hb.counter_names, hb.counter_values = 2, ["written", "dropped"], [10, 2]
    (head, line) = ms.heartbeat_table([hb], now_utime=1_500_000)
    assert line.split()[:4] == ["logger", "fault", "9", "0.5s"]
    assert "disk full | written=10 dropped=2" in line

    lines = ms.message_lines(msgs.process_table_t.decode(pt.encode()))
    assert "processes[0]:" in lines and "  name: 'hand_driver'" in lines
    mk = msgs.aruco_markers_t()
    m0 = msgs.marker_t()
    m0.id = 3
    mk.markers, mk.num_markers = [m0], 1
    lines = ms.message_lines(msgs.aruco_markers_t.decode(mk.encode()))
    assert "  corners: [[0, 0], [0, 0], [0, 0], [0, 0]]" in lines and "  id: 3" in lines
    pv = msgs.tactile_preview_t()
    pv.size, pv.data = 20, bytes(range(20))
    assert any(x.startswith("data: <20 bytes: 00 01 02") for x in ms.message_lines(pv))
    assert ms.fmt_bytes_rate(1500) == "1.5 kB/s" and ms.fmt_bytes_rate(2.5e6) == "2.50 MB/s"
    assert math.isclose(ms.Snapshot().rate_hz, 0.0)


# ---------------------------------------------------------------------------------------------
# the tool
# ---------------------------------------------------------------------------------------------


class Traffic:
    """HAND_STATE at ~200 Hz, a heartbeat, a process table and an undecodable channel."""

    def __init__(self, url: str) -> None:
        self.bus = Bus(url)
        self.stop = threading.Event()
        self.t = threading.Thread(target=self.run, daemon=True)
        self.t.start()

    def run(self) -> None:
        i = 0
        while not self.stop.is_set():
            m = msgs.hand_state_t()
            m.utime, m.seq = now_utime(), i
            self.bus.publish(HAND_STATE, m)
            if i % 20 == 0:
                hb = msgs.heartbeat_t()
                hb.utime, hb.name, hb.pid, hb.state, hb.detail = now_utime(), "hand_driver", 321, 1, "ok"
                hb.num_counters, hb.counter_names, hb.counter_values = 1, ["frames"], [i]
                self.bus.publish(HEARTBEAT, hb)
                pt = msgs.process_table_t()
                pt.utime, pt.host, pt.profile = now_utime(), "testhost", "simprofile"
                p = msgs.process_info_t()
                p.name, p.state, p.pid, p.restarts = "hand_driver", "running", 321, 2
                pt.processes, pt.num_processes = [p], 1
                self.bus.publish(PROCESS_TABLE, pt)
                self.bus.publish_raw("MYSTERY", b"\x01" * 30)
            i += 1
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.t.join()
        self.bus.close()


@pytest.fixture
def traffic(lcm_url):
    t = Traffic(lcm_url)
    yield t
    t.close()


def test_once_prints_channels_processes_and_a_message(lcm_url, traffic):
    r = subprocess.run([sys.executable, "tools/monitor.py", "--once", "--seconds", "1.2", "--channel", HAND_STATE,
                        "--width", "130"], cwd=ROOT, capture_output=True, text=True, timeout=30,
                       env=dict(os.environ, LCM_DEFAULT_URL=lcm_url))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    table = out.split("== processes ==")[0].splitlines()[2:]  # the channel table, without the header
    rows = {line.split()[0]: line.split() for line in table if line.strip()}
    assert rows[HAND_STATE][1] == "hand_state_t" and 50 < float(rows[HAND_STATE][3]) < 400
    assert rows["MYSTERY"][1] == "unknown" and rows["MYSTERY"][-2] == rows["MYSTERY"][2]  # UNDEC == MSGS
    assert rows[PROCESS_TABLE][1] == "process_table_t"
    assert "supervisor on testhost, profile simprofile" in out
    hd = [line.split() for line in out.splitlines() if line.startswith("hand_driver")]
    assert ["hand_driver", "running", "321", "2"] == hd[0][:4]  # process table row
    assert hd[1][:3] == ["hand_driver", "ok", "321"] and "frames=" in out  # heartbeat row
    assert "== latest HAND_STATE ==" in out and "position: [0, 0, 0]" in out


@pytest.mark.skipif(shutil.which("tmux") is None, reason="this machine has no tmux")
def test_full_screen_view_through_tmux(lcm_url, traffic):
    sock = f"ggmon-test-{os.getpid()}"
    tmux = ["tmux", "-L", sock]
    cmd = f"LCM_DEFAULT_URL='{lcm_url}' {sys.executable} tools/monitor.py"
    subprocess.run([*tmux, "new-session", "-d", "-x", "110", "-y", "34", "-c", str(ROOT), cmd], check=True)

    def screen() -> str:
        return subprocess.run([*tmux, "capture-pane", "-p"], capture_output=True, text=True).stdout

    def wait_for(text: str, timeout: float = 8.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = screen()
            if text in s:
                return s
            time.sleep(0.1)
        raise AssertionError(f"{text!r} not on screen:\n{screen()}")

    try:
        s = wait_for("PROCESS_TABLE")
        assert "gentlegrasp monitor" in s and "CHANNEL" in s
        # first channel (alphabetical) is selected: HAND_STATE's decoded message is shown
        s = wait_for("HAND_STATE  gentlegrasp_msgs.hand_state_t")
        assert "round_trip_us:" in s
        subprocess.run([*tmux, "send-keys", "Down"], check=True)  # -> HEARTBEAT
        s = wait_for("HEARTBEAT  gentlegrasp_msgs.heartbeat_t")
        assert "name: 'hand_driver'" in s
        subprocess.run([*tmux, "send-keys", "Down"], check=True)  # -> MYSTERY
        s = wait_for("undecodable: unknown fingerprint")
        subprocess.run([*tmux, "send-keys", "Tab"], check=True)
        s = wait_for("supervisor on testhost")
        assert "frames=" in s
        subprocess.run([*tmux, "send-keys", "q"], check=True)
        end = time.monotonic() + 5
        while time.monotonic() < end and subprocess.run([*tmux, "has-session"], capture_output=True).returncode == 0:
            time.sleep(0.1)
        assert subprocess.run([*tmux, "has-session"], capture_output=True).returncode != 0, "q did not quit"
    finally:
        subprocess.run([*tmux, "kill-server"], capture_output=True)


def test_full_screen_refuses_a_pipe(lcm_url):
    r = subprocess.run([sys.executable, "tools/monitor.py"], cwd=ROOT, capture_output=True, text=True, timeout=20,
                       env=dict(os.environ, LCM_DEFAULT_URL=lcm_url))
    assert r.returncode == 2 and "--once" in r.stderr
