"""The supervisor, with small real processes: restart after SIGKILL, crash-loop limit, clean stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import needs_real_time_session

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import clock
from gentlegrasp.comms.bus import Bus
from gentlegrasp.comms.channels import ESTOP, HEARTBEAT, PROCESS_TABLE
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.system.profile import ProfileError, load_profile, parse_profile

ROOT = Path(__file__).resolve().parents[2]

PROFILE = """
[profile]
name = "test"
release_wait_s = 0.0

[defaults]
heartbeat_timeout_s = 1.0
stop_timeout_s = 2.0

[[process]]
name = "steady"
cmd = ["tests/procs/dummy.py", "--name", "steady", "--spawn-child"]
restart = "always"

[[process]]
name = "crasher"
cmd = ["tests/procs/dummy.py", "--name", "crasher", "--crash-after", "0.05"]
restart = "on-failure"
max_restarts = 3
restart_window_s = 30

[[process]]
name = "stubborn"
cmd = ["tests/procs/dummy.py", "--name", "stubborn", "--ignore-sigint"]
stop_timeout_s = 0.5
"""


class TableWatch:
    def __init__(self, url: str) -> None:
        self.bus = Bus(url)
        self.table: dict[str, msgs.process_info_t] = {}
        self.heartbeats: dict[str, msgs.heartbeat_t] = {}
        self.bus.subscribe(PROCESS_TABLE, msgs.process_table_t, self._on_table)
        self.bus.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, c, t: self.heartbeats.__setitem__(m.name, m))

    def _on_table(self, msg: msgs.process_table_t, _c: str, _t: int) -> None:
        self.table = {p.name: p for p in msg.processes}

    def wait_for(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.bus.handle(0.02)
            if pred():
                return True
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _descendants(pid: int) -> set[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True).stdout
    children: dict[int, list[int]] = {}
    for line in out.split("\n"):
        if line.strip():
            p, pp = map(int, line.split())
            children.setdefault(pp, []).append(p)
    found, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            found.add(c)
            todo.append(c)
    return found


def start_launch(profile: Path, lcm_url: str) -> subprocess.Popen:
    """launch.py with a profile on the test's bus, its output captured, in its own process group."""
    return subprocess.Popen(
        [sys.executable, "launch.py", "--profile", str(profile), "--no-colour"], cwd=ROOT,
        env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def test_supervisor_restart_crashloop_and_clean_stop(tmp_path: Path, lcm_url: str) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text(PROFILE)
    watch = TableWatch(lcm_url)
    launch = start_launch(prof, lcm_url)
    try:
        assert watch.wait_for(lambda: watch.table.get("steady") and watch.table["steady"].state == "running", 10)
        # A crash-looping process is marked failed after its limit.
        assert watch.wait_for(lambda: watch.table.get("crasher") and watch.table["crasher"].state == "failed", 10)
        assert watch.table["crasher"].restarts == 3
        # SIGKILL the steady one: it is back (new pid, running) within 1 s; its orphan dies.
        old = watch.table["steady"].pid
        orphan = _descendants(old)
        assert orphan
        os.kill(old, signal.SIGKILL)
        t0 = time.monotonic()
        assert watch.wait_for(lambda: watch.table["steady"].pid not in (0, old), 1.0)
        assert time.monotonic() - t0 < 1.0
        assert watch.table["steady"].restarts == 1
        time.sleep(0.2)
        assert not [p for p in orphan if _alive(p)]
        assert watch.wait_for(lambda: len(_descendants(launch.pid)) >= 3, 5)
        everything = _descendants(launch.pid)
        assert len(everything) >= 3  # steady, its grandchild, stubborn
        # Ctrl-C: everything ends, no process left, even one that ignores SIGINT and a grandchild.
        os.kill(launch.pid, signal.SIGINT)
        out, _ = launch.communicate(timeout=20)
        text = out.decode()
        assert launch.returncode == 0, text
        assert "[steady" in text and "steady stopping cleanly" in text
        time.sleep(0.2)
        left = [p for p in everything if _alive(p)]
        assert not left, f"left behind: {left}\n{text}"
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGKILL)
            launch.wait()


def test_required_process_failure_ends_the_run(tmp_path: Path, lcm_url: str) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text("""
[[process]]
name = "must"
cmd = ["tests/procs/dummy.py", "--name", "must", "--crash-after", "0.2"]
restart = "never"
required = true
[[process]]
name = "other"
cmd = ["tests/procs/dummy.py", "--name", "other"]
""")
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--no-colour"], cwd=ROOT,
                       env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True, timeout=30)
    assert r.returncode == 1
    assert "required process must exited" in r.stdout


def test_processes_start_after_what_they_wait_for_is_ready(tmp_path: Path, lcm_url: str) -> None:
    """`after`: a process starts only once the processes it names have reported ready, however long their
    start takes; the supervisor says what it waits for meanwhile, and then that all are ready."""
    prof = tmp_path / "p.toml"
    prof.write_text("""
[profile]
release_wait_s = 0.0
[[process]]
name = "late"
cmd = ["tests/procs/dummy.py", "--name", "late"]
after = ["slow"]
[[process]]
name = "slow"
cmd = ["tests/procs/dummy.py", "--name", "slow", "--ready-after", "4"]
""")
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--no-colour", "--duration", "8"],
                       cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True,
                       timeout=60)
    out = r.stdout
    assert r.returncode == 0, out
    assert "waiting for late (not started: after slow); slow (no heartbeat yet)" in out
    ready = out.index("slow ready after")
    assert out.index("late started") > ready  # its first line comes after the one it waits for is ready
    assert "all 2 processes ready" in out[ready:]


def test_a_process_that_never_becomes_ready_ends_the_run_naming_it(tmp_path: Path, lcm_url: str) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text("""
[profile]
release_wait_s = 0.0
[[process]]
name = "stuck"
cmd = ["tests/procs/dummy.py", "--name", "stuck", "--never-ready"]
ready_timeout_s = 2.0
[[process]]
name = "next"
cmd = ["tests/procs/dummy.py", "--name", "next"]
after = ["stuck"]
""")
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--no-colour", "--duration", "20"],
                       cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1, r.stdout
    assert "OUTCOME: failure; stuck not ready" in r.stdout
    assert "it last reported: starting: never ready" in r.stdout
    assert "[next" not in r.stdout  # what waited for it never started


def test_duration_only_without_and_list(tmp_path: Path, lcm_url: str) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text(PROFILE)
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--list"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "steady" in r.stdout and "crasher" in r.stdout
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--only", "steady", "--duration", "1.5",
                        "--no-colour"], cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=lcm_url),
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout
    assert 1.5 <= time.monotonic() - t0 < 15
    assert "[steady" in r.stdout and "[crasher" not in r.stdout
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--without", "nosuch"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "nosuch" in r.stderr


@needs_real_time_session
def test_a_simulated_run_goes_slower_than_real_time_when_told_and_hardware_never(tmp_path: Path, lcm_url: str) -> None:
    """A profile with a time_scale runs its processes on run time (--duration is run time too);
    one without (real hardware), or spread over several hosts, refuses a scale before starting anything."""
    prof = tmp_path / "p.toml"
    prof.write_text(PROFILE + '\n[vars]\ntime_scale = "1"\n')
    env = dict(os.environ, LCM_DEFAULT_URL=lcm_url)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--only", "steady", "--duration", "1.0",
                        "--no-colour", "--set", "time_scale=0.5"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    assert 2.0 <= time.monotonic() - t0 < 20  # 1 s of run time at half speed
    assert "time: 0.5x real time (time_scale=0.5)" in r.stdout
    for profile, says in ((ROOT / "profiles" / "hardware.toml", "real devices cannot be slowed"),
                          (ROOT / "profiles" / "sim-multihost.toml", "several hosts"),
                          (prof, "'auto' or a number")):
        value = "fast" if profile == prof else "0.5"
        r = subprocess.run([sys.executable, "launch.py", "--profile", str(profile), "--set", f"time_scale={value}",
                            "--duration", "0"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and says in r.stderr, (profile, r.stdout, r.stderr)


def test_a_launch_started_on_a_run_clock_keeps_it(tmp_path: Path, lcm_url: str) -> None:
    """A slowed test session starts launch.py with its clock in the environment: the run keeps that
    clock (no probe, no new epoch), refuses another scale, and a profile of real devices refuses it."""
    prof = tmp_path / "p.toml"
    prof.write_text(PROFILE + '\n[vars]\ntime_scale = "auto"\n')
    env = dict(os.environ, LCM_DEFAULT_URL=lcm_url, **clock.environment(0.5, clock.wall_time_ns()))
    t0 = clock.wall_monotonic()
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--only", "steady", "--duration", "1.0",
                        "--no-colour"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    assert 2.0 <= clock.wall_monotonic() - t0 < 20
    assert "time: 0.5x real time, the clock of the process that started launch.py" in r.stdout
    for profile, value, says in ((prof, "0.75", "cannot run at 0.75x"),
                                 (ROOT / "profiles" / "hardware.toml", "1", "runs real devices in real time")):
        r = subprocess.run([sys.executable, "launch.py", "--profile", str(profile), "--set", f"time_scale={value}",
                            "--duration", "0"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and says in r.stderr, (profile, r.stdout, r.stderr)


@pytest.mark.parametrize(
    "body, line, field",
    [
        ('[[process]]\nname = "a"\ncmd = ["x.py"]\nrestart = "sometimes"\n', 4, "a.restart"),
        ('[[process]]\nname = "a"\ncmd = ["x.py"]\n[[process]]\nname = "b"\ncmd = "y.py"\n', 6, "b.cmd"),
        ('[[process]]\nname = "a"\ncmd = ["x.py"]\nmax_restarts = "3"\n', 4, "a.max_restarts"),
        ('[[process]]\nname = "a"\ncmd = ["x.py"]\ncolour = true\n', 4, "a.colour"),
        ('[[process]]\nname = "a"\ncmd = ["x.py"\n', 3, "syntax"),
        ('[[process]]\nname = "a"\ncmd = ["x.py"]\n[[process]]\nname = "a"\ncmd = ["x.py"]\n', 5, "process[1].name"),
        ('[[process]]\nname = "a"\ncmd = ["x.py"]\nafter = ["b"]\n', 4, "a.after"),
        ('[[process]]\nname = "a"\ncmd = ["x.py"]\nafter = ["b"]\n[[process]]\nname = "b"\ncmd = ["x.py"]\n'
         'after = ["a"]\n', 4, "a.after"),
    ],
)
def test_malformed_profile_names_file_line_field(tmp_path: Path, body: str, line: int, field: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(body)
    with pytest.raises(ProfileError) as e:
        load_profile(p)
    assert e.value.line == line and e.value.field == field
    assert str(e.value).startswith(f"{p}:{line}: {field}:")
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(p)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and f"{p}:{line}: {field}" in r.stderr


def test_shipped_profiles_parse() -> None:
    for p in (ROOT / "profiles").glob("*.toml"):
        prof = load_profile(p)
        assert prof.processes, p


def test_wrong_fingerprint_is_counted_and_the_process_goes_on(lcm_url: str, procs) -> None:
    """A process with a typed ESTOP subscription counts garbage and keeps heartbeating."""
    watch = TableWatch(lcm_url)
    procs.start("tests/procs/dummy.py", "--name", "typed", "--subscribe-estop")
    assert watch.wait_for(lambda: "typed" in watch.heartbeats, 10)
    wrong = msgs.hand_command_t().encode()  # a valid message of the wrong type
    for _ in range(5):
        watch.bus.publish_raw(ESTOP, wrong)
        watch.bus.publish_raw(ESTOP, b"\x01\x02")  # truncated
    def counted() -> bool:
        hb = watch.heartbeats.get("typed")
        return hb is not None and heartbeat_counters(hb).get("undecodable") == 10
    assert watch.wait_for(counted, 5)
    first = watch.heartbeats["typed"].utime
    assert watch.wait_for(lambda: watch.heartbeats["typed"].utime > first, 2)


def test_parse_profile_defaults_apply() -> None:
    prof = parse_profile('[defaults]\nrestart = "always"\n[[process]]\nname = "a"\ncmd = ["a.py"]\n')
    assert prof.process("a").restart == "always"


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="this machine's kernel has no autogroups")
def test_nice_takes_effect_under_autogroup_scheduling(tmp_path: Path, lcm_url: str) -> None:
    # Each process starts its own session, hence (autogroup) its own scheduling group, where a plain
    # setpriority() only ranks it within the group. The supervisor must set the group's nice too.
    script = tmp_path / "show_nice.py"
    script.write_text("import os\nprint('NICE', os.getpriority(os.PRIO_PROCESS, 0), "
                      "open('/proc/self/autogroup').read())\n")
    prof = tmp_path / "p.toml"
    prof.write_text(f"""
[profile]
name = "nice"
release_wait_s = 0.0

[[process]]
name = "polite"
cmd = ["{script}"]
restart = "never"
heartbeat = false
nice = 7
""")
    r = subprocess.run([sys.executable, "launch.py", "--profile", str(prof), "--no-colour", "--duration", "2"],
                       cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True,
                       timeout=30)
    line = next((ln for ln in r.stdout.splitlines() if "NICE" in ln), "")
    assert line.split("NICE", 1)[1].split()[0] == "7", r.stdout
    assert line.rstrip().endswith("nice 7"), r.stdout  # the autogroup's own nice


def test_thread_fifo_is_for_the_calling_thread_only_and_not_inherited() -> None:
    # The executive's main thread answers ESTOP at real-time priority; ur_rtde's polling threads, started
    # before it (and again on a reconnect, after it), must stay on normal scheduling.
    code = """
import os, threading
from gentlegrasp.node.runtime import thread_fifo
start = os.sched_getscheduler(0)
before = threading.Thread(target=lambda: threading.Event().wait(2), daemon=True)
before.start()
note = thread_fifo(7)
seen = {}
def child():
    seen['child'] = os.sched_getscheduler(0)
after = threading.Thread(target=child)
after.start(); after.join()
print('NOTE', note)
print('POLICIES', os.sched_getscheduler(0) & 0xff, seen['child'], os.sched_getscheduler(before.native_id), start)
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    note = next(ln for ln in r.stdout.splitlines() if ln.startswith("NOTE"))
    if "no SCHED_FIFO" in note:
        pytest.skip(f"this machine does not allow SCHED_FIFO: {note}")
    main, child, before, start = (int(x) for x in r.stdout.split("POLICIES", 1)[1].split())
    assert main == os.SCHED_FIFO, r.stdout
    assert child == os.SCHED_OTHER, "a thread started after thread_fifo() inherited SCHED_FIFO"
    # the policy the process had (SCHED_OTHER, or SCHED_IDLE under chrt -i 0), never SCHED_FIFO
    assert before == start != os.SCHED_FIFO, "a thread started before thread_fifo() became real-time"


def test_supervisor_repeats_an_engaged_estop_until_released(tmp_path: Path, lcm_url: str) -> None:
    """An ESTOP is sent once; a process that starts during it must still learn it: launch.py repeats
    the engaged ESTOP unchanged (gentlegrasp.comms.estop), and stops repeating at the release."""
    prof = tmp_path / "p.toml"
    prof.write_text(PROFILE.split("[[process]]")[0] + '[[process]]\nname = "steady"\n'
                    'cmd = ["tests/procs/dummy.py", "--name", "steady"]\n')
    watch = TableWatch(lcm_url)
    heard: list[tuple[float, msgs.estop_t]] = []
    watch.bus.subscribe(ESTOP, msgs.estop_t, lambda m, c, t: heard.append((time.monotonic(), m)), queue=1000)
    launch = start_launch(prof, lcm_url)
    try:
        assert watch.wait_for(lambda: watch.table.get("steady") and watch.table["steady"].state == "running", 10)
        e = msgs.estop_t()
        e.utime, e.engaged, e.source, e.reason = 1_700_000_000_000_000, True, "test", "once"
        watch.bus.publish(ESTOP, e)
        t0 = time.monotonic()
        watch.wait_for(lambda: False, 1.5)
        repeats = [m for t, m in heard if t > t0 + 0.05]
        assert len(repeats) >= 4, f"{len(repeats)} repeats in 1.5 s"
        assert all(m.engaged and m.utime == e.utime and m.source == "test" for m in repeats)  # unchanged
        r = msgs.estop_t()
        r.utime, r.engaged, r.source, r.reason = e.utime + 1, False, "test", "release"
        watch.bus.publish(ESTOP, r)
        watch.wait_for(lambda: False, 0.3)  # a repeat may cross the release
        t1 = time.monotonic()
        watch.wait_for(lambda: False, 1.0)
        assert not [m for t, m in heard if t > t1 and m.engaged], "still repeating after the release"
    finally:
        os.killpg(launch.pid, signal.SIGINT)
        out, _ = launch.communicate(timeout=20)
    assert "ESTOP engaged by 'test'" in out.decode() and "ESTOP released by 'test'" in out.decode()


def test_every_script_imports_its_own_checkout(tmp_path: Path) -> None:
    """A process must import the gentlegrasp of the checkout it runs from, not an installed one (an
    editable install of another checkout mixed two versions' code in one run). The profiles run every
    process as a module (`-m procs.NAME`) from the repository root, which comes first on the import path:
    with a decoy gentlegrasp on PYTHONPATH each one still starts. No script edits sys.path to get there."""
    decoy = tmp_path / "gentlegrasp"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the decoy gentlegrasp was imported')\n")
    modules = set()
    for prof in sorted((ROOT / "profiles").glob("*.toml")):
        for p in load_profile(prof).processes:
            assert p.cmd[0] == "-m", f"{prof.name}: process {p.name} runs {p.cmd[0]}, not a module"
            modules.add(p.cmd[1])
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    for mod in sorted(modules):
        r = subprocess.run([sys.executable, "-m", mod, "--help"], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0 and "decoy" not in r.stderr, f"{mod}: {r.stderr[-500:]}"
    edits = [s.relative_to(ROOT).as_posix()
             for s in sorted([*(ROOT / "procs").glob("*.py"), *(ROOT / "tools").glob("*.py"), ROOT / "launch.py",
                              *(ROOT / "tests").rglob("*.py")])
             if "sys.path.insert(" in s.read_text() and s.name != "test_launch.py"]
    assert not edits, f"scripts that edit sys.path: {edits}"


def test_the_supervisor_runs_a_checkout_module_by_its_path_and_imports_the_checkout(tmp_path: Path) -> None:
    """`-m procs.NAME` runs ROOT/procs/NAME.py, so that ps and a /proc sampler show the file; the child's
    PYTHONPATH starts with the checkout, so a decoy gentlegrasp further along PYTHONPATH is not imported."""
    from gentlegrasp.system.supervisor import child_env, module_argv

    assert module_argv("procs.logger") == [str(ROOT / "procs" / "logger.py")]
    assert module_argv("tools.foxglove_bridge") == [str(ROOT / "tools" / "foxglove_bridge.py")]
    assert module_argv("gentlegrasp.sim.ur_emulator") == ["-m", "gentlegrasp.sim.ur_emulator"]
    assert module_argv("procs.no_such_process") == ["-m", "procs.no_such_process"]
    decoy = tmp_path / "gentlegrasp"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the decoy gentlegrasp was imported')\n")
    os.environ["PYTHONPATH"], before = str(tmp_path), os.environ.get("PYTHONPATH")
    try:
        env = child_env({}, "udpm://239.255.76.67:7667?ttl=0")
    finally:
        if before is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = before
    assert env["PYTHONPATH"].split(os.pathsep)[:2] == [str(ROOT), str(tmp_path)]
    for mod in ("procs.logger", "procs.grasp_controller"):
        r = subprocess.run([sys.executable, "-u", *module_argv(mod), "--help"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "decoy" not in r.stderr, f"{mod}: {r.stderr[-500:]}"


# -- launch.py --check: the device check before the first grasp -------------------------------------------

HW = ROOT / "profiles" / "hardware.toml"


def _check(lcm_url: str, *args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "launch.py", "--profile", str(HW), "--check", *args], cwd=ROOT,
                          env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True,
                          timeout=timeout)


def _lines(out: str, status: str, process: str) -> list[str]:
    return [ln for ln in out.splitlines() if ln.startswith(status) and ln[6:].split()[0] == process]


class PtyHand:
    """The firmware emulator on a pty in a thread of the test, so the test sees every command it got."""

    def __init__(self, link: Path, firmware=None, **kw) -> None:  # noqa: ANN001
        import threading

        from gentlegrasp.sim.plant import SoftHandPlant
        from gentlegrasp.sim.softhand_emulator import Firmware, PtyServer, run_realtime

        self.link = link
        self.plant = SoftHandPlant()
        self.fw = (firmware or Firmware)(self.plant, clock=time.monotonic, **kw)
        self.server = PtyServer(self.fw, link)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=run_realtime, args=(self.server, self.plant, 1000.0, self._stop.is_set),
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.server.close()


@pytest.fixture
def robot(procs, tmp_path: Path) -> str:
    """The UR emulator (an e-Series, which reports Remote Control) on a loopback address of its own."""
    import socket

    host = f"127.0.{20 + os.getpid() % 200}.{2 + int(time.monotonic() * 10) % 250}"
    log = open(tmp_path / "ur.log", "w")  # noqa: SIM115 (the child keeps it)
    p = procs.start("-m", "gentlegrasp.sim.ur_emulator", "--host", host, "--model", "UR5e", stdout=log,
                    stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        assert p.poll() is None, (tmp_path / "ur.log").read_text()
        try:
            socket.create_connection((host, 29999), timeout=0.2).close()
            return host
        except OSError:
            time.sleep(0.05)
    raise AssertionError("the UR emulator did not start")


def _dash(host: str, line: str) -> str:
    import socket

    with socket.create_connection((host, 29999), timeout=3) as s:
        f = s.makefile("rw", newline="\n")
        f.readline()
        f.write(line + "\n")
        f.flush()
        return f.readline().strip()


def test_check_passes_on_the_emulated_hand_and_robot_and_nothing_moves(tmp_path: Path, lcm_url: str, robot) -> None:
    import json

    from gentlegrasp.hand.qbproto import Cmd

    hand = PtyHand(tmp_path / "softhand", model="softhand-pro")
    q0 = json.loads(_dash(robot, "sim state"))["q"]
    try:
        only = ("--only", "hand_driver,grasp_controller,executive", "--set", f"hand_port={hand.link}",
                "--set", f"robot_host={robot}")
        r = _check(lcm_url, *only, "--set", "hand_max_ticks=16000")
        assert r.returncode == 0, r.stdout + r.stderr
        ok_hand = "\n".join(_lines(r.stdout, "OK", "hand_driver"))
        assert "PING answered by device id 1" in ok_hand
        assert "SoftHand PRO firmware v. 2.0.1, SOFTHAND PRO, position 0..16000, current limit 1500 mA" in ok_hand
        assert "motor off" in ok_hand
        ok_robot = "\n".join(_lines(r.stdout, "OK", "executive"))
        for text in ("dashboard", "protocol 2 accepted", "robot UR5", "e-Series", "RUNNING", "NORMAL",
                     "Remote Control on"):
            assert text in ok_robot, r.stdout
        assert _lines(r.stdout, "OK", "bus")
        # the controller's range beyond the hand's: a failure that names the profile key
        r = _check(lcm_url, *only)
        assert r.returncode == 1
        (fail,) = _lines(r.stdout, "FAIL", "grasp_controller")
        assert "19000" in fail and "16000" in fail and "[vars] hand_max_ticks" in fail
        # nothing moved: the hand was never switched on nor given a reference, the robot ran no program
        assert hand.fw.commands[Cmd.ACTIVATE] == 0 and hand.fw.commands[Cmd.SET_INPUTS] == 0
        assert not hand.plant.active and hand.fw.commands[Cmd.PING] >= 2
        state = json.loads(_dash(robot, "sim state"))
        assert state["program"] == "" and not state["moving"] and state["q"] == q0
    finally:
        hand.close()


def test_check_names_the_profile_key_for_bad_values(tmp_path: Path, lcm_url: str) -> None:
    r = _check(lcm_url, "--only", "hand_driver,tactile_thumb,executive", "--set", f"hand_port={tmp_path / 'nohand'}",
               "--set", "cam_thumb=/dev/video99", "--set", "robot_host=robot.invalid", "--set", "hand_prot=x")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    (hand,) = _lines(r.stdout, "FAIL", "hand_driver")
    assert "no such device" in hand and "[vars] hand_port" in hand
    (cam,) = _lines(r.stdout, "FAIL", "tactile_thumb")
    assert "/dev/video99: no such device" in cam and "[vars] cam_thumb" in cam
    (arm,) = _lines(r.stdout, "FAIL", "executive")
    assert "robot.invalid" in arm and "[vars] robot_host" in arm
    (typo,) = _lines(r.stdout, "WARN", "profile")
    assert "hand_prot" in typo
    # an address where nothing answers
    r = _check(lcm_url, "--only", "executive", "--set", "robot_host=127.0.0.254")
    assert r.returncode == 1
    (arm,) = _lines(r.stdout, "FAIL", "executive")
    assert "no dashboard server on port 29999" in arm and "[vars] robot_host" in arm


def test_check_refuses_a_hand_with_unknown_limits_and_names_hand_model(tmp_path: Path, lcm_url: str) -> None:
    from gentlegrasp.sim.softhand_emulator import Firmware

    class Silent(Firmware):
        def info_text(self) -> str:
            return "qbrobotics device\r\n"

    hand = PtyHand(tmp_path / "softhand", firmware=Silent)
    try:
        r = _check(lcm_url, "--only", "hand_driver", "--set", f"hand_port={hand.link}")
        assert r.returncode == 1
        (fail,) = _lines(r.stdout, "FAIL", "hand_driver")
        assert "[vars] hand_model" in fail
        r = _check(lcm_url, "--only", "hand_driver", "--set", f"hand_port={hand.link}", "--set", "hand_model=generic")
        assert r.returncode == 0, r.stdout
    finally:
        hand.close()


def test_check_cameras_size_rate_and_locked_exposure(monkeypatch: pytest.MonkeyPatch, lcm_url: str) -> None:
    """In-process with a fake V4L2 camera (no camera on this machine)."""
    import cv2
    from fakes import FakeV4L2Capture

    from gentlegrasp.system.devicecheck import run_check

    monkeypatch.setattr(cv2, "VideoCapture", FakeV4L2Capture)
    real_exists = os.path.exists
    monkeypatch.setattr(os.path, "exists", lambda p: str(p).startswith("/dev/video") or real_exists(p))
    monkeypatch.setattr(Path, "exists", lambda p: str(p).startswith("/dev/video") or real_exists(p))

    def run(**fake) -> tuple[int, str]:
        for k, v in {"ignores_auto_exposure": False, "delivers_fps": 0.0, **fake}.items():
            monkeypatch.setattr(FakeV4L2Capture, k, v)
        prof = load_profile(HW)
        prof.processes = [p for p in prof.processes if p.name == "tactile_ring"]
        lines: list[str] = []
        rc = run_check(prof, ["cam_ring=/dev/video6"], lcm_url, out=lines.append)
        return rc, "\n".join(lines)

    rc, out = run()
    assert rc == 0, out
    assert "camera /dev/video6: 640x480 at" in out and "exposure manual 78 x 100 us" in out
    rc, out = run(ignores_auto_exposure=True)
    assert rc == 1 and "exposure is still automatic" in out and "[vars] cam_exposure" in out
    rc, out = run(delivers_fps=10.0)
    assert rc == 1 and "asked default size at 30 fps" in out


def test_grasp_tool_sends_the_request_and_shows_the_grasp(procs, lcm_url: str) -> None:
    """tools/grasp.py, the first grasp with the arm still (docs/hardware.md), against a real controller."""
    procs.start("-m", "procs.grasp_controller", "--rate", "200")
    r = subprocess.run([sys.executable, "tools/grasp.py", "grasp", "--setpoint", "0.4", "--watch", "3"], cwd=ROOT,
                       env=dict(os.environ, LCM_DEFAULT_URL=lcm_url), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "GRASP_REQUEST grasp setpoint 0.4" in r.stdout
    assert any(ln.startswith("grasp ") and "/0.40" in ln for ln in r.stdout.splitlines()), r.stdout
    r = subprocess.run([sys.executable, "tools/grasp.py", "grasp", "--setpoint", "1.5"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--setpoint" in r.stderr
