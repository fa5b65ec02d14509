"""Shared fixtures: every test gets its own LCM URL (own multicast port, ttl=0) so runs never hear
each other, and a way to start real processes that are always cleaned up."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gentlegrasp.comms import clock
from gentlegrasp.comms.channels import GROUPS
from gentlegrasp.system import pace

ROOT = Path(__file__).resolve().parent.parent


def _port_block() -> tuple[int, int]:
    """Ports below the kernel's ephemeral range: LCM binds the multicast port with SO_REUSEADDR, and
    any socket that the kernel gave the same port as an ephemeral source port (an LCM sender, a
    ur_rtde client) would make that bind fail with "Address already in use"."""
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    return 10000, max(10001, min(low, 65536))


TEST_SCALE_ENV = "GENTLEGRASP_TEST_TIME_SCALE"


def _session_clock() -> str:
    """On a machine too slow for the simulated system in real time, the whole session runs on one run
    clock (docs/decisions/0009): this process and every process a test starts, launch.py's runs
    included, so that a test's deadlines, the system's rates and every utime keep one time.
    GENTLEGRASP_TEST_TIME_SCALE=S sets the scale (1: real time); otherwise the machine's probe picks it."""
    if clock.scale != 1.0:
        return f"run clock: {clock.scale:g}x real time (inherited)"
    text = os.environ.get(TEST_SCALE_ENV, "auto")
    try:
        s = pace.parse_scale(text)
    except ValueError as exc:
        raise pytest.UsageError(f"{TEST_SCALE_ENV}: {exc}") from None
    note = f"{TEST_SCALE_ENV}={text}"
    if s is None:
        us = pace.measure_us()
        s, note = pace.choose_scale(us), f"this machine's probe {us:.0f} us"
    if s == 1.0:  # and so for every run a test starts: launch.py does not probe a machine a test keeps busy
        os.environ[clock.ENV_SCALE] = "1"
        return f"run clock: real time ({note})"
    clock.start(s)
    return f"run clock: {s:g}x real time ({note})"


SESSION_CLOCK = _session_clock()


def pytest_report_header() -> str:
    return SESSION_CLOCK


# for a test that sets its own run clock: launch.py keeps a session's slowed clock rather than take another
needs_real_time_session = pytest.mark.skipif(
    clock.scale != 1.0, reason=f"the session runs on a {clock.scale:g}x run clock, which launch.py keeps")


_lo, _hi = _port_block()
_STEP = len(GROUPS)  # a run's URL takes a port per group (bus.group_url)
_ports = itertools.cycle(range(_lo, _hi - _STEP, _STEP))
for _ in range((os.getpid() * 37) % ((_hi - _lo) // _STEP)):  # a different start per pytest process
    next(_ports)


def fresh_lcm_url() -> str:
    return f"udpm://239.255.76.67:{next(_ports)}?ttl=0"


@pytest.fixture
def lcm_url(monkeypatch: pytest.MonkeyPatch) -> str:
    """A private LCM URL for this test, also set as LCM_DEFAULT_URL for child processes."""
    url = fresh_lcm_url()
    monkeypatch.setenv("LCM_DEFAULT_URL", url)
    return url


class Procs:
    """Start processes of this repository; all are killed (with their groups) at teardown."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str, env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
        e = dict(os.environ, LCM_DEFAULT_URL=self.url, PYTHONUNBUFFERED="1")
        e.update(env or {})
        p = subprocess.Popen(
            [sys.executable, *args], cwd=ROOT, env=e, start_new_session=True,
            stdout=kw.pop("stdout", subprocess.PIPE), stderr=kw.pop("stderr", subprocess.STDOUT), **kw,
        )
        self.procs.append(p)
        return p

    def ur_emulator(self, host: str, log_path: Path, *extra: str, ready_s: float = 20.0) -> subprocess.Popen:
        """The UR controller emulator on host (its output to log_path), once its dashboard port accepts."""
        import socket

        log = open(log_path, "w")  # noqa: SIM115 (the child keeps it)
        p = self.start("-m", "gentlegrasp.sim.ur_emulator", "--host", host, *extra, stdout=log,
                       stderr=subprocess.STDOUT)
        deadline = time.monotonic() + ready_s
        while time.monotonic() < deadline:
            assert p.poll() is None, log_path.read_text()
            try:
                socket.create_connection((host, 29999), timeout=0.2).close()
                return p
            except OSError:
                time.sleep(0.05)
        raise AssertionError(f"emulator did not start on {host} (log: {log_path})")

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 5
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()


@pytest.fixture
def procs(lcm_url: str):
    p = Procs(lcm_url)
    yield p
    p.stop_all()


@pytest.fixture
def fake_v4l2(monkeypatch: pytest.MonkeyPatch):
    """cv2.VideoCapture is a FakeV4L2Capture, and /dev/video* exist."""
    import cv2
    from fakes import FakeV4L2Capture

    FakeV4L2Capture.opened = []
    monkeypatch.setattr(FakeV4L2Capture, "ignores_auto_exposure", False)
    monkeypatch.setattr(FakeV4L2Capture, "ignores_auto_wb", False)
    monkeypatch.setattr(FakeV4L2Capture, "delivers_fps", 0.0)
    monkeypatch.setattr(cv2, "VideoCapture", FakeV4L2Capture)
    real_exists = Path.exists
    monkeypatch.setattr(Path, "exists", lambda p: str(p).startswith("/dev/video") or real_exists(p))
    return FakeV4L2Capture
