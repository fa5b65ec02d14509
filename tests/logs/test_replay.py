"""tools/replay.py: record -> replay -> record again is byte for byte; timing, speed, filters, rename,
start/duration, pause, loop; damaged logs replay what is intact with a clear error."""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import threading
import time
from pathlib import Path

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp import logs as ml
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import HAND_STATE, HEARTBEAT

T0 = 1_700_000_000_000_000_000


class Capture:
    """Everything published on the bus: (channel, data, monotonic receive time)."""

    def __init__(self, url: str) -> None:
        self.bus = Bus(url + "&recv_buf_size=4194304")  # --fast bursts overflow the default buffer
        self.got: list[tuple[str, bytes, float]] = []
        self.bus.subscribe_bytes(".*", lambda ch, d: self.got.append((ch, d, time.monotonic())), 100_000)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.bus.handle(0.02)

    def wait_count(self, n: int, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while len(self.got) < n and time.monotonic() < end:
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._t.join()


@pytest.fixture
def capture(lcm_url):
    c = Capture(lcm_url)
    yield c
    c.close()


def hs(i: int, utime: int | None = None) -> bytes:
    m = msgs.hand_state_t()
    m.utime = now_utime() if utime is None else utime
    m.seq = i
    return m.encode()


def synthetic_log(path: Path, n: int = 101, dt_ms: float = 10, channels=("A",), **kw) -> list[tuple[str, bytes, int]]:
    """n messages dt_ms apart (log time), round robin over channels."""
    w = ml.LogWriter(path, exact_path=True, chunk_kb=kw.pop("chunk_kb", 2), **kw)
    out = []
    for i in range(n):
        ch = channels[i % len(channels)]
        t = T0 + int(i * dt_ms * 1e6)
        d = hs(i, t // 1000)
        w.write(ch, d, t)
        out.append((ch, d, t))
    w.close()
    return out


def replay(procs, *args: str, **kw) -> subprocess.Popen:
    return procs.start("tools/replay.py", *args, **kw)


def finish(p: subprocess.Popen, timeout: float = 30) -> tuple[int, str]:
    out, _ = p.communicate(timeout=timeout)
    return p.returncode, out.decode()


def wait_heartbeat_ok(url: str, name: str = "logger", timeout: float = 10) -> None:
    bus = Bus(url)
    seen = threading.Event()
    bus.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda hb, _c, _t: hb.name == name and hb.state == 1 and seen.set())
    bus.start_thread()
    try:
        assert seen.wait(timeout), f"{name} never reported OK"
    finally:
        bus.close()


def test_record_replay_record_again_is_byte_for_byte(procs, lcm_url, tmp_path):
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    rec = procs.start("-m", "procs.logger", "--out", str(first), "--exclude", HEARTBEAT)
    wait_heartbeat_ok(lcm_url)
    pub = Bus(lcm_url)
    for i in range(300):
        pub.publish_raw(HAND_STATE, hs(i))
        if i % 30 == 0:
            pub.publish_raw("JUNK", os.urandom(40))  # not an LCM type: still replayed byte for byte
        if i % 100 == 0:
            big = msgs.tactile_preview_t()
            big.utime, big.size, big.data = now_utime(), 90_000, os.urandom(90_000)
            pub.publish("TACTILE_PREVIEW_THUMB", big)
        time.sleep(0.002 if i % 50 else 0.03)  # uneven spacing, to check the timing
    time.sleep(0.3)
    rec.send_signal(signal.SIGTERM)
    assert rec.wait(10) == 0
    rec2 = procs.start("-m", "procs.logger", "--out", str(second), "--exclude", HEARTBEAT)
    wait_heartbeat_ok(lcm_url)
    code, out = finish(replay(procs, str(first)))
    assert code == 0, out
    time.sleep(0.3)
    rec2.send_signal(signal.SIGTERM)
    assert rec2.wait(10) == 0
    a = list(ml.iter_messages(first))
    b = list(ml.iter_messages(second))
    assert len(a) == 300 + 10 + 3
    # per channel (the channels' groups are separate sockets: the order between groups is the order a
    # receiver served them in): the same bytes in the same order
    ca, cb = by_channel(a), by_channel(b)
    assert {c: [m.data for m in ms] for c, ms in cb.items()} == {c: [m.data for m in ms] for c, ms in ca.items()}
    # the original timing: intervals between messages match to a few milliseconds
    da = [(y.log_time_ns - x.log_time_ns) * 1e-6 for ms in ca.values() for x, y in zip(ms, ms[1:], strict=False)]
    db = [(y.log_time_ns - x.log_time_ns) * 1e-6 for c in ca for x, y in zip(cb[c], cb[c][1:], strict=False)]
    errs = [abs(x - y) for x, y in zip(da, db, strict=True)]
    assert statistics.median(errs) < 1.0
    span = [(ms[-1].log_time_ns - ms[0].log_time_ns) * 1e-6 for ms in (a, b)]
    assert span[0] == pytest.approx(span[1], abs=30)


def by_channel(log: list) -> dict[str, list]:
    out: dict[str, list] = {}
    for m in log:
        out.setdefault(m.channel, []).append(m)
    return out


def test_speed_and_fast(procs, capture, tmp_path):
    log = tmp_path / "s.mcap"
    sent = synthetic_log(log, n=101, dt_ms=10)  # 1 s of log
    code, out = finish(replay(procs, str(log), "--speed", "4"))
    assert code == 0, out
    capture.wait_count(101)
    got = capture.got
    assert [d for _, d, _ in got] == [d for _, d, _ in sent]
    assert 0.2 < got[-1][2] - got[0][2] < 0.33
    capture.got.clear()
    code, out = finish(replay(procs, str(log), "--fast"))
    assert code == 0 and "published 101 messages" in out
    capture.wait_count(101)
    assert [d for _, d, _ in capture.got] == [d for _, d, _ in sent]
    assert capture.got[-1][2] - capture.got[0][2] < 0.15


def test_filters_rename_start_duration(procs, capture, tmp_path):
    log = tmp_path / "f.mcap"
    sent = synthetic_log(log, n=300, dt_ms=5, channels=("A", "B", "C"))  # 1.5 s
    code, out = finish(replay(procs, str(log), "--fast", "--include", "A|B", "--exclude", "B",
                              "--rename", "A=Z", "--start", "0.5", "--duration", "0.2"))
    assert code == 0, out
    want = [d for ch, d, t in sent if ch == "A" and 0.5e9 <= t - T0 <= 0.7e9]
    capture.wait_count(len(want))
    time.sleep(0.1)
    assert {ch for ch, _, _ in capture.got} == {"Z"}
    assert [d for _, d, _ in capture.got] == want and len(want) == 13  # i = 102, 105 .. 138


def damaged_copies(tmp_path: Path) -> tuple[Path, list[tuple[str, bytes, int]]]:
    log = tmp_path / "good.mcap"
    return log, synthetic_log(log, n=400, dt_ms=1, chunk_kb=1)


def test_truncated_log_replays_the_intact_part_with_a_clear_error(procs, capture, tmp_path):
    log, sent = damaged_copies(tmp_path)
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    intact = [m.data for m in ml.iter_messages(cut, on_problem=None)]
    assert 100 < len(intact) < 400
    code, out = finish(replay(procs, str(cut), "--fast"))
    assert code == 1
    assert "error:" in out and "cut.mcap" in out and "truncated" in out and "Traceback" not in out
    capture.wait_count(len(intact))
    time.sleep(0.1)
    assert [d for _, d, _ in capture.got] == intact == [d for _, d, _ in sent][: len(intact)]


def test_corrupt_log_replays_the_intact_part_with_a_clear_error(procs, capture, tmp_path):
    log, sent = damaged_copies(tmp_path)
    data = bytearray(log.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 200] = os.urandom(200)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    intact = [m.data for m in ml.iter_messages(bad, on_problem=None)]
    assert 200 < len(intact) < 400 and intact[-1] == sent[-1][1]  # read past the damage
    code, out = finish(replay(procs, str(bad), "--fast"))
    assert code == 1 and "corrupt" in out and "bad.mcap" in out
    capture.wait_count(len(intact))
    time.sleep(0.1)
    assert [d for _, d, _ in capture.got] == intact


def test_unfinished_log_is_only_a_warning(procs, capture, tmp_path):
    w = ml.LogWriter(tmp_path / "k.mcap", chunk_kb=1)
    for i in range(50):
        w.write("A", hs(i, T0 // 1000), T0 + i * 1000)
    w.flush()  # no summary, as after a SIGKILL
    code, out = finish(replay(procs, str(w.path), "--fast"))
    assert code == 0 and "warning:" in out and "unfinished" in out
    capture.wait_count(50)
    assert len(capture.got) == 50


def test_paused_waits_for_sigusr1(procs, capture, tmp_path):
    log = tmp_path / "p.mcap"
    synthetic_log(log, n=20, dt_ms=1)
    p = replay(procs, str(log), "--paused", "--fast", stdin=subprocess.DEVNULL)
    time.sleep(0.8)
    assert capture.got == [] and p.poll() is None
    p.send_signal(signal.SIGUSR1)
    code, out = finish(p)
    assert code == 0 and "kill -USR1" in out
    capture.wait_count(20)
    assert len(capture.got) == 20


def test_loop_plays_again_until_stopped(procs, capture, tmp_path):
    log = tmp_path / "l.mcap"
    sent = synthetic_log(log, n=10, dt_ms=10)  # 0.09 s per pass
    p = replay(procs, str(log), "--loop")
    time.sleep(0.8)
    p.send_signal(signal.SIGTERM)
    code, _ = finish(p)
    assert code == 0
    datas = [d for _, d, _ in capture.got]
    assert len(datas) >= 30
    assert datas[:30] == [d for _, d, _ in sent] * 3


def test_missing_log_and_bad_arguments(procs, tmp_path):
    code, out = finish(replay(procs, str(tmp_path / "nope.mcap")))
    assert code == 2 and "no such log" in out
    code, out = finish(replay(procs, str(tmp_path / "nope.mcap"), "--rename", "bad"))
    assert code != 0
    log = tmp_path / "x.mcap"
    synthetic_log(log, n=2)
    code, out = finish(replay(procs, str(log), "--rename", "bad"))
    assert code != 0 and "IN=OUT" in out
