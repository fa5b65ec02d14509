"""Whole-system benchmark: run the simulated handover demo (the default profile) once and report, while
its handover runs, each process's CPU against its budget, the channel rates against the rates the
system is built for, the controller's loop period jitter, and the longest a normal-priority thread
waited for a CPU. Run inside the private namespace:

    tools/netns.sh python tools/bench_system.py [--profile profiles/sim.toml] [--keep run.mcap] [--time-scale auto]

CPU is sampled from /proc (utime + stime of every thread of each process, every 0.5 s), independent of
what the processes report, over the handover (from its approach to its end), with each process's
context switches a second (/proc/<pid>/task/*/status): how often its threads were woken from a sleep,
and how often another task took the CPU from them. The
starvation probe is a thread of this tool at normal priority that sleeps 1 ms at a time and records how
late each wake-up was. CPU is per wall second; the channel rates are in the log's time, which is run
time in a run slower than real time (--time-scale). The figures and the budget are in docs/perf-system.md.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.logs import iter_messages
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.system.hostinfo import cpu_model, proc_cpu_s, wake_cost_us

ROOT = Path(__file__).resolve().parent.parent


# The CPU budget of the simulated system on a 2-core machine of this project's kind (% of one core, while
# a handover runs): the whole system within 110 % of the machine's 200 %.
BUDGET = {  # per process, summing to the total: about half of a 2-core machine
    "sim_world": 28.0, "hand_driver": 14.0, "grasp_controller": 14.0, "tactile_*": 28.0, "aruco_tracker": 7.0,
    "logger": 7.0, "executive": 5.0, "ur_emulator": 5.0, "launch": 2.0,
}
BUDGET_TOTAL = 110.0
assert abs(sum(BUDGET.values()) - BUDGET_TOTAL) < 1e-9, "the per-process budgets must add up to the total"

# What each channel must carry (Hz), and the rate-keeping processes' targets.
NOMINAL = {"HAND_STATE": 900.0, "HAND_COMMAND": 950.0, "GRASP_STATE": 950.0, "TACTILE_THUMB": 29.0,
           "TACTILE_INDEX": 29.0, "TACTILE_MIDDLE": 29.0, "TACTILE_RING": 29.0, "TACTILE_LITTLE": 29.0,
           "ARM_STATE": 95.0}


def budget_of(name: str) -> tuple[str, float]:
    if name.startswith("tactile_"):
        return "tactile_*", BUDGET["tactile_*"]
    return name, BUDGET.get(name, 0.0)


class CpuSampler:
    """CPU seconds of each process of the run (matched by its command line), sampled every 0.5 s."""

    def __init__(self, root: Path) -> None:
        self.root = str(root)
        self.samples: list[tuple[float, dict[str, float]]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _name(self, cmd: str) -> str | None:
        if "procs." in cmd or "procs/" in cmd:
            m = re.search(r"procs[./](\w+)", cmd)
            name = m.group(1) if m else None
            if name == "tactile_sensor":
                f = re.search(r"--finger (\w+)", cmd)
                name = f"tactile_{f.group(1)}" if f else name
            return name
        if "gentlegrasp.sim.ur_emulator" in cmd:
            return "ur_emulator"
        m = re.search(r"tools[./](\w+)", cmd)  # a tool run as a process of the profile (foxglove_bridge)
        if m and "bench_system" not in m.group(1):
            return m.group(1)
        if cmd.endswith("launch.py") or "launch.py --" in cmd:
            return "launch"
        return None

    def snap(self) -> dict[str, float]:
        out: dict[str, float] = defaultdict(float)
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                if self.root not in cmd and "ur_emulator" not in cmd:
                    continue
                name = self._name(cmd.strip())
                if name is None:
                    continue
                cpu = proc_cpu_s(int(pid))
                vol, invol = context_switches(pid)
            except (OSError, IndexError, ValueError):
                continue
            out[name] += cpu
            out[f"{name}/vol"] += vol
            out[f"{name}/invol"] += invol
        return out

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.monotonic(), self.snap()))
            self._stop.wait(0.5)

    def start(self) -> None:
        self._t.start()

    def stop(self) -> None:
        self._stop.set()
        self._t.join()

    def rates(self, t0: float, t1: float) -> dict[str, float]:
        """Each sampled count's rate per second between t0 and t1 (the samples nearest inside)."""
        inside = [(t, s) for t, s in self.samples if t0 <= t <= t1]
        out = {}
        for n in {n for _, s in inside for n in s}:
            seen = [(t, s[n]) for t, s in inside if n in s]
            if len(seen) >= 2 and seen[-1][0] > seen[0][0]:
                out[n] = (seen[-1][1] - seen[0][1]) / (seen[-1][0] - seen[0][0])
        return out

    def percent(self, t0: float, t1: float) -> dict[str, float]:
        """Each process's CPU % of one core between t0 and t1."""
        return {n: 100.0 * v for n, v in self.rates(t0, t1).items() if "/" not in n}


def context_switches(pid: str) -> tuple[int, int]:
    """(voluntary, involuntary) context switches of all of a process's threads so far: a thread that sleeps
    and is woken counts one voluntary switch, one that a higher-priority or fairer task took the CPU from
    counts an involuntary one. Both cost the process cache refills besides the switch itself."""
    vol = invol = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            text = Path(f"/proc/{pid}/task/{tid}/status").read_text()
        except OSError:
            continue  # the thread ended between the listing and the read
        for line in text.splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                vol += int(line.split()[1])
            elif line.startswith("nonvoluntary_ctxt_switches:"):
                invol += int(line.split()[1])
    return vol, invol


class StarvationProbe:
    """A normal-priority thread sleeping 1 ms at a time: how late its wake-ups come."""

    def __init__(self) -> None:
        self.late: list[tuple[float, float]] = []  # (how late, when)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.monotonic()
            time.sleep(0.001)
            self.late.append((time.monotonic() - t - 0.001, time.monotonic()))

    def start(self) -> None:
        self._t.start()

    def stop(self) -> None:
        self._stop.set()
        self._t.join()

    def worst(self, t0: float, t1: float) -> float:
        vals = [d for d, t in self.late if t0 <= t <= t1]
        return max(vals) if vals else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default=str(ROOT / "profiles" / "sim.toml"))
    ap.add_argument("--keep", default=None, help="keep the MCAP log here")
    ap.add_argument("--with", dest="with_", default=None, metavar="NAMES",
                    help="also run these processes the profile leaves off (launch.py --with), e.g. foxglove_bridge")
    ap.add_argument("--timeout", type=float, default=240.0, help="give up on the run after this long (s)")
    ap.add_argument("--time-scale", default="1", metavar="S",
                    help="the run's time_scale (default 1: the budget is for real time; auto: as the demo picks it "
                         "for this machine, docs/decisions/0009)")
    args = ap.parse_args()
    log = Path(args.keep) if args.keep else Path(tempfile.mkdtemp()) / "bench.mcap"
    wake_us = wake_cost_us()  # before any thread of this tool starts
    print(f"machine: {os.cpu_count()} cores, {cpu_model()}, load before {os.getloadavg()[0]:.1f}, "
          f"a wake-up alone {wake_us:.0f} us of CPU")
    sampler, probe = CpuSampler(ROOT), StarvationProbe()
    sampler.start()
    probe.start()
    t_start = time.monotonic()
    proc = subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "--profile", args.profile, "--no-colour",
                             "--log", str(log), "--set", f"time_scale={args.time_scale}",
                             *(["--with", args.with_] if args.with_ else [])],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    t_ready = t_done = None
    deadline = t_start + args.timeout
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line.rstrip())
        if t_ready is None and "handover: approach" in line:  # the window: one handover, start to end
            t_ready = time.monotonic()
        if t_done is None and ("handover: done" in line or "stopping (" in line):
            t_done = time.monotonic()
        if time.monotonic() > deadline:
            proc.terminate()
    proc.wait()
    sampler.stop()
    probe.stop()
    t_ready = t_ready or t_start
    t_done = t_done or time.monotonic()
    print(f"run: {t_ready - t_start:.1f} s from start to the handover's approach, handover {t_done - t_ready:.1f} s "
          f"(measured over the handover)")
    for ln in lines:
        if "OUTCOME" in ln or re.search(r"\] +(rates\b.*?:|time: )", ln) or "slow (machine busy)" in ln:
            print("  " + ln.split("] ", 1)[-1].strip())
    cpu = sampler.percent(t_ready, t_done)
    switches = sampler.rates(t_ready, t_done)
    print("\nprocess              CPU % of a core   budget   woken/s   preempted/s (context switches)")
    groups: dict[str, float] = defaultdict(float)
    for name in sorted(cpu, key=lambda n: -cpu[n]):
        key, budget = budget_of(name)
        groups[key] += cpu[name]
        b = f"{budget:6.1f}" if not name.startswith("tactile_") else "  (x5)"
        print(f"  {name:18s} {cpu[name]:12.1f}   {b}   {switches.get(name + '/vol', 0):7.0f}   "
              f"{switches.get(name + '/invol', 0):7.0f}")
    total = sum(cpu.values())
    verdict = "within" if total <= BUDGET_TOTAL else "OVER"
    print(f"  {'total':18s} {total:12.1f}   {BUDGET_TOTAL:6.1f}  of 200 % ({verdict})")
    over = [f"{k} {v:.1f} > {BUDGET[k]:g}" for k, v in groups.items() if k in BUDGET and v > BUDGET[k]]
    print(f"  over budget: {', '.join(over) if over else 'none'}")
    woken = sum(v for k, v in switches.items() if k.endswith("/vol"))
    preempted = sum(v for k, v in switches.items() if k.endswith("/invol"))
    print(f"  wake-ups: {woken:.0f} a second (and {preempted:.0f} preemptions); at {wake_us:.0f} us each, waking "
          f"alone is ~{woken * wake_us / 1e4:.0f} points of the {total:.1f}")

    span: dict[str, list[int]] = {}
    periods: list[float] = []
    trips: list[tuple[int, float]] = []  # HAND_STATE: the driver's serial round trip of each cycle
    phases: list[tuple[int, int]] = []
    logger_counts: dict[str, int] = {}
    for m in iter_messages(log):  # the channel rates over the handover window, in the log's (the run's) time
        if m.channel.endswith("/json"):
            continue
        span.setdefault(m.channel, []).append(m.log_time_ns)
        if m.channel == "GRASP_STATE" and m.msg is not None and m.msg.loop_period_us > 0:
            periods.append(m.msg.loop_period_us)
        if m.channel == "HAND_STATE" and m.msg is not None:
            trips.append((m.log_time_ns, m.msg.round_trip_us))
        if m.channel == "HANDOVER_STATUS" and m.msg is not None:
            phases.append((m.log_time_ns, m.msg.phase))
        if m.channel == "HEARTBEAT" and m.msg is not None and m.msg.name == "logger":
            logger_counts = heartbeat_counters(m.msg)
    S = msgs.handover_status_t
    starts = [t for t, ph in phases if ph == S.APPROACH]
    ends = [t for t, ph in phases if ph in (S.DONE, S.ABORTED) and starts and t > starts[0]]
    lo = starts[0] if starts else 0
    hi = ends[0] if ends else (phases[-1][0] if phases else 0)
    print("\nchannel              Hz (handover, run time)   must carry")
    for ch in sorted(span, key=lambda c: -len(span[c])):
        ts = np.asarray(span[ch])
        w = ts[(ts >= lo) & (ts <= hi)]
        hz = (len(w) - 1) / ((w[-1] - w[0]) * 1e-9) if len(w) > 2 and w[-1] > w[0] else 0.0
        need = NOMINAL.get(ch)
        verdict = "" if need is None else (f"   >= {need:g}  {'ok' if hz >= need else 'LOW'}")
        print(f"  {ch:22s} {hz:10.1f}{verdict}")
    lost = logger_counts.get("kernel_dropped", 0) + logger_counts.get("dropped", 0)
    if lost:
        print(f"  the logger lost {lost} messages over the run (its last heartbeat: "
              f"{logger_counts.get('kernel_dropped', 0)} in full socket buffers, {logger_counts.get('dropped', 0)} "
              f"queue full): the rates above undercount what was sent")
    if periods:
        p = np.asarray(periods)
        jit = np.abs(p - 1000.0)
        print(f"\ncontroller loop period us: p50 {np.percentile(p, 50):.0f}, p99 {np.percentile(p, 99):.0f}, "
              f"max {p.max():.0f}; jitter p99 {np.percentile(jit, 99):.0f} us (must be < 1000); "
              f"cycles > 2 ms {(p > 2000).sum()}")
    rt = np.asarray([us for t, us in trips if lo <= t <= hi])
    if rt.size:
        print(f"hand link round trip us (the driver's write to its reply, HAND_STATE): "
              f"p50 {np.percentile(rt, 50):.0f}, "
              f"p90 {np.percentile(rt, 90):.0f}, p99 {np.percentile(rt, 99):.0f}, max {rt.max():.0f}; "
              f"> 1 ms {100 * (rt > 1000).mean():.1f} % (a cycle's round trip over its period loses the cycle)")
    print(f"longest wait of a normal-priority thread for a CPU: {1e3 * probe.worst(t_start, t_ready):.1f} ms "
          f"before the handover, {1e3 * probe.worst(t_ready, t_done):.1f} ms during it (must be < 100)")
    return 0 if proc.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
