"""The process supervisor's mechanism: start, watch, restart and stop the processes of a profile.

Mirrors procman/ROS 2 launch habits: own process group per child, output lines prefixed with the
process name, restart policies with a doubling backoff and a crash-loop limit, heartbeat health,
required processes, and an ordered stop (SIGINT, then SIGTERM, then SIGKILL). No process is left.
A process the profile places on another host (its `host`) is not started here: it is waited for, and
watched, by its heartbeats alone (docs/multihost.md).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import clock
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import ESTOP, GRASP_REQUEST, HEARTBEAT, PROCESS_TABLE
from gentlegrasp.comms.estop import REPEAT_S, EstopRepeater
from gentlegrasp.node.runtime import STATE_NAMES, heartbeat_counters
from gentlegrasp.system.hostinfo import proc_usage
from gentlegrasp.system.profile import ProcessSpec, Profile, expand

ROOT = Path(__file__).resolve().parents[2]
READY_STATES = (msgs.heartbeat_t.OK, msgs.heartbeat_t.DEGRADED)  # a first one of these: the process is ready
DEGRADED_FRACTION = 0.9  # below this share of its target rate a process is reported slow

COLOURS = [31, 32, 33, 34, 35, 36, 91, 92, 93, 94, 95, 96]


@dataclass
class ManagedProcess:
    spec: ProcessSpec
    argv: list[str]
    state: str = "stopped"  # starting, running, unhealthy, backoff, exited, failed, stopped
    popen: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    exit_code: int = 0
    backoff_s: float = 0.0
    next_start: float = 0.0
    deaths: deque = field(default_factory=deque)  # monotonic times of recent deaths
    last_heartbeat: float = 0.0  # monotonic, 0 = none yet
    cpu_percent: float = 0.0
    rss_bytes: int = 0
    _cpu_prev: tuple[float, float] = (0.0, 0.0)
    stopping: bool = False
    first_started_at: float = 0.0  # monotonic; 0 = never started
    ready: bool = False  # has reported ready (a first OK or DEGRADED heartbeat) since the run began
    ready_s: float = 0.0  # how long after its first start it became ready
    deps_ready_at: float = 0.0  # monotonic time its `after` processes were all ready (0 = not yet)
    hb_state: int = -1  # the last heartbeat's state and detail (-1: none yet)
    hb_detail: str = ""
    counters: dict = field(default_factory=dict)  # the last heartbeat's counters
    worst_rate: float = -1.0  # the lowest rate_mhz / 1000 a ready process reported (-1: none)
    realtime: bool = False  # rt_priority applied to this start of the process
    remote: bool = False  # runs on another host (spec.host): known by its heartbeats only
    hb_host: str = ""  # the host its last heartbeat came from
    hb_pid: int = 0

    @property
    def pid(self) -> int:
        return self.popen.pid if self.popen and self.popen.poll() is None else 0

    @property
    def live(self) -> bool:
        """Running here, or (remote) expected to run on its own host."""
        return self.popen is not None or (self.remote and not self.stopping)

    def heartbeat_age(self, now: float) -> float:
        return now - self.last_heartbeat if self.last_heartbeat else -1.0


def set_autogroup_nice(nice: int) -> bool:
    """Give the calling process's autogroup this niceness; True if it took.

    Each process starts its own session (so that a stop reaches its whole group), and on Linux with
    autogroup scheduling (kernel.sched_autogroup_enabled = 1, the default on desktop and many server
    kernels) each session is a scheduling group of its own: CPU is then shared fairly between the groups
    and a process's own nice value only ranks it within its group, i.e. has no effect. Setting the
    group's nice (proc(5), /proc/<pid>/autogroup) restores the meaning of `nice` in a profile."""
    try:
        with open("/proc/self/autogroup", "w") as fh:
            fh.write(str(nice))
        return True
    except OSError:  # no autogroup support, or no privilege for a negative value
        return False


def _proc_usage(pid: int) -> tuple[float, int]:
    """(cpu seconds, rss bytes) of a pid from /proc; zeros when it is gone."""
    try:
        return proc_usage(pid)
    except OSError:
        return 0.0, 0


class Supervisor:
    def __init__(
        self,
        profile: Profile,
        variables: dict[str, str],
        bus: Bus | None,
        out: Callable[[str], None] | None = None,
        colour: bool | None = None,
        host: str = "",
    ) -> None:
        self.profile = profile
        self.here = host  # the profile's name of this host ("": the main host)
        self.bus = bus
        self.out = out or (lambda s: print(s, flush=True))
        self.colour = sys.stdout.isatty() if colour is None else colour
        self.procs: dict[str, ManagedProcess] = {}
        self.failed_required: str | None = None
        self.shutting_down = False
        self._lock = threading.Lock()
        self._table_next = 0.0
        self._table_dirty = True
        self.host = socket.gethostname()
        width = max((len(p.name) for p in profile.processes), default=8)
        self._width = width
        for spec in profile.processes:
            argv = [expand(a, variables) for a in spec.cmd]
            if argv[0] == "-m":
                argv = [sys.executable, "-u", *module_argv(argv[1]), *argv[2:]]
            elif argv[0].endswith(".py"):
                script = Path(argv[0])
                argv = [sys.executable, "-u", str(script if script.is_absolute() else ROOT / script), *argv[1:]]
            self.procs[spec.name] = ManagedProcess(spec=spec, argv=argv, remote=spec.host != host)
        self.estop = EstopRepeater()  # repeats an engaged ESTOP for processes that (re)start during it
        if bus:
            bus.subscribe(HEARTBEAT, msgs.heartbeat_t, self._on_heartbeat)
            bus.subscribe(ESTOP, msgs.estop_t, self._on_estop, queue=100)

    # -- output ------------------------------------------------------------------------------
    def _prefix(self, name: str) -> str:
        tag = f"[{name}]".ljust(self._width + 2)
        if not self.colour:
            return tag
        c = COLOURS[hash(name) % len(COLOURS)]
        return f"\x1b[{c}m{tag}\x1b[0m"

    def say(self, text: str) -> None:
        self.out(f"{self._prefix('launch')} {text}")

    def _pump(self, name: str, stream) -> None:
        prefix = self._prefix(name)
        for raw in iter(stream.readline, b""):
            self.out(f"{prefix} {raw.decode(errors='replace').rstrip()}")
        stream.close()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self, mp: ManagedProcess) -> None:
        env = child_env(mp.spec.env, self.bus.url if self.bus else None)
        nice, rt = mp.spec.nice, mp.spec.rt_priority

        def preexec() -> None:
            """Scheduling for the child, before exec; refused (no privilege) means normal scheduling."""
            if nice:
                try:
                    os.setpriority(os.PRIO_PROCESS, 0, nice)
                except OSError:
                    pass
                set_autogroup_nice(nice)
            if rt and not mp.spec.heartbeat:  # with a heartbeat: from its first ready one (_make_realtime)
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt))
                except OSError:
                    pass

        try:
            mp.popen = subprocess.Popen(
                mp.argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=preexec if (nice or rt) else None,
            )
        except OSError as exc:
            self.say(f"{mp.spec.name}: cannot start {mp.argv[0]}: {exc.strerror}")
            mp.started_at = time.monotonic()  # it ran for 0 s (not since the clock's epoch)
            self._died(mp, 127, mp.started_at)
            return
        mp.state = "starting" if mp.spec.heartbeat else "running"
        mp.realtime = False
        mp.started_at = time.monotonic()
        mp.last_heartbeat = 0.0
        mp._cpu_prev = (0.0, mp.started_at)
        self._table_dirty = True
        threading.Thread(target=self._pump, args=(mp.spec.name, mp.popen.stdout), daemon=True).start()

    def _first_start(self, mp: ManagedProcess) -> None:
        self.start(mp)
        mp.first_started_at = mp.started_at

    def _is_ready(self, name: str) -> bool:
        mp = self.procs.get(name)
        return mp is not None and mp.ready

    def _start_due(self, now: float) -> None:
        """Start each process whose `after` processes are all ready (plus its start_delay_s)."""
        for mp in self.procs.values():
            if mp.first_started_at or mp.stopping or self.shutting_down:
                continue
            if not all(self._is_ready(d) for d in mp.spec.after):
                continue
            if not mp.deps_ready_at:
                mp.deps_ready_at = now
            if mp.remote:  # its own host starts it now; its ready_timeout_s counts from here
                mp.first_started_at = mp.started_at = now
                mp.state = "remote"
                self._table_dirty = True
                continue
            if now - mp.deps_ready_at >= mp.spec.start_delay_s:
                self._first_start(mp)
                if not mp.spec.heartbeat and mp.popen is not None:
                    self._mark_ready(mp, now, "started (no heartbeat expected)")

    def _make_realtime(self, mp: ManagedProcess) -> None:
        """SCHED_FIFO rt_priority for every thread of a process that has just reported ready. Not from its
        start: a Python process's imports and set-up take a second of CPU or more, and at real-time
        priority they would keep every normal process off that core meanwhile."""
        mp.realtime = True
        rt = mp.spec.rt_priority
        if not rt or mp.popen is None:
            return
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{mp.popen.pid}/task")]
        except OSError:
            tids = [mp.popen.pid]
        for tid in tids:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(rt))
            except OSError:  # no privilege (normal scheduling, as the profile format says), or it just ended
                pass

    def _mark_ready(self, mp: ManagedProcess, now: float, detail: str) -> None:
        mp.ready = True
        mp.ready_s = now - mp.first_started_at
        self._table_dirty = True
        self.say(f"{mp.spec.name} ready after {mp.ready_s:.1f} s" + (f" ({detail})" if detail else ""))

    def waiting_for(self) -> list[str]:
        """What the run still waits for: one entry per process not ready yet, with what it last said."""
        out = []
        for mp in self.procs.values():
            if mp.ready:
                continue
            if not mp.first_started_at:
                missing = [d for d in mp.spec.after if not self._is_ready(d)]
                out.append(f"{mp.spec.name} (not started: after {', '.join(missing)})" if missing
                           else f"{mp.spec.name} (starting in {mp.spec.start_delay_s:g} s)")
            elif mp.hb_state < 0:
                out.append(f"{mp.spec.name} (on {mp.spec.host or 'the main host'}: no heartbeat yet)" if mp.remote
                           else f"{mp.spec.name} (no heartbeat yet)")
            else:
                out.append(f"{mp.spec.name} ({STATE_NAMES.get(mp.hb_state, mp.hb_state)}: {mp.hb_detail or '-'})")
        return out

    @property
    def all_ready(self) -> bool:
        return all(mp.ready for mp in self.procs.values())

    def degraded(self, grace_s: float = 3.0) -> list[tuple[str, float, float]]:
        """(name, rate Hz, target Hz) of every ready process whose heartbeat says it runs below 90 % of the
        rate it is for (after grace_s of being ready: a rate needs a window of samples)."""
        now = time.monotonic()
        out = []
        for mp in self.procs.values():
            c = mp.counters
            if not mp.ready or not mp.live or "target_mhz" not in c or c["target_mhz"] <= 0:
                continue
            if now - (mp.first_started_at + mp.ready_s) < grace_s:
                continue
            rate, target = c.get("rate_mhz", 0) / 1000.0, c["target_mhz"] / 1000.0
            if rate < DEGRADED_FRACTION * target:
                out.append((mp.spec.name, rate, target))
        return out

    def rates(self) -> dict[str, tuple[float, float, float]]:
        """name -> (rate Hz now, lowest rate Hz seen once ready, target Hz) for processes with a target."""
        out = {}
        for mp in self.procs.values():
            c = mp.counters
            if "target_mhz" in c and c["target_mhz"] > 0:
                out[mp.spec.name] = (c.get("rate_mhz", 0) / 1000.0, mp.worst_rate, c["target_mhz"] / 1000.0)
        return out

    def _died(self, mp: ManagedProcess, code: int, now: float) -> None:
        if mp.popen is not None:
            _kill_group(mp.popen, signal.SIGKILL)  # its own children die with it, never orphaned
        mp.exit_code = code
        mp.popen = None
        self._table_dirty = True
        if mp.stopping:
            mp.state = "stopped"
            return
        spec = mp.spec
        ran = now - mp.started_at
        failure = code != 0
        self.say(f"{spec.name} exited with {_describe(code)} after {ran:.2f} s")
        if spec.restart == "never" or (spec.restart == "on-failure" and not failure):
            mp.state = "exited"
            if spec.required:
                self.failed_required = f"required process {spec.name} exited ({_describe(code)})"
            return
        mp.deaths.append(now)
        while mp.deaths and now - mp.deaths[0] > spec.restart_window_s:
            mp.deaths.popleft()
        if len(mp.deaths) > spec.max_restarts:
            mp.state = "failed"
            self.say(f"{spec.name} FAILED: {len(mp.deaths)} deaths within {spec.restart_window_s:g} s")
            if spec.required:
                self.failed_required = f"required process {spec.name} failed"
            return
        # Backoff doubles while the process dies quickly, and resets once it has run a while.
        mp.backoff_s = spec.backoff_initial_s if ran > 1.0 or mp.backoff_s == 0 else min(
            spec.backoff_max_s, mp.backoff_s * 2)
        mp.next_start = now + mp.backoff_s
        mp.state = "backoff"

    def poll(self) -> None:
        """One supervision step: start what is due, reap, restart, check health, publish the process table."""
        now = time.monotonic()
        with self._lock:
            self._start_due(now)
            for mp in self.procs.values():
                if mp.popen is not None:
                    code = mp.popen.poll()
                    if code is not None:
                        self._died(mp, code, now)
                        continue
                    self._health(mp, now)
                elif mp.state == "backoff" and now >= mp.next_start:
                    mp.restarts += 1
                    self.start(mp)
                elif mp.remote and mp.first_started_at and not mp.stopping:
                    self._health(mp, now)
        if self.bus:
            self.bus.drain()
            repeat = self.estop.due(now)
            if repeat is not None:
                self.bus.publish(ESTOP, repeat)
            if now >= self._table_next or self._table_dirty:
                self.publish_table(now)

    def _health(self, mp: ManagedProcess, now: float) -> None:
        spec = mp.spec
        if not spec.heartbeat or self.shutting_down:
            return
        if not mp.ready and now - mp.first_started_at > spec.ready_timeout_s and not self.failed_required:
            said = (f"{STATE_NAMES.get(mp.hb_state, mp.hb_state)}: {mp.hb_detail or '-'}" if mp.hb_state >= 0
                    else "no heartbeat at all")
            since = "it was started" if not mp.remote else (
                f"it was due on host {spec.host or '(main)'}; is `launch.py --host {spec.host}` running there, "
                "on the same LCM URL with ttl=1?")
            self.failed_required = (f"{spec.name} not ready {now - mp.first_started_at:.0f} s after {since} "
                                    f"(ready_timeout_s {spec.ready_timeout_s:g}); it last reported: {said}")
            self.say(self.failed_required)
        age = mp.heartbeat_age(now)
        if age < 0:
            if now - mp.started_at > max(10.0, spec.heartbeat_timeout_s) and mp.state in ("starting", "remote"):
                mp.state = "unhealthy"
                self._table_dirty = True
                self.say(f"{spec.name} unhealthy: no heartbeat since "
                         + (f"it was due on host {spec.host or '(main)'}" if mp.remote else "start"))
            return
        if age > spec.heartbeat_timeout_s and mp.state != "unhealthy":
            mp.state = "unhealthy"
            self._table_dirty = True
            self.say(f"{spec.name} unhealthy: heartbeat silent for {age:.1f} s")
            if spec.restart_on_unhealthy and mp.popen:  # a remote one is its own host's to restart
                self.say(f"{spec.name}: restarting (restart_on_unhealthy)")
                _kill_group(mp.popen, signal.SIGKILL)

    def _on_estop(self, msg: msgs.estop_t, _ch: str, _recv: int) -> None:
        if self.estop.on_message(msg, time.monotonic()):
            self.say(f"ESTOP {'engaged' if msg.engaged else 'released'} by {msg.source!r}: {msg.reason}"
                     + (f" (repeated every {REPEAT_S:g} s while engaged)" if msg.engaged else ""))

    def _on_heartbeat(self, msg: msgs.heartbeat_t, _ch: str, _recv: int) -> None:
        mp = self.procs.get(msg.name)
        if mp is None or not mp.live:
            return
        now = time.monotonic()
        if mp.remote:
            mp.hb_host, mp.hb_pid = msg.host, msg.pid
            if not mp.first_started_at:  # its host started it before we expected it
                mp.first_started_at = mp.started_at = now
        mp.last_heartbeat = now
        mp.hb_state, mp.hb_detail = msg.state, msg.detail
        mp.counters = heartbeat_counters(msg)
        if mp.state in ("starting", "unhealthy", "remote"):
            mp.state = "running"
            self._table_dirty = True
        if msg.state in READY_STATES and not mp.realtime:
            self._make_realtime(mp)
        if not mp.ready and msg.state in READY_STATES:
            self._mark_ready(mp, now, msg.detail)
        elif mp.ready and "target_mhz" in mp.counters and now - (mp.first_started_at + mp.ready_s) >= 3.0:
            rate = mp.counters.get("rate_mhz", 0) / 1000.0
            if mp.worst_rate < 0 or rate < mp.worst_rate:
                mp.worst_rate = rate

    # -- process table -----------------------------------------------------------------------
    def table(self, now: float | None = None) -> msgs.process_table_t:
        now = time.monotonic() if now is None else now
        t = msgs.process_table_t()
        t.utime = now_utime()
        t.host = self.host
        t.profile = self.profile.name
        for mp in self.procs.values():
            info = msgs.process_info_t()
            info.name = mp.spec.name
            info.state = self._state_text(mp)
            info.pid = mp.hb_pid if mp.remote else mp.pid
            info.restarts = mp.restarts
            info.exit_code = mp.exit_code
            info.required = mp.spec.required
            info.heartbeat_age_s = mp.heartbeat_age(now) if mp.live else -1.0
            if mp.pid:
                cpu, rss = _proc_usage(mp.pid)
                prev_cpu, prev_t = mp._cpu_prev
                if now > prev_t:
                    mp.cpu_percent = 100.0 * (cpu - prev_cpu) / clock.wall_s(now - prev_t) if prev_cpu else 0.0
                mp._cpu_prev = (cpu, now)
                mp.rss_bytes = rss
            info.cpu_percent = mp.cpu_percent if mp.pid else 0.0
            info.rss_bytes = mp.rss_bytes if mp.pid else 0
            info.uptime_s = now - mp.started_at if mp.pid or (mp.remote and mp.first_started_at) else 0.0
            t.processes.append(info)
        t.num_processes = len(t.processes)
        return t

    def _state_text(self, mp: ManagedProcess) -> str:
        """The process table's state: the supervisor's view, 'waiting' before its start, and the rate
        when a running process is below the one it is for."""
        if not mp.first_started_at and mp.state == "stopped" and not self.shutting_down:
            return "waiting"
        c = mp.counters
        where = f" on {mp.spec.host or 'main'}" if mp.remote else ""
        if mp.state == "running" and mp.ready and c.get("target_mhz", 0) > 0:
            rate, target = c.get("rate_mhz", 0) / 1000.0, c["target_mhz"] / 1000.0
            if rate < DEGRADED_FRACTION * target:
                return f"slow {rate:.0f}/{target:.0f} Hz{where}"
        if mp.remote:
            return ("ready" if mp.ready and mp.state == "running" else mp.state) + where
        if mp.state == "running" and not mp.ready and mp.spec.heartbeat:
            return "starting"
        return mp.state

    def publish_table(self, now: float) -> None:
        self._table_next = now + 1.0
        self._table_dirty = False
        if self.bus:
            self.bus.publish(PROCESS_TABLE, self.table(now))

    # -- stopping ----------------------------------------------------------------------------
    def release_hand(self) -> None:
        """Ask the controller to open the hand before the driver goes, and give it time to."""
        driver = [mp for mp in self.procs.values() if mp.spec.hand_driver and mp.pid]
        if not driver or not self.bus:
            return
        req = msgs.grasp_request_t()
        req.utime = now_utime()
        req.mode = msgs.grasp_request_t.OPEN
        req.source = "launch (shutdown)"
        self.say(f"releasing the hand before stopping ({self.profile.release_wait_s:g} s)")
        end = time.monotonic() + self.profile.release_wait_s
        while time.monotonic() < end:
            self.bus.publish(GRASP_REQUEST, req)
            time.sleep(0.1)
            self.poll()

    def stop_all(self) -> None:
        """Ordered stop: by stop_priority (then reverse start order); SIGINT, SIGTERM, SIGKILL.

        The hand is released just before the first group at or above release_before_priority, so
        that whatever commands the grasp (the executive) has stopped and the controller still runs."""
        self.shutting_down = True
        for mp in self.procs.values():
            if mp.remote:
                mp.stopping = True  # its own host stops it
        order = sorted(
            ((i, mp) for i, mp in enumerate(self.procs.values()) if not mp.remote),
            key=lambda im: (im[1].spec.stop_priority, -im[0]),
        )
        groups: dict[int, list[ManagedProcess]] = {}
        for _, mp in order:
            groups.setdefault(mp.spec.stop_priority, []).append(mp)
        released = False
        for prio, group in sorted(groups.items()):
            if not released and prio >= self.profile.release_before_priority:
                self.release_hand()
                released = True
            self._stop_group(group)

    def _stop_group(self, group: list[ManagedProcess]) -> None:
        live = [mp for mp in group if mp.popen and mp.popen.poll() is None]
        for mp in group:
            mp.stopping = True
            if mp.state == "backoff":
                mp.state = "stopped"
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if not live:
                break
            for mp in live:
                _kill_group(mp.popen, sig)
            deadline = time.monotonic() + (max(mp.spec.stop_timeout_s for mp in live) if sig != signal.SIGKILL else 5)
            while live and time.monotonic() < deadline:
                time.sleep(0.01)
                if self.bus:
                    self.bus.drain()
                live = [mp for mp in live if mp.popen.poll() is None]
            if live and sig != signal.SIGKILL:
                self.say(f"{', '.join(m.spec.name for m in live)} still running after {sig.name}")
        for mp in group:
            if mp.popen:
                code = mp.popen.poll()
                # Reap the rest of the group too: a child's own children must not outlive it.
                _kill_group(mp.popen, signal.SIGKILL)
                self._died(mp, code if code is not None else -9, time.monotonic())
            mp.state = "stopped"


def child_env(extra: dict[str, str], lcm_url: str | None) -> dict[str, str]:
    """A child's environment: this one, unbuffered output, the process's own variables, the run's LCM URL,
    and this checkout first on PYTHONPATH (a process run by its file's path imports this checkout's
    packages, as `-m` from the checkout would, whatever else PYTHONPATH holds)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **extra)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH", "")])])
    if lcm_url:
        env["LCM_DEFAULT_URL"] = lcm_url
    return env


def module_argv(module: str) -> list[str]:
    """How to run `-m MODULE`: a module of this checkout with a file of its own (procs.NAME, tools.NAME) by
    that file's path, so that `ps`, `top` and a /proc sampler show which file runs (the child's PYTHONPATH
    starts with the checkout, which keeps the imports those of `-m`); any other module as `-m MODULE`."""
    path = ROOT.joinpath(*module.split(".")).with_suffix(".py")
    if module.split(".")[0] in ("procs", "tools") and path.is_file():
        return [str(path)]
    return ["-m", module]


def _kill_group(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _describe(code: int) -> str:
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"code {code}"
