"""procs/logger.py as a process on a private bus: exact recording, clean stop, SIGKILL loss bound,
unwritable path, full disk, restart gap, rotation, channel filters, JSON copies."""

from __future__ import annotations

import os
import resource
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

import gentlegrasp_msgs as msgs
from gentlegrasp import logs as ml
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import HAND_COMMAND, HAND_STATE, HEARTBEAT
from gentlegrasp.node.runtime import heartbeat_counters

ROOT = Path(__file__).resolve().parents[2]

# documented in docs/logging.md: after SIGKILL, only messages received in the last flush interval
# (0.25 s) plus scheduling delay are lost; measured worst 0.22 s (tools/bench_logger.py kill)
LOSS_BOUND_S = 0.25 + 0.15


class Watch:
    """Heartbeats of one process name, seen on the bus."""

    def __init__(self, url: str, name: str) -> None:
        self.bus = Bus(url, name="test")
        self.name = name
        self.beats: list = []
        self.bus.subscribe(HEARTBEAT, msgs.heartbeat_t, self._cb)
        self.bus.start_thread()

    def _cb(self, hb, _ch, _t) -> None:
        if hb.name == self.name:
            self.beats.append(hb)

    def wait_state(self, state: int, timeout: float = 10.0, proc: subprocess.Popen | None = None):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for hb in list(self.beats):
                if hb.state == state:
                    return hb
            if proc is not None and proc.poll() is not None and state != msgs.heartbeat_t.FAULT:
                raise AssertionError(f"logger exited early: {proc.communicate()[0]}")
            time.sleep(0.02)
        raise AssertionError(f"no heartbeat state {state} from {self.name}; saw {[h.state for h in self.beats]}")

    def close(self) -> None:
        self.bus.close()


@pytest.fixture
def watch(lcm_url):
    w = Watch(lcm_url, "logger")
    yield w
    w.close()


def start_logger(procs, out: Path, *extra: str, **kw) -> subprocess.Popen:
    return procs.start("-m", "procs.logger", "--out", str(out), *extra, **kw)


def stop_logger(p: subprocess.Popen, timeout: float = 15) -> tuple[int, str]:
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=timeout)
    return p.returncode, out.decode() if isinstance(out, bytes) else (out or "")


def hand_state(i: int) -> bytes:
    m = msgs.hand_state_t()
    m.utime = now_utime()
    m.seq = i
    m.position = [i, 0, 0]
    return m.encode()


def send_hand_states(url: str, n: int) -> None:
    """n HAND_STATE messages (seq 0..n-1) 2 ms apart, then time for the logger to take them."""
    pub = Bus(url)
    for i in range(n):
        pub.publish_raw(HAND_STATE, hand_state(i))
        time.sleep(0.002)
    time.sleep(0.3)


def recorded(paths, exclude=(HEARTBEAT,)) -> list[ml.LogMessage]:
    return [m for m in ml.iter_messages(paths, on_problem=None) if m.channel not in exclude]


def test_records_every_channel_byte_exact_and_finishes_cleanly(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out)
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    sent = []
    for i in range(400):
        d = hand_state(i)
        pub.publish_raw(HAND_STATE, d)
        sent.append((HAND_STATE, d))
        if i % 40 == 0:
            junk = b"not an lcm type %d" % i
            pub.publish_raw("JUNK", junk)
            sent.append(("JUNK", junk))
        if i % 100 == 0:  # 70 kB: several UDP fragments
            big = msgs.tactile_preview_t()
            big.utime, big.size, big.data = now_utime(), 70_000, os.urandom(70_000)
            pub.publish("TACTILE_PREVIEW_INDEX", big)
            sent.append(("TACTILE_PREVIEW_INDEX", big.encode()))
        time.sleep(0.0005)
    time.sleep(0.5)
    code, err = stop_logger(p)
    assert code == 0, err
    assert "dropped 0" in err
    got = recorded(out)
    # every message, byte-exact, in the order sent on its channel (the channels' groups are separate
    # sockets: the order between groups is the order the logger served them in)
    def by_channel(pairs):
        return {c: [d for c2, d in pairs if c2 == c] for c in {c for c, _ in pairs}}

    assert by_channel([(m.channel, m.data) for m in got]) == by_channel(sent)
    assert len(got) == len(sent)
    for m in got:
        if m.channel == HAND_STATE:
            assert m.publish_time_ns == m.msg.utime * 1000
            assert 0 <= m.log_time_ns - m.publish_time_ns < 2e9  # received after it was sent (same host)
        if m.channel == "JUNK":
            assert m.type_name == "unknown" and m.publish_time_ns == m.log_time_ns
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()  # a clean stop writes the summary
    assert summary is not None and summary.statistics.message_count >= len(sent)
    times = [m.log_time_ns for m in got]
    assert times == sorted(times)  # log_time never steps backwards


def hand_command(i: int) -> bytes:
    m = msgs.hand_command_t()
    m.utime = now_utime()
    m.reference = i
    return m.encode()


def test_log_times_are_each_messages_arrival_across_groups(procs, lcm_url, watch, tmp_path):
    """HAND_STATE and HAND_COMMAND travel in different multicast groups, which the logger reads one socket
    after the other in each batch: every message must still be logged at its own arrival time, so the log
    is in the order the messages were sent and a message's log time is not its batch's newest."""
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out)
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    sent = []
    for i in range(300):
        ch, d = (HAND_STATE, hand_state(i)) if i % 2 == 0 else (HAND_COMMAND, hand_command(i))
        pub.publish_raw(ch, d)
        sent.append((ch, d))
        time.sleep(0.0005)  # ~40 messages in each of the logger's 20 ms batches
    time.sleep(0.5)
    code, err = stop_logger(p)
    assert code == 0, err
    got = recorded(out)
    assert [(m.channel, m.data) for m in got] == sent  # one order across both groups: the order sent
    times = [m.log_time_ns for m in got]
    assert times == sorted(times)
    assert len(set(times)) >= 0.95 * len(times)  # each its own time, not its batch's
    late = [m.log_time_ns - m.publish_time_ns for m in got]
    assert min(late) >= 0
    assert sorted(late)[len(late) // 2] < 5e6  # arrival, not when the logger got to it (up to 20 ms later)


def test_json_copies(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out, "--json", "--json-exclude", "TACTILE_PREVIEW_.*", "--json-max-hz", "0")
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    for i in range(50):
        pub.publish_raw(HAND_STATE, hand_state(i))
        pub.publish("TACTILE_PREVIEW_THUMB", msgs.tactile_preview_t())
        time.sleep(0.001)
    time.sleep(0.3)
    code, err = stop_logger(p)
    assert code == 0, err
    js = [m for m in ml.iter_messages(out, include_json=True) if m.channel == HAND_STATE + ml.JSON_SUFFIX]
    assert [m.msg["seq"] for m in js] == list(range(50))
    assert js[3].msg["position"] == [3, 0, 0] and js[3].encoding == "json"
    topics = {m.channel for m in ml.iter_messages(out, include_json=True)}
    assert "TACTILE_PREVIEW_THUMB" in topics and "TACTILE_PREVIEW_THUMB/json" not in topics


def test_sigkill_loses_at_most_the_documented_bound(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out)
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    sent: list[tuple[int, int]] = []  # (seq, send utime)
    stop = threading.Event()

    def publisher() -> None:
        i = 0
        while not stop.is_set():
            d = hand_state(i)
            pub.publish_raw(HAND_STATE, d)
            sent.append((i, msgs.hand_state_t.decode(d).utime))
            i += 1
            time.sleep(0.001)

    t = threading.Thread(target=publisher)
    t.start()
    time.sleep(1.5)
    t_kill = now_utime()
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    stop.set()
    t.join()
    problems: list[ml.LogProblem] = []
    got = [m.msg.seq for m in ml.iter_messages(out, channels=[HAND_STATE], on_problem=problems.append)]
    assert [pr.kind for pr in problems] == ["unfinished"]  # readable, nothing damaged
    # the mcap library's own stream reader reads the same messages (it ends with EndOfFile: no footer)
    theirs = []
    with open(out, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, McapMessage):
                    theirs.append(rec)
        except EndOfFile:
            pass
    assert len([m for m in theirs if m.data[:8] == msgs.hand_state_t._get_packed_fingerprint()]) == len(got)
    assert got == list(range(len(got))), "what survives a SIGKILL is a prefix, without holes"
    before = [(s, u) for s, u in sent if u <= t_kill]
    lost = [(s, u) for s, u in before if s >= len(got)]
    assert len(got) > 500
    if lost:
        window = (t_kill - lost[0][1]) * 1e-6
        assert window <= LOSS_BOUND_S, f"lost the last {window:.3f} s ({len(lost)} messages)"


def test_unwritable_path_is_a_clear_error(procs, watch, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    p = start_logger(procs, blocker / "logs" / "run.mcap")
    hb = watch.wait_state(msgs.heartbeat_t.FAULT, proc=p)
    out, _ = p.communicate(timeout=10)
    text = out.decode()
    assert p.returncode == 2
    assert "cannot create log file" in text and str(blocker) in text
    assert "Traceback" not in text
    assert "cannot create log file" in hb.detail


def test_full_disk_is_reported_keeps_data_and_resumes(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    limit = 120_000

    def small_disk() -> None:  # every file this process writes stops at `limit` bytes (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    p = start_logger(procs, out, "--retry-s", "0.3", "--chunk-kb", "8", preexec_fn=small_disk)
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    for i in range(4000):
        pub.publish_raw(HAND_STATE, hand_state(i))
        if i % 50 == 0:
            time.sleep(0.005)
    hb = watch.wait_state(msgs.heartbeat_t.FAULT, proc=p)
    assert "file size limit" in hb.detail and "run.mcap" in hb.detail
    time.sleep(0.8)
    code, err = stop_logger(p)
    assert code == 1 and "file size limit" in err and "Traceback" not in err
    files = ml.series_paths(out)
    assert len(files) >= 2 and files[0].stat().st_size <= limit
    first = [m.msg.seq for m in ml.iter_messages(files[0], channels=[HAND_STATE], on_problem=None)]
    assert len(first) > 500 and first == list(range(len(first)))  # what was written is kept
    gaps = ml.log_gaps(files)
    assert gaps and gaps[0].reason == "after-error" and gaps[0].previous_file == "run.mcap"


def test_restart_writes_a_new_file_and_marks_the_gap(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    pub = Bus(lcm_url)
    for run in range(2):
        watch.beats.clear()
        p = start_logger(procs, out)
        watch.wait_state(msgs.heartbeat_t.OK, proc=p)
        for i in range(20):
            pub.publish_raw(HAND_STATE, hand_state(run * 100 + i))
        time.sleep(0.3)
        assert stop_logger(p)[0] == 0
    files = ml.series_paths(out)
    assert [f.name for f in files] == ["run.mcap", "run.001.mcap"]
    assert [m.msg.seq for m in recorded(files[0])] == list(range(20))
    assert [m.msg.seq for m in recorded(files[1])] == list(range(100, 120))
    (gap,) = ml.log_gaps(files)
    assert gap.file == "run.001.mcap" and gap.previous_file == "run.mcap" and gap.reason == "restart"
    last_first = max(m.log_time_ns for m in ml.iter_messages(files[0]))
    assert gap.previous_end_ns == last_first and gap.previous_complete
    assert 0 < gap.duration_s < 30


def test_rotation_by_size(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out, "--rotate-mb", "0.05", "--chunk-kb", "8", "--compression", "none")
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    for i in range(2000):
        pub.publish_raw(HAND_STATE, hand_state(i))
        if i % 20 == 0:
            time.sleep(0.002)
    time.sleep(0.5)
    assert stop_logger(p)[0] == 0
    files = ml.series_paths(out)
    assert len(files) >= 3
    for f in files:
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary() is not None
    assert [m.msg.seq for m in recorded(files)] == list(range(2000))


def test_channel_filters(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out, "--channels", "HAND_.*", "--exclude", HAND_COMMAND)
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    for i in range(30):
        pub.publish_raw(HAND_STATE, hand_state(i))
        pub.publish(HAND_COMMAND, msgs.hand_command_t())
        pub.publish_raw("OTHER", b"x" * 10)
    time.sleep(0.3)
    assert stop_logger(p)[0] == 0
    assert {m.channel for m in ml.iter_messages(out)} == {HAND_STATE}
    counters = heartbeat_counters(watch.beats[-1])
    assert counters["excluded"] == 30 and counters["written"] == 30 and counters["dropped"] == 0


def test_bad_regex_and_help(procs, tmp_path):
    for opt in ("--exclude", "--channels"):
        p = start_logger(procs, tmp_path / f"x{opt}.mcap", opt, "([")
        out, _ = p.communicate(timeout=20)
        assert p.returncode == 2 and "regex" in out.decode() and "Traceback" not in out.decode(), out
        assert not (tmp_path / f"x{opt}.mcap").exists()  # bad configuration: no file
    r = subprocess.run([sys.executable, "-m", "procs.logger", "--help"], cwd=Path(__file__).resolve().parents[2],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--rotate-mb" in r.stdout and "--flush-s" in r.stdout


def test_queue_overflow_drops_are_counted_and_visible_as_sequence_gaps(procs, lcm_url, watch, tmp_path):
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out, "--max-queue-mb", "0.003")  # room for ~30 messages
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    for i in range(3000):  # one burst, faster than the writer thread takes them off
        pub.publish_raw(HAND_STATE, hand_state(i))
    watch.wait_state(msgs.heartbeat_t.DEGRADED, proc=p)
    time.sleep(0.3)  # the queue drains; messages after the burst are written again, after its gap
    for i in range(3000, 3005):
        pub.publish_raw(HAND_STATE, hand_state(i))
        time.sleep(0.02)
    time.sleep(0.3)
    code, err = stop_logger(p)
    assert code == 0
    c = heartbeat_counters(watch.beats[-1])
    assert c["dropped"] > 0 and c["written"] + c["dropped"] == c["received"]
    got = [m for m in ml.iter_messages(out, channels=[HAND_STATE])]
    seqs = [m.sequence for m in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert 0 < seqs[-1] + 1 - len(seqs) <= c["dropped"]  # each gap is a counted drop
    assert [m.msg.seq for m in got] == seqs  # the logger's sequence counts every received message


def flood_while_stopped(p: subprocess.Popen, pub: Bus, n: int) -> None:
    """n HAND_STATE messages sent while the logger is stopped (SIGSTOP): a logger that cannot read for a
    while, as on a busy machine; it runs again after the flood."""
    os.kill(p.pid, signal.SIGSTOP)
    try:
        for i in range(n):
            pub.publish_raw(HAND_STATE, hand_state(i))
    finally:
        os.kill(p.pid, signal.SIGCONT)


def test_datagrams_lost_in_full_socket_buffers_are_counted_and_said(procs, lcm_url, watch, tmp_path):
    """A logger that could not read for a while (a busy machine) loses what its socket buffers had no room
    for: it cannot get those back, but it counts them (kernel_dropped), says so (DEGRADED, a warning, the
    summary), and every datagram sent is either in the log or counted."""
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out, "--recv-buf-mb", "1")
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    pub = Bus(lcm_url)
    sent = 20_000  # more than a 1 MB socket buffer holds
    flood_while_stopped(p, pub, sent)
    time.sleep(0.5)
    pub.publish_raw(HAND_STATE, hand_state(sent))  # the kernel reports a loss with the next datagram
    sent += 1
    end = time.monotonic() + 10.0

    def counters() -> dict[str, int]:
        return heartbeat_counters(watch.beats[-1])

    while counters().get("kernel_dropped", 0) == 0:
        assert time.monotonic() < end, f"no heartbeat counted the lost datagrams: {counters()}"
        time.sleep(0.05)
    hb = watch.wait_state(msgs.heartbeat_t.DEGRADED, proc=p)
    assert "socket buffers full" in hb.detail
    code, err = stop_logger(p)
    assert code == 0 and "datagrams lost before the logger read them" in err
    lost = counters()["kernel_dropped"]
    logged = sum(1 for _ in ml.iter_messages(out, channels=[HAND_STATE]))
    assert lost > 0 and logged + lost == sent
    assert f"lost in full socket buffers {lost}" in err


def test_the_default_buffers_ride_out_a_stall_that_a_small_one_cannot(procs, lcm_url, watch, tmp_path):
    """The logger asks for socket buffers that hold seconds of the system's traffic (--recv-buf-mb): a
    logger stopped while 8,000 messages arrive (8 s of HAND_STATE at 1 kHz) loses none of them; a
    logger with 1 MB buffers loses some of the same flood."""
    if os.geteuid() != 0 and int(Path("/proc/sys/net/core/rmem_max").read_text()) < 16 * 1024 * 1024:
        pytest.skip("net.core.rmem_max caps the logger's buffers here (and it says so at start)")
    lost = {}
    pub = Bus(lcm_url)
    for mb in ("16", "1"):
        out = tmp_path / f"run{mb}.mcap"
        p = start_logger(procs, out, "--recv-buf-mb", mb)
        watch.wait_state(msgs.heartbeat_t.OK, proc=p)
        sent = 8_000
        flood_while_stopped(p, pub, sent)
        time.sleep(1.0)
        code, err = stop_logger(p)
        assert code == 0, err
        logged = sum(1 for _ in ml.iter_messages(out, channels=[HAND_STATE]))
        lost[mb] = sent - logged
        assert "socket receive buffers of" not in err  # granted as asked: no warning
    assert lost["16"] == 0 and lost["1"] > 0, lost


def test_a_capped_buffer_is_warned_about_with_the_fix() -> None:
    """When net.core.rmem_max held the logger's sockets under what it asked, the logger says so at start,
    with the sysctl that lifts the cap; granted as asked, it says nothing."""
    from procs.logger import buffer_shortfall

    class Capped:
        def __init__(self, got: int) -> None:
            self.got = got

        def receive_buffers(self) -> list[tuple[str, int, int]]:
            return [("main", 16 << 20, self.got), ("hand_state", 16 << 20, self.got)]

    text = buffer_shortfall(Capped(212992))
    assert "208 KiB, not the 16384 KiB asked (2 of 2 groups)" in text
    assert "sysctl -w net.core.rmem_max=16777216" in text
    assert buffer_shortfall(Capped(16 << 20)) == ""
    assert buffer_shortfall(object()) == ""  # a bus that cannot tell (a replay, LCM's receivers)


def test_json_copies_are_decimated_raw_messages_are_not(procs, lcm_url, watch, tmp_path):
    """--json-max-hz caps the JSON copies of each channel; every raw message is still recorded."""
    out = tmp_path / "run.mcap"
    p = start_logger(procs, out, "--json", "--json-max-hz", "20")
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    send_hand_states(lcm_url, 300)
    code, err = stop_logger(p)
    assert code == 0, err
    got = list(ml.iter_messages(out, include_json=True))
    raw = [m for m in got if m.channel == HAND_STATE]
    js = [m for m in got if m.channel == HAND_STATE + ml.JSON_SUFFIX]
    assert [m.msg.seq for m in raw] == list(range(300))
    span_s = (raw[-1].log_time_ns - raw[0].log_time_ns) * 1e-9
    assert 2 <= len(js) <= span_s * 20 + 2, (len(js), span_s)
    assert js[0].msg["seq"] == 0  # the first message of a channel always gets its copy


def test_copies_after_the_run_equal_the_live_ones(procs, lcm_url, watch, tmp_path):
    """--copies-after records raw while running and adds the JSON copies and Foxglove views at the stop:
    the same copies (after --json-exclude and --json-max-hz) as a logger writing them live, the raw
    messages unchanged, the metadata saying what the file holds."""
    live, after = tmp_path / "live.mcap", tmp_path / "after.mcap"
    flags = ("--json", "--json-exclude", "TACTILE_PREVIEW_.*", "--json-max-hz", "20", "--foxglove")
    p_live = start_logger(procs, live, *flags, "--name", "logger")
    watch.wait_state(msgs.heartbeat_t.OK, proc=p_live)
    p_after = start_logger(procs, after, *flags, "--copies-after", "--name", "logger_after")
    after_watch = Watch(lcm_url, "logger_after")
    try:
        after_watch.wait_state(msgs.heartbeat_t.OK, proc=p_after)
        pub = Bus(lcm_url)
        for i in range(200):
            pub.publish_raw(HAND_STATE, hand_state(i))
            if i % 20 == 0:
                pub.publish("TACTILE_PREVIEW_THUMB", msgs.tactile_preview_t())
            time.sleep(0.002)
        time.sleep(0.3)
    finally:
        after_watch.close()
    for p in (p_live, p_after):
        code, err = stop_logger(p)
        assert code == 0, err

    def content(path: Path, json: bool) -> list[tuple]:
        return [(m.channel, m.sequence, m.data if m.encoding == "lcm" else m.msg)
                for m in ml.iter_messages(path, include_json=json, on_problem=None)
                if m.channel.startswith(HAND_STATE)]

    assert content(after, False) == content(live, False) and len(content(after, False)) == 200  # same raw
    js_live = [c for c in content(live, True) if c[0].endswith(ml.JSON_SUFFIX)]
    js_after = [c for c in content(after, True) if c[0].endswith(ml.JSON_SUFFIX)]
    assert 2 <= len(js_after) < 200 and len(js_after) == pytest.approx(len(js_live), abs=1)
    topics = {m.channel for m in ml.iter_messages(after, include_json=True, on_problem=None)}
    assert "TACTILE_PREVIEW_THUMB" in topics and "TACTILE_PREVIEW_THUMB/json" not in topics
    assert any(t.startswith("/viz/") for t in topics)  # the Foxglove views were added
    meta = dict(ml.read_metadata(after))[ml.META_LOG]
    assert meta["json"] == "true" and meta["foxglove_views"] == "true" and meta["series"] == "after.mcap"
    assert not list(tmp_path.glob(".*.copies"))  # no partial copy left behind


def test_a_recording_over_copies_after_max_stays_raw_and_names_the_command(procs, lcm_url, watch, tmp_path):
    """A run too long for the copies at the stop (--copies-after-max) keeps its raw recording whole and
    prints the tools/add_copies.py command, which then adds the same copies the stop would have."""
    out = tmp_path / "long.mcap"
    flags = ("--json", "--json-exclude", "TACTILE_PREVIEW_.*", "--json-max-hz", "20", "--foxglove", "--copies-after",
             "--chunk-kb", "64")
    p = start_logger(procs, out, *flags, "--copies-after-max", "50")
    watch.wait_state(msgs.heartbeat_t.OK, proc=p)
    send_hand_states(lcm_url, 120)
    code, err = stop_logger(p)
    assert code == 0, err
    assert "more than --copies-after-max 50" in err
    cmd = err.split("add them with: ", 1)[1].splitlines()[0]
    assert cmd.startswith("python tools/add_copies.py") and str(out) in cmd and "'TACTILE_PREVIEW_.*'" in cmd
    assert "--chunk-kb 64" in cmd  # the rewrite keeps the recording's chunk size
    raw = recorded(out)
    assert len(raw) == 120
    assert not [m for m in ml.iter_messages(out, include_json=True, on_problem=None)
                if m.channel.endswith(ml.JSON_SUFFIX) or m.channel.startswith("/viz/")]
    argv = shlex.split(cmd)
    r = subprocess.run([sys.executable, *argv[1:]], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    topics = [m.channel for m in ml.iter_messages(out, include_json=True, on_problem=None)]
    js = [t for t in topics if t.endswith(ml.JSON_SUFFIX)]
    assert 2 <= len(js) < 120 and any(t.startswith("/viz/") for t in topics)
    assert [(m.channel, m.sequence, m.data) for m in recorded(out)] == [(m.channel, m.sequence, m.data) for m in raw]
