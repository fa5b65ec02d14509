"""Grasp controller process: the switching tactile controller at a fixed rate (default 1 kHz).

The controller node (gentlegrasp.grasp.controller_node) on the bus: each cycle drains the bus, takes the
newest sample of every input, steps the controller and publishes HAND_COMMAND and GRASP_STATE. The loop
rate is independent of the 30 Hz tactile frames. Until the first GRASP_REQUEST it holds where the hand
is, for at most --request-wait-s, then opens until a request says otherwise (a restarted controller
resumes the executive's repeated request). Every ControllerConfig field is a flag, e.g. --kp-mu 1500
--tactile-stale-s 0.1.

Each fingertip may run on its own host (docs/multihost.md): its host's clock is judged from its frames
(gentlegrasp.comms.clocksync). A clock ahead is corrected (its frames' times are taken on this host's
clock: GRASP_STATE and HAND_COMMAND carry the corrected times), one behind or too far ahead is reported;
either way in the heartbeat (counters clock_<finger>_us, and the detail) and the output.

--controller slip runs the slip-aware controller (gentlegrasp.grasp.slip) around the same PI: it also
subscribes TACTILE_SHEAR_<FINGER> and publishes GRASP_SLIP_STATE beside GRASP_STATE (its flags: --slip-*).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys

from gentlegrasp import ConfigError
from gentlegrasp.comms.bus import SAFETY_RX_PRIORITY, Bus, BusError
from gentlegrasp.comms.clocksync import ClockConfig
from gentlegrasp.grasp.control import add_config_flags, config_from_args
from gentlegrasp.grasp.controller_node import ControllerNode
from gentlegrasp.grasp.slip import add_slip_flags, slip_config_from_args
from gentlegrasp.node.runtime import Heartbeat, RateKeeper, StopFlag, base_parser, realtime_setup, setup_logging

log = logging.getLogger("grasp_controller")


def build_parser() -> argparse.ArgumentParser:
    ap = base_parser(__doc__.splitlines()[0], "grasp_controller")
    ap.add_argument("--rate", type=float, default=1000.0, help="control loop rate, Hz")
    ap.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority (0 = normal scheduling)")
    ap.add_argument("--spin-us", type=float, default=-1,
                    help="busy-wait before each cycle, us (default 50 under SCHED_FIFO, else 300)")
    ap.add_argument("--nice", type=int, default=0, help="niceness to ask for (negative needs privilege)")
    ap.add_argument("--max-duty", type=float, default=0.3,
                    help="under SCHED_FIFO, the share of a core the loop may take: a machine too slow for the "
                         "rate runs fewer cycles (reported) rather than starving every normal process")
    ap.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    ap.add_argument("--request-wait-s", type=float, default=0.5,
                    help="hold where the hand is until the first GRASP_REQUEST, at most this long; then OPEN")
    ap.add_argument("--max-cycles", type=int, default=0,
                    help="stop after this many cycles (0 = run until signal)")
    ap.add_argument("--clock-window-s", type=float, default=ClockConfig.window_s,
                    help="a fingertip host's clock is judged from its frames over this window")
    ap.add_argument("--clock-max-lead-s", type=float, default=ClockConfig.max_lead_s,
                    help="a fingertip frame further in the future than this is refused; a lead below it is taken "
                         "as the host's clock offset and corrected (docs/multihost.md)")
    ap.add_argument("--controller", choices=("paper", "slip"), default="slip",
                    help="slip (default): the slip-aware controller around the paper's, which it beats in the "
                         "calibrated simulation (docs/experiments.md); paper: the paper's alone (docs/controller.md)")
    add_config_flags(ap)
    add_slip_flags(ap)
    return ap


def main(argv: list[str] | None = None, bus: Bus | None = None) -> int:
    """Run the node; bus: the bus to use (a recorded log's, a test's), else one on --lcm-url."""
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, args.name)
    if not (math.isfinite(args.rate) and 1.0 <= args.rate <= 10000.0):
        log.error("--rate must be between 1 and 10000 Hz, got %s", args.rate)
        return 2
    if not 0.0 < args.max_duty <= 1.0:
        log.error("--max-duty must be in (0, 1] (a share of a core), got %s", args.max_duty)
        return 2
    try:
        cfg = config_from_args(args)
        slip_cfg = slip_config_from_args(args) if args.controller == "slip" else None
        clock_cfg = ClockConfig(window_s=args.clock_window_s, max_lead_s=args.clock_max_lead_s,
                                deadband_s=min(ClockConfig.deadband_s, args.clock_max_lead_s)).validate()
    except (ConfigError, ValueError) as exc:
        log.error("bad controller setting: %s", exc)
        return 2
    if bus is None:
        try:
            bus = Bus(args.lcm_url, name=args.name, safety_priority=SAFETY_RX_PRIORITY)
        except BusError as exc:
            log.error("%s", exc)
            return 1

    stop = StopFlag().install()
    hb = Heartbeat(bus, args.name)
    node = ControllerNode(bus, cfg, hb, request_wait_s=args.request_wait_s, clock_cfg=clock_cfg, slip_cfg=slip_cfg)
    notes = f"{realtime_setup(args.priority, args.cpu)}, {bus.safety_note}"
    if args.nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)
            notes += f", nice {args.nice}"
        except OSError as exc:
            notes += f", no nice {args.nice} ({exc.strerror})"
    log.info("%s controller at %g Hz (%s); holding for a GRASP_REQUEST (%g s), then open until one",
             args.controller, args.rate, notes, args.request_wait_s)
    # Under SCHED_FIFO a sleep wakes within tens of microseconds of its time: no busy-wait is needed
    # (and a spin would cost every cycle what the wake-up saves). Normal scheduling wakes later.
    spin_us = args.spin_us if args.spin_us >= 0 else (0 if args.priority > 0 else 300)
    rk = RateKeeper(args.rate, spin_s=spin_us * 1e-6, min_sleep_s=0.2 / args.rate,
                    max_duty=args.max_duty if args.priority > 0 else None)
    hb.target_hz = args.rate
    node.run(stop, rk, args.max_cycles)
    return 0


if __name__ == "__main__":
    sys.exit(main())
