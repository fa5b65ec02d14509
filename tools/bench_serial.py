"""Benchmark the SoftHand serial path against the firmware emulator: raw round trips and the driver loop.

    tools/netns.sh python tools/bench_serial.py [--seconds 3] [--object none|rigid|soft]

1. Raw: pyserial GET_CURR_AND_MEAS round trips (write request, parse reply) against the standalone
   emulator process: p50/p99/max in microseconds, and round trips per second.
2. Driver: procs/hand_driver.py against the emulator, uncapped (--max-rate-hz 0) and at the default
   1 kHz cap, with HAND_COMMAND at 1 kHz sweeping 2000..19000 ticks (an object is touched, a rigid one
   stalls the motor at its current limit): HAND_STATE rate, the
   driver's measured round trip (p50/p99), command-to-write age, CPU of driver and emulator.
Opens LCM, so it must run inside tools/netns.sh. Keeps each phase to a few seconds (2-core machine).
"""

from __future__ import annotations

import argparse
import os
import platform
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import serial

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import HAND_COMMAND, HAND_STATE
from gentlegrasp.hand import qbproto as qb
from gentlegrasp.system.hostinfo import cpu_model

ROOT = Path(__file__).resolve().parent.parent
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def start_emulator(link: Path, obj: str) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-m", "gentlegrasp.sim.softhand_emulator", "--pty-link", str(link), "--object", obj,
         "--log-level", "WARNING"],
        cwd=ROOT, start_new_session=True,
    )
    end = time.monotonic() + 5
    while not os.path.islink(link):
        if time.monotonic() > end:
            raise SystemExit("emulator did not start")
        time.sleep(0.02)
    return p


def stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def pct(a: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(a), q)) if len(a) else float("nan")


def bench_raw(link: Path, seconds: float, emu_pid: int) -> None:
    ser = serial.Serial(str(link), 2000000, timeout=0)
    fd = ser.fileno()
    parser = qb.FrameParser()
    req = qb.get_curr_and_meas(1)
    ser.write(qb.activate(1) + qb.set_inputs(1, 9000))
    rts: list[float] = []
    timeouts = 0
    c0, t_end = cpu_s(emu_pid), time.perf_counter() + seconds
    t_start = time.perf_counter()
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        os.write(fd, req)
        got = False
        while not got:
            r, _, _ = select.select([fd], [], [], 0.05)
            if not r:
                timeouts += 1
                break
            for f in parser.feed(os.read(fd, 4096)):
                if f.command == qb.Cmd.GET_CURR_AND_MEAS:
                    got = True
        if got:
            rts.append((time.perf_counter() - t0) * 1e6)
    el = time.perf_counter() - t_start
    emu_cpu = (cpu_s(emu_pid) - c0) / el * 100
    ser.close()
    print(f"raw pyserial round trip (GET_CURR_AND_MEAS, {len(rts)} in {el:.1f} s): "
          f"p50 {pct(rts, 50):.0f} us, p99 {pct(rts, 99):.0f} us, max {max(rts):.0f} us; "
          f"{len(rts) / el:.0f} round trips/s; timeouts {timeouts}; emulator CPU {emu_cpu:.0f} %")


def bench_driver(link: Path, seconds: float, emu_pid: int, max_rate: float, url: str) -> None:
    bus = Bus(url)
    states: list[tuple[int, msgs.hand_state_t]] = []
    bus.subscribe(HAND_STATE, msgs.hand_state_t, lambda m, c, t: states.append((t, m)))
    drv = subprocess.Popen(
        [sys.executable, "-m", "procs.hand_driver", "--port", str(link), "--max-rate-hz", str(max_rate),
         "--log-level", "ERROR"],
        cwd=ROOT, start_new_session=True, env=dict(os.environ, LCM_DEFAULT_URL=url),
    )
    try:
        end = time.monotonic() + 10
        while not states:
            if time.monotonic() > end or drv.poll() is not None:
                raise SystemExit("driver produced no HAND_STATE")
            bus.handle(0.01)
        warm = time.monotonic() + 0.5
        while time.monotonic() < warm:
            bus.handle(0.01)
        states.clear()
        c_drv, c_emu = cpu_s(drv.pid), cpu_s(emu_pid)
        t_start = time.monotonic()
        nxt = t_start
        sent = 0
        while time.monotonic() - t_start < seconds:
            now = time.monotonic()
            if now >= nxt:  # 1 kHz commands, like the grasp controller
                c = msgs.hand_command_t()
                c.utime = now_utime()
                c.reference = 10500 + int(8500 * np.sin(now * 3))  # sweeps 2000..19000: contact, stall
                c.activate = True
                c.tactile_utime = c.utime
                bus.publish(HAND_COMMAND, c)
                sent += 1
                nxt += 0.001
            r, _, _ = select.select(bus.filenos(), [], [], max(0.0, nxt - time.monotonic()))
            if r:
                bus.handle(0)
        el = time.monotonic() - t_start
        cpu_d = (cpu_s(drv.pid) - c_drv) / el * 100
        cpu_e = (cpu_s(emu_pid) - c_emu) / el * 100
    finally:
        stop(drv)
    ms = [m for _, m in states]
    rt = [m.round_trip_us for m in ms]
    # publish latency: HAND_STATE receive time - measurement utime
    lat = [(t - m.utime) for t, m in states]
    cmd_age = [(m.utime - m.command_utime) for m in ms if m.command_utime]
    rate = len(ms) / el
    print(f"driver --max-rate-hz {max_rate:g}: HAND_STATE {rate:.0f}/s ({len(ms)} in {el:.1f} s, {sent} commands "
          f"sent); round trip p50 {pct(rt, 50):.0f} us, p99 {pct(rt, 99):.0f} us, max {max(rt):.0f} us; "
          f"reply-to-bus p50 {pct(lat, 50):.0f} us; command age at write p50 {pct(cmd_age, 50):.0f} us, "
          f"p99 {pct(cmd_age, 99):.0f} us; timeouts {ms[-1].timeouts - ms[0].timeouts}; "
          f"CPU driver {cpu_d:.0f} %, emulator {cpu_e:.0f} %; current max {max(m.current_ma[0] for m in ms)} mA, "
          f"{sum(m.current_level == 2 for m in ms) / len(ms):.0%} of cycles above the hard limit")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--object", default="none", choices=["none", "rigid", "soft"])
    ap.add_argument("--lcm-url", default="udpm://239.255.76.67:7791?ttl=0")
    args = ap.parse_args()
    if os.environ.get("GG_IN_NETNS") != "1":
        print("bench_serial.py opens LCM: run it as tools/netns.sh python tools/bench_serial.py", file=sys.stderr)
        return 2
    print(f"machine: {os.cpu_count()} cpus, {cpu_model()}, Python {platform.python_version()}, object {args.object}")
    with tempfile.TemporaryDirectory() as d:
        link = Path(d) / "softhand"
        emu = start_emulator(link, args.object)
        try:
            bench_raw(link, args.seconds, emu.pid)
            for rate in (0.0, 1000.0):
                bench_driver(link, args.seconds, emu.pid, rate, args.lcm_url)
        finally:
            stop(emu)
    return 0


if __name__ == "__main__":
    sys.exit(main())
