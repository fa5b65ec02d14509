"""The disk fills under the logger: a real tmpfs (2 MB, in a private mount namespace) nearly filled by a
filler file. The logger must report 'disk full' clearly, keep everything it wrote before, keep running,
and resume in a new file (with a LOG_GAP note) once space is freed.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
from faultlib import report

import gentlegrasp_msgs as msgs
from gentlegrasp import logs as ml
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import HAND_STATE, HEARTBEAT

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
set -e
mount -t tmpfs -o size=2m tmpfs "$DISK"
dd if=/dev/zero of="$DISK/filler" bs=1k count=1700 2>/dev/null
"$PY" -m procs.logger --out "$DISK/run.mcap" --retry-s 0.3 --chunk-kb 16 --flush-s 0.1 &
LP=$!
while [ ! -e "$CTRL/free" ]; do sleep 0.05; done
rm -f "$DISK/filler"
while [ ! -e "$CTRL/stop" ]; do sleep 0.05; done
kill -INT $LP
set +e
wait $LP
echo $? > "$CTRL/rc"
cp "$DISK"/*.mcap "$CTRL/"
umount "$DISK"
"""


def _hand_state(i: int) -> bytes:
    m = msgs.hand_state_t()
    m.utime, m.seq, m.position = now_utime(), i, [i, 0, 0]
    return m.encode()


@pytest.mark.timeout(120)
def test_disk_full_under_the_logger(tmp_path: Path, lcm_url: str) -> None:
    import sys

    if shutil.which("unshare") is None:
        pytest.skip("this machine has no unshare (util-linux): no private mount namespace for a full disk")
    probe = subprocess.run(["unshare", "-m", "--propagation", "private", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"this machine does not allow a private mount namespace: {probe.stderr.decode().strip()}")
    disk, ctrl = tmp_path / "disk", tmp_path / "ctrl"
    disk.mkdir()
    ctrl.mkdir()
    bus = Bus(lcm_url)
    beats: list[msgs.heartbeat_t] = []
    bus.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, c, t: beats.append(m) if m.name == "logger" else None)
    env = {"DISK": str(disk), "CTRL": str(ctrl), "PY": sys.executable, "LCM_DEFAULT_URL": lcm_url,
           "PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(["unshare", "-m", "--propagation", "private", "sh", "-c", SCRIPT], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        def wait(pred, timeout: float, what: str) -> None:  # noqa: ANN001
            end = time.monotonic() + timeout
            while not pred():
                assert time.monotonic() < end, f"timed out waiting for {what}: {[b.detail for b in beats][-3:]}"
                assert p.poll() is None, p.stdout.read().decode()
                bus.handle(0.02)

        wait(lambda: any(b.state == msgs.heartbeat_t.OK for b in beats), 30, "the logger recording")
        sent = 0
        full_at: int | None = None
        while full_at is None or sent < 1000 + full_at:  # fill the disk, then keep sending a while
            bus.publish_raw(HAND_STATE, _hand_state(sent))
            sent += 1
            if sent % 40 == 0:
                bus.handle(0.005)
                if full_at is None and any(b.state == msgs.heartbeat_t.FAULT for b in beats):
                    full_at = sent
            assert sent < 200_000, "the disk never filled"
        fault = next(b for b in beats if b.state == msgs.heartbeat_t.FAULT)
        (ctrl / "free").touch()  # space comes back: recording must resume
        n_fault = len(beats)
        wait(lambda: any(b.state == msgs.heartbeat_t.OK for b in beats[n_fault:]), 30, "recording to resume")
        resumed_from = sent
        for _ in range(500):
            bus.publish_raw(HAND_STATE, _hand_state(sent))
            sent += 1
            if sent % 40 == 0:
                bus.handle(0.005)
        time.sleep(0.5)
        (ctrl / "stop").touch()
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    text = out.decode(errors="replace")
    assert "disk full" in fault.detail and str(disk) in fault.detail, fault.detail  # the reason and the file
    assert "disk full" in text and "Traceback" not in text, text[-2000:]
    assert (ctrl / "rc").read_text().strip() == "1"  # it ran through write errors: exit 1, a clear summary
    files = ml.series_paths(ctrl / "run.mcap")
    assert len(files) >= 2, [f.name for f in files]
    first = [m.msg.seq for m in ml.iter_messages(files[0], channels=[HAND_STATE], on_problem=None)]
    assert len(first) > 1000 and first == list(range(len(first))), "what was written before the disk filled was lost"
    later = [m.msg.seq for m in ml.iter_messages(files[1:], channels=[HAND_STATE], on_problem=None)]
    assert later and later[-1] == sent - 1 and all(s >= resumed_from - 2000 for s in later[:1])
    gaps = ml.log_gaps(files)
    assert gaps and gaps[0].reason == "after-error"
    report("disk-full", written_before_full=len(first), sent=sent, lost=sent - len(first) - len(later),
           detail=fault.detail, gap_s=round(gaps[0].duration_s or -1, 3), files=len(files))
