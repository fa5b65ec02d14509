#!/usr/bin/env python3
"""What a message costs its receiver: LCM's receive thread against the polled sockets of gentlegrasp.comms.bus.

    tools/netns.sh python tools/bench_bus.py [--rate 1000] [--seconds 4]

A publisher sends small messages on one channel at --rate Hz. Receivers, each its own process, take
them in one of these ways, and the CPU each uses (from /proc, over the window) is printed in % of a
core and in microseconds per message:

- thread, other channel: LCM's receive thread, subscribed to another channel of the same group (every
  datagram wakes it and is discarded: what a process pays for traffic it does not want);
- thread, handled: subscribed, a loop handling each message as it arrives (LCM's usual pattern);
- poll, 1 ms loop: Bus(receive="poll") drained by a 1 kHz loop (the controller's and driver's pattern;
  the loop's own wake-ups are included);
- poll, 5 ms batches: drained every 5 ms (a reader that batches, as the logger does every 20 ms).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from gentlegrasp.system.hostinfo import cpu_model, proc_cpu_s

ROOT = Path(__file__).resolve().parent.parent

MODES = {
    "thread-other": "thread, other channel",
    "thread-handled": "thread, handled",
    "poll-1ms": "poll, 1 ms loop",
    "poll-5ms": "poll, 5 ms batches",
    "idle-1ms": "(a 1 kHz loop that receives nothing)",
}


def receiver(mode: str, url: str, seconds: float) -> int:
    import lcm

    from gentlegrasp.comms.bus import Bus

    got = [0]
    end = time.monotonic() + seconds
    if mode.startswith("thread"):
        lc = lcm.LCM(url)
        lc.subscribe("BENCH" if mode == "thread-handled" else "OTHER", lambda c, d: got.__setitem__(0, got[0] + 1))
        while time.monotonic() < end:
            lc.handle_timeout(100)
    else:
        bus = Bus(url, receive="poll")
        if mode != "idle-1ms":
            bus.subscribe_raw("BENCH", lambda c, d, t: got.__setitem__(0, got[0] + 1))
        period = 0.005 if mode == "poll-5ms" else 0.001
        while time.monotonic() < end:
            time.sleep(period)
            bus.drain(100_000)
    print(got[0], flush=True)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--lcm-url", default=f"udpm://239.255.76.67:{24000 + os.getpid() % 3000 * 3}?ttl=0")
    ap.add_argument("--receiver", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.receiver:
        return receiver(args.receiver, args.lcm_url, args.seconds + 1.5)
    import lcm

    print(f"machine: {os.cpu_count()} cores, {cpu_model()}, load {os.getloadavg()[0]:.1f}; "
          f"{args.rate:g} messages/s of 100 bytes for {args.seconds:g} s")
    procs = {m: subprocess.Popen([sys.executable, __file__, "--receiver", m, "--lcm-url", args.lcm_url,
                                  "--seconds", str(args.seconds)], stdout=subprocess.PIPE, text=True)
             for m in MODES}
    time.sleep(1.0)  # imports and sockets
    lc = lcm.LCM(args.lcm_url)
    c0 = {m: proc_cpu_s(p.pid) for m, p in procs.items()}
    t0 = time.monotonic()
    sent, nxt = 0, t0
    payload = b"x" * 100
    while time.monotonic() - t0 < args.seconds:
        lc.publish("BENCH", payload)
        sent += 1
        nxt += 1.0 / args.rate
        time.sleep(max(0.0, nxt - time.monotonic()))
    el = time.monotonic() - t0
    used = {m: proc_cpu_s(p.pid) - c0[m] for m, p in procs.items()}
    print("\n| receiver | CPU % of a core | us per message | messages taken |\n|---|---|---|---|")
    for m, p in procs.items():
        out, _ = p.communicate(timeout=10)
        print(f"| {MODES[m]} | {100 * used[m] / el:.2f} | {1e6 * used[m] / sent:.1f} | {out.strip()} of {sent} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
