"""Benchmark the UR controller emulator through the real ur_rtde: state stream rate and the time
from a moveL call to the first state package that shows motion.

    tools/netns.sh python tools/bench_ur_emulator.py [--host 127.0.0.40] [--moves 20]

Starts the emulator as a child process (an e-Series, --model UR5e: 500 Hz; --model UR5 for the CB3 at
125 Hz that the simulated demo runs; --no-lcm unless --sim-arm), prints numbers, exits. Its CPU, from
/proc, at rest with both clients connected and while moveLs run back and forth. A few seconds.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--host", default="127.0.0.40")
    ap.add_argument("--moves", type=int, default=20)
    ap.add_argument("--stream-s", type=float, default=3.0)
    ap.add_argument("--model", choices=("UR5", "UR5e"), default="UR5e",
                    help="UR5e: e-Series, 500 Hz; UR5: CB3, 125 Hz (profiles/sim.toml)")
    ap.add_argument("--cpu-s", type=float, default=4.0, help="seconds of each CPU phase")
    ap.add_argument("--sim-arm", action="store_true",
                    help="also run with --publish-sim and measure the SIM_ARM rate (needs LCM: run in tools/netns.sh)")
    args = ap.parse_args()
    import rtde_control
    import rtde_receive

    lcm_args = ["--publish-sim"] if args.sim_arm else ["--no-lcm"]
    emu = subprocess.Popen(
        [sys.executable, "-m", "gentlegrasp.sim.ur_emulator", "--host", args.host, "--model", args.model, *lcm_args,
         "--log-level", "WARNING"], cwd=ROOT, start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection((args.host, 29999), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit("emulator did not start") from None
                time.sleep(0.05)
        r = rtde_receive.RTDEReceiveInterface(args.host)
        c = rtde_control.RTDEControlInterface(args.host)

        # 1. State stream: distinct controller timestamps seen by the receive interface.
        seen = set()
        t_end = time.perf_counter() + args.stream_s
        ts0 = r.getTimestamp()
        w0 = time.perf_counter()
        gaps = []
        last_change = w0
        last_ts = ts0
        while time.perf_counter() < t_end:
            ts = r.getTimestamp()
            if ts != last_ts:
                now = time.perf_counter()
                seen.add(ts)
                gaps.append(now - last_change)
                last_change, last_ts = now, ts
            time.sleep(0.0001)
        wall = time.perf_counter() - w0
        ts1 = r.getTimestamp()
        print(f"state stream: {len(seen) / wall:.1f} packages/s received "
              f"(controller clock advanced {(ts1 - ts0) / wall:.3f} s per s); "
              f"gap between new states median {1e3 * statistics.median(gaps):.2f} ms, "
              f"p99 {1e3 * sorted(gaps)[int(0.99 * len(gaps))]:.2f} ms, max {1e3 * max(gaps):.2f} ms")

        # 2. moveL call -> first state package that shows the TCP moving.
        lat, ret = [], []
        p0 = r.getActualTCPPose()
        for i in range(args.moves):
            target = list(p0)
            target[1] += 0.03 if i % 2 == 0 else 0.0
            before = r.getActualTCPPose()
            t0 = time.perf_counter()
            assert c.moveL(target, 0.25, 1.2, True)
            t_ret = time.perf_counter()
            while r.getActualTCPPose() == before:
                time.sleep(0.0001)
            t_move = time.perf_counter()
            lat.append(t_move - t0)
            ret.append(t_ret - t0)
            while c.getAsyncOperationProgress() >= 0:
                time.sleep(0.002)
        lat.sort()
        ret.sort()
        print(f"moveL(async) call -> motion seen in the state stream: median {1e3 * statistics.median(lat):.1f} ms, "
              f"min {1e3 * lat[0]:.1f}, max {1e3 * lat[-1]:.1f} ms over {len(lat)} moves")
        print(f"moveL(async) call returns after: median {1e3 * statistics.median(ret):.1f} ms, "
              f"max {1e3 * ret[-1]:.1f} ms")

        # 3. A blocking moveL: return time against the planned duration d/v + v/a.
        target = list(p0)
        target[2] -= 0.05
        t0 = time.perf_counter()
        assert c.moveL(target, 0.25, 1.2)
        blocking = time.perf_counter() - t0
        planned = 0.05 / 0.25 + 0.25 / 1.2
        print(f"blocking moveL 5 cm at 0.25 m/s, 1.2 m/s^2: returned after {1e3 * blocking:.0f} ms "
              f"(profile {1e3 * planned:.0f} ms)")
        # 4. The emulator's CPU (utime + stime of all its threads, /proc), at rest and while moving.
        def cpu_s() -> float:
            fields = Path(f"/proc/{emu.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

        def cpu_phase(moving: bool) -> float:
            t0, c0, k = time.monotonic(), cpu_s(), 0
            while time.monotonic() - t0 < args.cpu_s:
                if moving and c.getAsyncOperationProgress() < 0:
                    target = list(p0)
                    target[0] += 0.05 if k % 2 == 0 else 0.0
                    k += 1
                    assert c.moveL(target, 0.25, 1.2, True)
                r.getActualTCPPose()
                time.sleep(0.01)  # a 100 Hz client loop, as the executive's
            return 100.0 * (cpu_s() - c0) / (time.monotonic() - t0)

        rest, moving = cpu_phase(False), cpu_phase(True)
        print(f"emulator CPU ({args.model}, both clients connected): {rest:.1f} % of a core at rest, "
              f"{moving:.1f} % while moveLs run back and forth")
        rss_kb = next(int(line.split()[1]) for line in Path(f"/proc/{emu.pid}/status").read_text().splitlines()
                      if line.startswith("VmRSS:"))
        print(f"emulator resident memory: {rss_kb / 1024:.0f} MB")
        if args.sim_arm:
            import gentlegrasp_msgs as msgs
            from gentlegrasp.comms.bus import Bus
            from gentlegrasp.comms.channels import SIM_ARM

            bus = Bus()
            stamps: list[int] = []
            bus.subscribe(SIM_ARM, msgs.sim_arm_t, lambda m, ch, t: stamps.append(m.utime), queue=1000)
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                bus.handle(0.01)
            gaps = np.diff(stamps) * 1e-3 if len(stamps) > 2 else np.array([0.0])
            print(f"SIM_ARM: {len(stamps) / 2.0:.1f} Hz received; gap median {np.median(gaps):.2f} ms, "
                  f"max {gaps.max():.2f} ms")
            bus.close()
        c.stopScript()
        c.disconnect()
        r.disconnect()
        from gentlegrasp.system.hostinfo import cpu_model

        print(f"machine: {cpu_model()}, {os.cpu_count()} cpus, "
              f"load average {os.getloadavg()[0]:.2f}")
    finally:
        emu.terminate()
        emu.wait(5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
