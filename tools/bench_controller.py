#!/usr/bin/env python3
"""Benchmark the grasp controller: loop rate, period jitter, tactile-to-command and -to-serial latency.

Run inside the private network namespace (it opens LCM):

    tools/netns.sh python -m tools.bench_controller                    # controller + BusRig (plant hand)
    tools/netns.sh python -m tools.bench_controller --hand emulator    # + real hand driver and emulator pty
    tools/netns.sh python -m tools.bench_controller --hand emulator --logger   # + the MCAP logger
    tools/netns.sh python launch.py ... & python -m tools.bench_controller --with-system
                                        # measure an already running system (starts nothing)

Figures:
- loop period from GRASP_STATE.loop_period_us (measured by the controller's RateKeeper): p50, p99,
  p99.9, max, and jitter |period - nominal|; cycles lagging (late by a whole period).
- tactile -> command: HAND_COMMAND.utime - HAND_COMMAND.tactile_utime for the first command that used
  each new tactile frame (the rig's capture utime = its publish time, so this is bus + wait for the
  next cycle + the cycle's own work; a real sensor adds its capture-to-publish processing_us).
- tactile -> serial: HAND_STATE.utime - HAND_STATE.tactile_utime for the first hand state carrying each
  new tactile utime (the driver stamps the measurement read just before it writes SET_INPUTS, so this
  is the capture -> reference-on-the-wire latency within the driver's loop), and command -> serial.
- step cost: GraspController.step + state_message().encode() in this process, microseconds.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.grasp.control import GRASP, ControlInputs, GraspController, state_message
from gentlegrasp.node.runtime import heartbeat_counters
from gentlegrasp.system.hostinfo import cpu_model

ROOT = Path(__file__).resolve().parent.parent


def pct(a, qs=(50, 99, 99.9)) -> str:
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return "n/a"
    parts = [f"p{q:g} {np.percentile(a, q):.0f}" for q in qs]
    return ", ".join(parts) + f", max {a.max():.0f} (n={a.size})"


def machine() -> str:
    return f"{os.cpu_count()} cores, {cpu_model()}, Python {platform.python_version()}"


def step_cost(n: int = 20000) -> tuple[float, float]:
    """Median microseconds of one controller step, and of step + GRASP_STATE encode."""
    ctl = GraspController()
    t0 = 1_700_000_000_000_000
    xs = [ControlInputs(t0 + k * 1000, (0.3, 0.2, 0.1, 0.3, 0.2), (t0 + k * 1000 - 5000,) * 5, 9000.0,
                        t0 + k * 1000 - 500, 120, GRASP) for k in range(n)]
    a, b = [], []
    for x in xs:
        s = time.perf_counter_ns()
        y = ctl.step(x)
        m = time.perf_counter_ns()
        state_message(x, y, 0, 1000.0).encode()
        e = time.perf_counter_ns()
        a.append(m - s)
        b.append(e - s)
    return float(np.median(a)) / 1e3, float(np.median(b)) / 1e3


class Collector:
    def __init__(self, bus: Bus) -> None:
        self.periods: list[float] = []
        self.seqs: list[int] = []
        self.cmd_lat: list[int] = []
        self.cmd_recv_lat: list[int] = []
        self.serial_lat: list[int] = []
        self.cmd_to_serial: list[int] = []
        self.heartbeat = None
        self.hand_states = 0
        self._seen_cmd_t: set[int] = set()
        self._seen_hand_t: set[int] = set()
        self._seen_hand_c: set[int] = set()
        self.on = False
        bus.subscribe(channels.GRASP_STATE, msgs.grasp_state_t, self._state, queue=10000)
        bus.subscribe(channels.HAND_COMMAND, msgs.hand_command_t, self._cmd, queue=10000)
        bus.subscribe(channels.HAND_STATE, msgs.hand_state_t, self._hand, queue=10000)
        bus.subscribe(channels.HEARTBEAT, msgs.heartbeat_t, self._hb)

    def _state(self, m, _c, _r) -> None:
        if self.on:
            self.periods.append(m.loop_period_us)
            self.seqs.append(m.seq)

    def _cmd(self, m, _c, recv) -> None:
        if self.on and m.tactile_utime and m.tactile_utime not in self._seen_cmd_t:
            self._seen_cmd_t.add(m.tactile_utime)
            self.cmd_lat.append(m.utime - m.tactile_utime)
            self.cmd_recv_lat.append(recv - m.tactile_utime)

    def _hand(self, m, _c, _r) -> None:
        if not self.on:
            return
        self.hand_states += 1
        if m.tactile_utime and m.tactile_utime not in self._seen_hand_t:
            self._seen_hand_t.add(m.tactile_utime)
            self.serial_lat.append(m.utime - m.tactile_utime)
        if m.command_utime and m.command_utime not in self._seen_hand_c:
            self._seen_hand_c.add(m.command_utime)
            self.cmd_to_serial.append(m.utime - m.command_utime)

    def _hb(self, m, _c, _r) -> None:
        if m.name == "grasp_controller":
            self.heartbeat = heartbeat_counters(m)


class TactileOnly:
    """Five 30 Hz tactile publishers with a slowly varying scripted deformation (no plant)."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        start = now_utime()
        self.next = [start + i * 6_000 for i in range(5)]
        self.seq = 0

    def pump(self, seconds: float) -> None:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            now = now_utime()
            for i in range(5):
                if now >= self.next[i]:
                    d = 0.35 + 0.25 * math.sin(now * 1e-6 * 2.0 + i)
                    m = msgs.tactile_state_t()
                    m.utime, m.seq, m.finger, m.deformation = now, self.seq, i, d
                    self.bus.publish(channels.tactile_channel(i), m)
                    self.next[i] += 33_333
            self.seq += 1
            if self.bus.handle(0.0005):
                self.bus.drain()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Grasp controller benchmark (run within tools/netns.sh)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--hand", choices=("rig", "emulator"), default="rig",
                    help="rig: this script plays the hand from the plant; emulator: hand_driver + emulator pty")
    ap.add_argument("--logger", action="store_true", help="also run procs/logger.py (all channels)")
    ap.add_argument("--with-system", action="store_true", help="measure a running system; start nothing")
    ap.add_argument("--priority", type=int, default=0, help="pass --priority to the controller (SCHED_FIFO)")
    ap.add_argument("--nice", type=int, default=0, help="pass --nice to the controller")
    ap.add_argument("--lcm-url", default=None)
    args = ap.parse_args(argv)

    print(f"machine: {machine()}")
    s1, s2 = step_cost()
    print(f"step cost: controller step {s1:.1f} us, step + GRASP_STATE encode {s2:.1f} us (median)")
    bus = Bus(args.lcm_url)
    col = Collector(bus)
    children: list[subprocess.Popen] = []
    tmp = tempfile.TemporaryDirectory(prefix="bench_controller_")
    env = dict(os.environ, LCM_DEFAULT_URL=bus.url, PYTHONUNBUFFERED="1")
    quiet = dict(cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    feeder = None
    try:
        if not args.with_system:
            if args.hand == "emulator":
                link = str(Path(tmp.name) / "softhand")
                children.append(subprocess.Popen(
                    [sys.executable, "-m", "gentlegrasp.sim.softhand_emulator", "--pty-link", link,
                     "--object", "soft", "--log-level", "WARNING"], **quiet))
                for _ in range(100):
                    if os.path.exists(link):
                        break
                    time.sleep(0.05)
                children.append(subprocess.Popen(
                    [sys.executable, "-m", "procs.hand_driver", "--port", link, "--log-level", "WARNING"], **quiet))
                feeder = TactileOnly(bus)
            else:
                from tools import make_fixtures

                make_fixtures.CAPTURE_LATENCY_US = 0  # capture utime = publish time
                feeder = make_fixtures.BusRig(bus)
            if args.logger:
                children.append(subprocess.Popen(
                    [sys.executable, "-m", "procs.logger", "--out", str(Path(tmp.name) / "bench.mcap"),
                     "--log-level", "WARNING"], **quiet))
            cmd = [sys.executable, "-m", "procs.grasp_controller", "--rate", str(args.rate), "--log-level", "WARNING"]
            if args.priority:
                cmd += ["--priority", str(args.priority)]
            if args.nice:
                cmd += ["--nice", str(args.nice)]
            children.append(subprocess.Popen(cmd, **quiet))
            pump = feeder.pump
            pump(1.5)  # start-up
            r = msgs.grasp_request_t()
            r.utime, r.mode, r.source = now_utime(), GRASP, "bench"
            bus.publish(channels.GRASP_REQUEST, r)
            pump(0.5)
        else:
            def pump(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    if bus.handle(0.01):
                        bus.drain()
        col.on = True
        t0 = time.monotonic()
        pump(args.seconds)
        wall = time.monotonic() - t0
        col.on = False
    finally:
        for p in reversed(children):
            p.terminate()
        for p in children:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        tmp.cleanup()

    nominal = 1e6 / args.rate
    per = np.asarray(col.periods)
    what = "running system" if args.with_system else (
        f"controller + {'hand_driver + emulator + 5 tactile publishers' if args.hand == 'emulator' else 'BusRig'}"
        + (" + logger" if args.logger else ""))
    sched = f"SCHED_FIFO {args.priority}" if args.priority else (f"nice {args.nice}" if args.nice else "normal")
    if args.with_system:
        sched = "as the running system set it"
    print(f"setup: {what}; {args.seconds:g} s at {args.rate:g} Hz; controller scheduling {sched}")
    if per.size == 0:
        print("no GRASP_STATE received")
        return 1
    seqs = np.asarray(col.seqs)
    missing = int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0
    print(f"cycles received: {per.size} in {wall:.2f} s = {per.size / wall:.0f} Hz; {missing} lost on the bus")
    print(f"loop period us: {pct(per)}")
    print(f"period jitter |T - {nominal:.0f}| us: {pct(np.abs(per - nominal))}")
    print(f"periods > 2x nominal: {int(np.sum(per > 2 * nominal))}")
    if col.heartbeat:
        hb = col.heartbeat
        print(f"controller heartbeat: cycles {hb.get('cycles')}, lagging {hb.get('lagging')}")
    print(f"tactile -> HAND_COMMAND (cycle stamp) us: {pct(col.cmd_lat)}")
    print(f"tactile -> HAND_COMMAND received here us: {pct(col.cmd_recv_lat)}")
    if col.serial_lat:
        where = "rig's HAND_STATE (no serial)" if (args.hand == "rig" and not args.with_system) else "serial write"
        print(f"tactile -> {where} us: {pct(col.serial_lat)}")
        print(f"HAND_COMMAND -> {where} us: {pct(col.cmd_to_serial)}")
        print(f"hand states: {col.hand_states / wall:.0f} Hz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
