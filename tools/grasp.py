#!/usr/bin/env python3
"""Ask the grasp controller to open, grasp, hold or release, and watch the grasp: for a first grasp with
the arm still (no executive), and for trying setpoints by hand.

    python tools/grasp.py grasp [--setpoint 0.5] [--watch 8]
    python tools/grasp.py open

Publishes GRASP_REQUEST a few times (a datagram can be lost; the controller keeps the newest), then
prints GRASP_STATE twice a second for --watch seconds: mode, contact, mean deformation mu against the
setpoint, the command and encoder position, the motor current, stable and settle time, safety.
"""

from __future__ import annotations

import argparse
import sys
import time

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, BusError, now_utime
from gentlegrasp.comms.channels import GRASP_REQUEST, GRASP_STATE
from gentlegrasp.grasp.control import MODE_NAMES, SAFETY_NAMES

MODES = {name: mode for mode, name in MODE_NAMES.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=tuple(MODES))
    ap.add_argument("--setpoint", type=float, default=None, help="mu setpoint for grasp (default: the controller's)")
    ap.add_argument("--watch", type=float, default=5.0, help="print GRASP_STATE for this long, s (0: do not)")
    ap.add_argument("--lcm-url", default=None)
    args = ap.parse_args(argv)
    if args.setpoint is not None and not 0 < args.setpoint < 1:
        print("grasp: --setpoint must be in (0, 1)", file=sys.stderr)
        return 2
    try:
        bus = Bus(args.lcm_url, name="grasp_tool")
    except BusError as exc:
        print(f"grasp: {exc}", file=sys.stderr)
        return 2
    latest: dict[str, msgs.grasp_state_t] = {}
    bus.subscribe(GRASP_STATE, msgs.grasp_state_t, lambda m, _c, _t: latest.__setitem__("state", m), queue=10)
    req = msgs.grasp_request_t()
    req.mode, req.source = MODES[args.mode], "tools/grasp.py"
    req.has_setpoint, req.setpoint = args.setpoint is not None, args.setpoint or 0.0
    for _ in range(5):
        req.utime = now_utime()
        bus.publish(GRASP_REQUEST, req)
        bus.handle(0.1)
    print(f"GRASP_REQUEST {args.mode}" + (f" setpoint {args.setpoint:g}" if args.setpoint is not None else ""))
    end = time.monotonic() + args.watch
    next_print = 0.0
    while time.monotonic() < end:
        bus.handle(0.05)
        if latest and time.monotonic() >= next_print:
            next_print = time.monotonic() + 0.5
            s = latest["state"]
            settle = f"{s.settle_time_s:.2f} s" if s.settle_time_s >= 0 else "-"
            print(f"{MODE_NAMES.get(s.mode, s.mode):7s} contact={s.epsilon} mu={s.mu:.3f}/{s.setpoint:.2f} "
                  f"command={s.command:7.0f} position={s.position:7.0f} current={s.current_ma:4d} mA "
                  f"stable={int(s.stable)} settle={settle} safety={SAFETY_NAMES.get(s.safety, s.safety)}")
    if args.watch > 0 and not latest:
        print("no GRASP_STATE: is the grasp controller running on this bus?", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
