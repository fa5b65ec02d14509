"""Scheduling probe: is a stall of the real-time processes the kernel's RT throttling, or the machine?

Two probe processes wake every millisecond and record when they ran (CLOCK_MONOTONIC): one at
SCHED_FIFO 99 (above every process of the system), one on normal scheduling. A gap in the FIFO 99
probe means no real-time task ran on that core at all:

* if the normal probe ran during the gap, the kernel throttled real-time tasks (sched_rt_runtime_us:
  by default real-time tasks get 950 ms of each second; the rest is kept for normal ones);
* if neither ran, the machine itself stopped (a virtual machine's vCPU descheduled by the host).

Run it next to the system (inside the same namespace is not needed: it sends nothing):

    python tools/rt_probe.py --seconds 60 [--gap-ms 10]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def probe(out: str, seconds: float, priority: int) -> int:
    if priority > 0:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    n = int(seconds * 1000 * 1.2) + 100
    t = np.zeros(n)
    end = time.monotonic() + seconds
    i = 0
    while i < n:
        now = time.monotonic()
        t[i] = now
        i += 1
        if now >= end:
            break
        time.sleep(0.001)
    np.save(out, t[:i])
    return 0


def gaps(t: np.ndarray, gap_s: float) -> list[tuple[float, float]]:
    d = np.diff(t)
    idx = np.nonzero(d > gap_s)[0]
    return [(float(t[k]), float(t[k + 1])) for k in idx]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--gap-ms", type=float, default=10.0, help="a wake-up this late counts as a gap")
    ap.add_argument("--probe", nargs=2, metavar=("OUT", "PRIORITY"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.probe:
        return probe(a.probe[0], a.seconds, int(a.probe[1]))
    rt_s = Path("/proc/sys/kernel/sched_rt_runtime_us").read_text().strip()
    period = Path("/proc/sys/kernel/sched_rt_period_us").read_text().strip()
    with tempfile.TemporaryDirectory() as d:
        outs = {p: str(Path(d) / f"p{p}.npy") for p in (99, 0)}
        procs = [subprocess.Popen([sys.executable, __file__, "--seconds", str(a.seconds), "--probe", outs[p], str(p)])
                 for p in outs]
        rc = [p.wait() for p in procs]
        if any(rc):
            print(f"rt_probe: a probe failed ({rc}); SCHED_FIFO needs root or an rtprio limit", file=sys.stderr)
            return 1
        rt, normal = np.load(outs[99]), np.load(outs[0])
    gap_s = a.gap_ms / 1e3
    rt_gaps = gaps(rt, gap_s)
    throttled = stopped = 0
    for t0, t1 in rt_gaps:
        ran = np.any((normal > t0 + 0.001) & (normal < t1 - 0.001))
        throttled += bool(ran)
        stopped += not ran
    late_rt = np.diff(rt) - 0.001
    late_n = np.diff(normal) - 0.001
    print(f"kernel: sched_rt_runtime_us {rt_s} of sched_rt_period_us {period}")
    print(f"FIFO 99 probe: {len(rt)} wake-ups, lateness p50 {np.median(late_rt) * 1e3:.2f} ms, p99.9 "
          f"{np.percentile(late_rt, 99.9) * 1e3:.2f} ms, max {late_rt.max() * 1e3:.1f} ms; "
          f"{len(rt_gaps)} gaps > {a.gap_ms:g} ms")
    print(f"normal probe:  {len(normal)} wake-ups, lateness p50 {np.median(late_n) * 1e3:.2f} ms, max "
          f"{late_n.max() * 1e3:.1f} ms")
    print(f"of the FIFO 99 gaps: {throttled} while the normal probe ran (RT throttling), {stopped} while "
          f"neither ran (the machine stopped)")
    for t0, t1 in sorted(rt_gaps, key=lambda x: x[0] - x[1])[:5]:
        print(f"  gap {1e3 * (t1 - t0):.1f} ms at +{t0 - rt[0]:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
