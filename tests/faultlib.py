"""Helpers for the fault-injection tests: run the whole simulated system through launch.py, inject
faults while it runs (tools/faults.py), and read back what happened from its MCAP log.

A SystemRun watches the bus from the test (HANDOVER_STATUS, HEARTBEAT, PROCESS_TABLE) so that a fault
can be injected at a chosen phase; a LogView turns the recorded channels into arrays for the checks
(the log is the evidence: every check names the channel it reads).
"""

from __future__ import annotations

import collections
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.logs import iter_messages, log_gaps, series_paths
from gentlegrasp.node.runtime import die_with_parent, heartbeat_counters, thread_fifo
from tools import faults

ROOT = Path(__file__).resolve().parent.parent
S = msgs.handover_status_t


HARD_CURRENT_MA = 500  # hand driver --hard-current-ma (profiles/sim.toml leaves the default)
# The fault runs record raw LCM only (no JSON copies, no Foxglove views): on a loaded 2-core machine the
# logger with JSON copies falls minutes behind, and a kill or a stop then loses its backlog
# (docs/reliability.md).
LOGGER_RAW = {"--json": None, "--json-exclude": None, "--foxglove": None}
END_PHASES = (S.DONE, S.ABORTED)


@dataclass
class Kill:
    name: str
    pid: int
    utime: int  # when SIGKILL was sent
    phase: int  # executive phase at that moment
    back_utime: int = 0  # first heartbeat of the restarted process (0 = not seen)
    new_pid: int = 0

    @property
    def down_s(self) -> float:
        return (self.back_utime - self.utime) * 1e-6 if self.back_utime else float("nan")


@dataclass
class Status:
    recv: int
    msg: msgs.handover_status_t


class SystemRun:
    """launch.py with a profile, its output in a file, and a bus listener in this process."""

    def __init__(self, tmp: Path, url: str, profile: Path, sets: dict[str, str] | None = None,
                 args: list[str] | None = None, log_name: str = "run.mcap") -> None:
        self.tmp, self.url, self.profile = tmp, url, profile
        self.log = tmp / log_name
        self.out_path = tmp / (Path(log_name).stem + ".out")
        self.sets = sets or {}
        self.args = args or []
        self.proc: subprocess.Popen | None = None
        self.bus: Bus | None = None
        self.statuses: list[Status] = []
        self.heartbeats: dict[str, msgs.heartbeat_t] = {}
        self.hb_recv: collections.deque[int] = collections.deque(maxlen=50_000)  # when each heartbeat came
        self.hb_events: list[tuple[int, str, int, int]] = []  # (recv, name, pid, state)
        self.kills: list[Kill] = []
        self.started_utime = 0
        self.arm_speed = 0.0  # newest SIM_ARM linear TCP speed, m/s
        self.logger_backlog: int | None = None  # logger queue when stop() was called
        self.grasp: msgs.grasp_state_t | None = None  # newest GRASP_STATE
        self.markers: msgs.sim_markers_t | None = None  # newest SIM_MARKERS with both markers visible
        self._own_markers: set[int] = set()  # utimes of the SIM_MARKERS a test published itself
        self.target_utimes: collections.deque[int] = collections.deque(maxlen=5000)  # HANDOVER_TARGET
        self.events: list[tuple[int, str, str]] = []  # SIM_EVENT (recv, kind, detail)
        self._repeat: threading.Thread | None = None
        self._repeat_mode: int | None = None
        self._lock = threading.Lock()

    # -- lifecycle ------------------------------------------------------------------------------
    def __enter__(self) -> SystemRun:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self.bus = Bus(self.url, name="faulttest")
        self.table = faults.TableWatch(self.bus)
        self.bus.subscribe(C.HANDOVER_STATUS, msgs.handover_status_t, self._on_status)
        self.bus.subscribe(C.HEARTBEAT, msgs.heartbeat_t, self._on_hb, queue=200)
        self.bus.subscribe(C.SIM_ARM, msgs.sim_arm_t, self._on_arm)
        self.bus.subscribe(C.SIM_EVENT, msgs.sim_event_t, self._on_event)
        self.bus.subscribe(C.GRASP_STATE, msgs.grasp_state_t, self._on_grasp)
        self.bus.subscribe(C.SIM_MARKERS, msgs.sim_markers_t, self._on_markers)
        self.bus.subscribe(C.HANDOVER_TARGET, msgs.handover_target_t, self._on_target)
        self.bus.start_thread()
        cmd = [sys.executable, "launch.py", "--no-colour", "--profile", str(self.profile), "--log", str(self.log)]
        for k, v in self.sets.items():
            cmd += ["--set", f"{k}={v}"]
        cmd += self.args
        self._out = open(self.out_path, "w")  # noqa: SIM115 (closed in stop)
        self.started_utime = now_utime()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=self.url),
                                     stdout=self._out, stderr=subprocess.STDOUT, start_new_session=True,
                                     preexec_fn=die_with_parent)

    def logger_queue(self) -> int | None:
        """Messages the logger has received but not yet written (its heartbeat counter), None if unknown."""
        hb = self.heartbeats.get("logger")
        if hb is None:
            return None
        return heartbeat_counters(hb).get("queue")

    def stop(self, timeout_s: float = 40.0, drain_s: float = 90.0) -> int:
        """SIGINT launch.py (an ordered stop, the hand released) and wait; SIGKILL its group if stuck.

        First wait (up to drain_s) for the logger to write out its backlog: on a starved machine it falls
        tens of seconds behind, and the supervisor's stop (SIGINT, then SIGTERM after stop_timeout_s)
        would end it with the end of the run still in its queue (recorded in self.logger_backlog)."""
        if self.proc is None:
            return 0
        self._repeat_mode = None
        try:
            end = time.monotonic() + drain_s
            self.logger_backlog = self.logger_queue()
            while self.proc.poll() is None and time.monotonic() < end:
                q = self.logger_queue()
                if q is None or q < 200:
                    break
                time.sleep(0.2)
            if self.proc.poll() is None:
                try:
                    self.proc.send_signal(signal.SIGINT)
                except ProcessLookupError:
                    pass
                try:
                    self.proc.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    pass
        finally:  # even when interrupted (a test timeout): no process of this run may outlive it
            if self.proc.poll() is None:
                _killpg(self.proc.pid)
                self.proc.wait()
            _reap_children_groups(self)
            if self.bus is not None:
                self.bus.close()
            self._out.close()
        return self.proc.returncode

    def wait_exit(self, timeout_s: float) -> int | None:
        assert self.proc is not None
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    @property
    def output(self) -> str:
        if not self._out.closed:  # after stop() the file is complete
            self._out.flush()
        return self.out_path.read_text(errors="replace")

    def tail(self, n: int = 80) -> str:
        return "\n".join(self.output.splitlines()[-n:])

    # -- bus callbacks (bus thread) ----------------------------------------------------------------
    def _on_status(self, m: msgs.handover_status_t, _c: str, recv: int) -> None:
        with self._lock:
            if not self.statuses or (self.statuses[-1].msg.phase, self.statuses[-1].msg.trial) != (m.phase, m.trial):
                self.statuses.append(Status(recv, m))
            else:
                self.statuses[-1] = Status(self.statuses[-1].recv, m)  # keep first arrival, newest content

    def _on_event(self, m: msgs.sim_event_t, _c: str, recv: int) -> None:
        with self._lock:
            self.events.append((recv, m.kind, m.detail))

    def _on_grasp(self, m: msgs.grasp_state_t, _c: str, _recv: int) -> None:
        self.grasp = m

    def _on_markers(self, m: msgs.sim_markers_t, _c: str, _recv: int) -> None:
        if m.a_visible and m.c_visible and m.utime not in self._own_markers:  # the world's, not a test's
            self.markers = m

    def _on_target(self, m: msgs.handover_target_t, _c: str, _recv: int) -> None:
        self.target_utimes.append(m.utime)  # a frame's capture utime: that of the SIM_MARKERS it rendered

    def publish_markers(self, m: msgs.sim_markers_t) -> None:
        """Publish a SIM_MARKERS of the test's own (a fault), never taken for the world's truth."""
        self._own_markers.add(m.utime)
        self.publish(C.SIM_MARKERS, m)

    def _on_arm(self, m: msgs.sim_arm_t, _c: str, _recv: int) -> None:
        self.arm_speed = float(np.linalg.norm(m.tcp_speed[:3]))

    def _on_hb(self, m: msgs.heartbeat_t, _c: str, recv: int) -> None:
        with self._lock:
            self.hb_recv.append(recv)
            prev = self.heartbeats.get(m.name)
            self.heartbeats[m.name] = m
            if prev is None or prev.pid != m.pid or prev.state != m.state:
                self.hb_events.append((recv, m.name, m.pid, m.state))
            for k in self.kills:
                if k.name == m.name and not k.back_utime and m.pid != k.pid:
                    k.back_utime, k.new_pid = recv, m.pid

    def longest_silence(self, t0_utime: int, t1_utime: int) -> tuple[float, float]:
        """(seconds, start utime s) of the longest span in [t0, t1] in which this process received no
        heartbeat from any process: seconds when the whole machine stood still (or this process did)."""
        with self._lock:
            ts = [t for t in self.hb_recv if t0_utime <= t <= t1_utime]
        edges = [t0_utime, *ts, t1_utime]
        gap, at = max((b - a, a) for a, b in zip(edges, edges[1:], strict=False))
        return gap * 1e-6, at * 1e-6

    # -- waiting ------------------------------------------------------------------------------------
    def wait_for(self, pred: Callable[[], bool], timeout_s: float, what: str = "") -> None:
        if not self.reached(pred, timeout_s, what):
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}\n{self.tail()}")

    def reached(self, pred: Callable[[], bool], timeout_s: float, what: str = "") -> bool:
        """Whether pred() came true within timeout_s. For a scenario step that may not come (the
        scenario records it and the test that needs it fails saying so); launch.py exiting is always
        an error."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if pred():
                return True
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(f"launch.py exited ({self.proc.returncode}) waiting for {what}\n{self.tail()}")
            time.sleep(0.01)
        return False

    @property
    def phase(self) -> int:
        with self._lock:
            return self.statuses[-1].msg.phase if self.statuses else -1

    @property
    def trial(self) -> int:
        with self._lock:
            return self.statuses[-1].msg.trial if self.statuses else 0

    def wait_phase(self, phases: int | tuple[int, ...], timeout_s: float, trial: int | None = None) -> Status:
        want = (phases,) if isinstance(phases, int) else phases

        def hit() -> bool:
            with self._lock:
                return any(s.msg.phase in want and (trial is None or s.msg.trial == trial) for s in self.statuses)

        names = ", ".join(PHASES.get(p, str(p)) for p in want)
        self.wait_for(hit, timeout_s, f"phase {names}" + (f" of trial {trial}" if trial else ""))
        with self._lock:
            return next(s for s in self.statuses if s.msg.phase in want and (trial is None or s.msg.trial == trial))

    def ended(self, trial: int) -> Status | None:
        with self._lock:
            return next((s for s in self.statuses if s.msg.trial == trial and s.msg.phase in END_PHASES), None)

    def wait_running(self, names: list[str] | None = None, timeout_s: float = 60.0) -> None:
        """Every (named) process running with a heartbeat, per the supervisor's table."""
        def ok() -> bool:
            t = self.table.table
            want = names or list(t)
            return bool(t) and all(n in t and t[n].state == "running" for n in want)
        self.wait_for(ok, timeout_s, f"processes running: {names or 'all'}")

    # -- faults -------------------------------------------------------------------------------------
    def kill(self, name: str, sig: int = signal.SIGKILL) -> Kill:
        pid = self.table.pid(name)
        assert pid and _ours(pid, self.url), f"{name} is not running: {self.table.table.get(name)}"
        k = Kill(name, pid, now_utime(), self.phase)
        with self._lock:
            self.kills.append(k)
        faults.kill(pid, sig)
        return k

    def signal(self, name: str, sig: int) -> int:
        """Send a signal (SIGSTOP/SIGCONT: a hung process) to a supervised process; returns the pid."""
        pid = self.table.pid(name)
        assert pid and _ours(pid, self.url), f"{name} is not running"
        faults.kill(pid, sig)
        return pid

    def wait_back(self, k: Kill, timeout_s: float = 30.0) -> Kill:
        self.wait_for(lambda: bool(k.back_utime), timeout_s, f"{k.name} restarted")
        return k

    def request_mode(self, mode: int | None) -> None:
        """Stand in for the executive: repeat GRASP_REQUEST `mode` every 0.1 s (None: stop repeating)."""
        self._repeat_mode = mode
        if mode is None or self._repeat is not None:
            return

        def loop() -> None:
            while self._repeat_mode is not None and self.proc is not None and self.proc.poll() is None:
                r = msgs.grasp_request_t()
                r.utime, r.mode, r.source = now_utime(), self._repeat_mode, "faulttest (executive stand-in)"
                assert self.bus is not None
                self.bus.publish(C.GRASP_REQUEST, r)
                time.sleep(0.1)
            self._repeat = None

        self._repeat = threading.Thread(target=loop, daemon=True)
        self._repeat.start()

    def has_event(self, kind: str) -> bool:
        with self._lock:
            return any(k == kind for _t, k, _d in self.events)

    def publish(self, channel: str, msg: Any) -> None:
        assert self.bus is not None
        self.bus.publish(channel, msg)


PHASES = {getattr(S, n): n.lower() for n in ("IDLE", "APPROACH", "WAIT_OBJECT", "GRASP", "CARRY", "RELEASE",
                                               "RETURN", "DONE", "ABORTED")}


@contextmanager
def realtime(priority: int) -> Iterator[str]:
    """The calling thread on SCHED_FIFO for a while (where the machine allows it), then back to normal.

    For a test that stands in for a device: an E-stop button or a faulty camera does not wait for a
    core. A test process at normal priority on a full machine could be preempted between stamping an
    ESTOP and sending it (one ESTOP showed 330-445 ms on every path at once), and that delay was
    counted as every actuator's latency."""
    note = thread_fifo(priority)
    try:
        yield note
    finally:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def _killpg(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _ours(pid: int, url: str) -> bool:
    return faults.on_bus(pid, url)


def _reap_children_groups(run: SystemRun) -> None:
    """Children of launch.py run in their own process groups: SIGKILL any of this run's left over."""
    for p in run.table.table.values():
        if p.pid and _ours(p.pid, run.url):
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


# ------------------------------------------------------------------------------------ the log -----
def _arr(rows: list[tuple], n: int) -> np.ndarray:
    return np.asarray(rows, dtype=float).reshape(-1, n)


@dataclass
class LogView:
    """The recorded channels a fault check reads, as arrays (column 0: the message's utime in s)."""

    path: Path
    hand: np.ndarray = field(default=None)  # utime, position, current, reference, fresh, level, seq, commanded
    command: np.ndarray = field(default=None)  # utime, reference
    grasp: np.ndarray = field(default=None)  # utime, command, position, safety, mode, mu, estop, epsilon, seq,
    #                                           then the five tactile utimes (s, 0 = none)
    contact: np.ndarray = field(default=None)  # utime, max finger force, total force
    sim_arm: np.ndarray = field(default=None)  # utime, |tcp linear speed|, tcp x, y, z
    targets: np.ndarray = field(default=None)  # HANDOVER_TARGET: utime, valid, quality, bd_base x, y, z
    arm: np.ndarray = field(default=None)  # utime, |tcp linear speed|
    objects: np.ndarray = field(default=None)  # utime, state
    statuses: list = field(default_factory=list)  # (utime, handover_status_t)
    events: list = field(default_factory=list)  # (utime, sim_event_t)
    estops: list = field(default_factory=list)  # (utime, estop_t)
    estops_logged: list = field(default_factory=list)  # (log time s, estop_t): the supervisor's repeats too
    tables: list = field(default_factory=list)  # (utime, process_table_t)
    heartbeats: list = field(default_factory=list)  # (utime, heartbeat_t)
    gaps: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path, heartbeats: bool = False) -> LogView:
        v = cls(path)
        hand, cmd, grasp, contact, sim_arm, arm, objs, tgts = [], [], [], [], [], [], [], []
        want = {C.HAND_STATE, C.HAND_COMMAND, C.GRASP_STATE, C.SIM_CONTACT, C.SIM_ARM, C.ARM_STATE, C.SIM_OBJECT,
                C.HANDOVER_STATUS, C.SIM_EVENT, C.ESTOP, C.PROCESS_TABLE, C.HANDOVER_TARGET}
        if heartbeats:
            want.add(C.HEARTBEAT)
        paths = series_paths(path) or [path]
        for p in paths:
            for m in iter_messages(p, decode=False, on_problem=None):
                v.counts[m.channel] = v.counts.get(m.channel, 0) + 1
        for m in iter_messages(paths, channels=want, on_problem=None):
            x = m.msg
            if x is None:
                continue
            ch = m.channel
            t = x.utime * 1e-6 if hasattr(x, "utime") else m.log_time_ns * 1e-9
            if ch == C.HAND_STATE:
                hand.append((t, x.position[0], abs(x.current_ma[0]), x.reference, x.command_fresh, x.current_level,
                             x.seq, x.command_utime != 0))
            elif ch == C.HAND_COMMAND:
                cmd.append((t, x.reference))
            elif ch == C.GRASP_STATE:
                grasp.append((t, x.command, x.position, x.safety, x.mode, x.mu, x.estop, x.epsilon, x.seq,
                              *(u * 1e-6 for u in x.tactile_utimes)))
            elif ch == C.SIM_CONTACT:
                f = [fc.force_n for fc in x.fingers]
                contact.append((t, max(f), sum(f)))
            elif ch == C.SIM_ARM:
                sim_arm.append((t, float(np.linalg.norm(x.tcp_speed[:3])), *x.tcp_pose[:3]))
            elif ch == C.ARM_STATE:
                arm.append((t, float(np.linalg.norm(x.tcp_speed[:3]))))
            elif ch == C.HANDOVER_TARGET:
                tgts.append((t, x.valid, x.quality, *x.bd_base))
            elif ch == C.SIM_OBJECT:
                objs.append((t, x.state))
            elif ch == C.HANDOVER_STATUS:
                v.statuses.append((t, x))
            elif ch == C.SIM_EVENT:
                v.events.append((t, x))
            elif ch == C.ESTOP:
                v.estops.append((t, x))
                v.estops_logged.append((m.log_time_ns * 1e-9, x))
            elif ch == C.PROCESS_TABLE:
                v.tables.append((t, x))
            elif ch == C.HEARTBEAT:
                v.heartbeats.append((t, x))
        v.hand, v.command, v.grasp = _arr(hand, 8), _arr(cmd, 2), _arr(grasp, 14)
        v.contact, v.sim_arm, v.arm, v.objects = _arr(contact, 3), _arr(sim_arm, 5), _arr(arm, 2), _arr(objs, 2)
        v.targets = _arr(tgts, 6)
        for a in (v.hand, v.command, v.grasp, v.contact, v.sim_arm, v.arm, v.objects, v.targets):
            a[:] = a[np.argsort(a[:, 0], kind="stable")]
        v.gaps = log_gaps(paths)
        return v

    # -- selections ----------------------------------------------------------------------------------
    @staticmethod
    def window(a: np.ndarray, t0: float, t1: float) -> np.ndarray:
        return a[(a[:, 0] >= t0) & (a[:, 0] <= t1)]

    def at(self, a: np.ndarray, t: float) -> np.ndarray | None:
        """The last row at or before t."""
        i = int(np.searchsorted(a[:, 0], t, side="right")) - 1
        return a[i] if i >= 0 else None

    def phase_times(self, trial: int | None = None) -> dict[str, float]:
        """First utime (s) of each phase name (of a trial)."""
        out: dict[str, float] = {}
        for t, s in self.statuses:
            if trial is None or s.trial == trial:
                out.setdefault(s.phase_name, t)
        return out

    def final(self, trial: int) -> Any:
        for _t, s in self.statuses:
            if s.trial == trial and s.phase in END_PHASES:
                return s
        return None

    def object_states(self, t0: float, t1: float) -> set[int]:
        return {int(s) for s in self.window(self.objects, t0, t1)[:, 1]}

    # -- checks ---------------------------------------------------------------------------------------
    def max_closing(self, t0: float, t1: float) -> float:
        """How far (ticks) the reference written to the hand rose above its value at t0, within [t0, t1]."""
        w = self.window(self.hand, t0, t1)
        base = self.at(self.hand, t0)
        if base is None or not len(w):
            return 0.0
        return float(w[:, 3].max() - base[3])

    def peak_current(self, t0: float = -np.inf, t1: float = np.inf) -> float:
        w = self.window(self.hand, t0, t1)
        return float(w[:, 2].max()) if len(w) else 0.0

    def peak_force(self, t0: float = -np.inf, t1: float = np.inf) -> float:
        w = self.window(self.contact, t0, t1)
        return float(w[:, 2].max()) if len(w) else 0.0

    def first_commands_after(self, t: float, n: int = 20) -> np.ndarray:
        return self.window(self.command, t, np.inf)[:n]

    def hand_gap(self, t0: float, t1: float) -> float:
        """Longest interval without HAND_STATE inside [t0, t1] (s)."""
        w = self.window(self.hand, t0, t1)[:, 0]
        if len(w) < 2:
            return t1 - t0
        return float(np.diff(w).max())

    # -- E-stop -------------------------------------------------------------------------------------------
    def estop_onsets(self) -> list[tuple[float, float]]:
        """(engaged, released) utimes (s) of every ESTOP engagement (released = inf if never)."""
        out: list[tuple[float, float]] = []
        engaged = False
        for t, e in sorted(self.estops, key=lambda te: te[0]):
            if e.engaged and not engaged:
                out.append((t, np.inf))
            elif not e.engaged and engaged:
                out[-1] = (out[-1][0], t)
            engaged = bool(e.engaged)
        return out

    def estop_latencies(self) -> list[dict[str, float]]:
        """Per ESTOP engagement, seconds from the ESTOP's utime until each actuator path showed it:
        controller (first GRASP_STATE with estop set), hand driver (first HAND_STATE whose reference no
        longer follows HAND_COMMAND, i.e. the driver's held/opened reference), arm (first SIM_ARM sample
        decelerating, and at rest). nan: that path was already stopped (nothing to measure)."""
        out = []
        for t_e, t_r in self.estop_onsets():
            row: dict[str, float] = {"utime": t_e}
            g = self.window(self.grasp, t_e, min(t_r, t_e + 2.0))
            hit = g[g[:, 6] > 0]
            row["controller"] = float(hit[0, 0] - t_e) if len(hit) else np.inf
            before = self.at(self.hand, t_e)
            h = self.window(self.hand, t_e, min(t_r, t_e + 2.0))
            if before is None or before[7] == 0:
                row["hand_driver"] = np.nan  # it was not following commands (holding already)
            else:
                held = h[h[:, 7] == 0]
                row["hand_driver"] = float(held[0, 0] - t_e) if len(held) else np.inf
            a = self.window(self.sim_arm, t_e - 0.1, t_e + 3.0)
            b = self.at(self.sim_arm, t_e)
            if b is None or b[1] < 0.01:
                row["arm_decel"] = row["arm_stopped"] = np.nan
            else:
                after = a[a[:, 0] >= t_e]
                # braking begins at the first sample slower than the fastest since the ESTOP (a late
                # controller cycle may still accelerate first: that delay is part of the latency)
                dec = after[after[:, 1] < np.maximum.accumulate(np.r_[b[1], after[:, 1]])[:-1] - 0.002]
                rest = after[after[:, 1] < 1e-3]
                row["arm_speed"] = float(b[1])
                # already braking on its own (the end of a move): its first slower sample says nothing
                prev = self.at(self.sim_arm, t_e - 0.025)
                row["arm_was_slowing"] = float(prev is not None and prev[1] - b[1] > 0.002)
                row["arm_decel"] = float(dec[0, 0] - t_e) if len(dec) else np.inf
                row["arm_stopped"] = float(rest[0, 0] - t_e) if len(rest) else np.inf
            # the hand never closes further while the ESTOP is engaged
            row["closing_ticks"] = self.max_closing(t_e + (row["hand_driver"] if np.isfinite(
                row.get("hand_driver", np.nan)) else 0.0), min(t_r, t_e + 2.0))
            out.append(row)
        return out


# -------------------------------------------------------------------------------------------- figures -----
def report(kind: str, **figures: Any) -> None:
    """Print a result line and, when $GG_FAULT_REPORT names a file, append it there as JSON (the figures
    in docs/reliability.md come from such runs)."""
    import json

    line = json.dumps({"kind": kind, **figures}, default=str)
    print("FAULT-REPORT", line)
    path = os.environ.get("GG_FAULT_REPORT")
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")
