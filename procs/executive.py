"""UR5 executive: the handover state machine against a UR controller with ur_rtde.

The same code drives the emulated controller in simulation (127.0.0.1) and a real UR5 or UR5e (its address
from the profile). The loop is gentlegrasp.handover.executive_node.ExecutiveNode; the controller's side
(connecting, the program, async moves, the watchdog) is gentlegrasp.arm.rtde_client. With --priority the
main thread (the ESTOP, the state machine, the RTDE commands) is real-time; ur_rtde's threads stay on normal
scheduling.
"""

from __future__ import annotations

import argparse
import logging
import sys

from gentlegrasp.arm.rtde_client import connect, parse_tcp
from gentlegrasp.comms.bus import SAFETY_RX_PRIORITY, Bus, BusError
from gentlegrasp.handover.executive_node import ExecutiveNode
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging, thread_fifo

log = logging.getLogger("executive")


def build_parser() -> argparse.ArgumentParser:
    ap = base_parser(__doc__, "executive")
    ap.add_argument("--robot-host", default="127.0.0.1", help="UR controller address")
    ap.add_argument("--connect-timeout", type=float, default=20.0)
    ap.add_argument("--trials", type=int, default=1, help="handovers to run, then stay idle")
    ap.add_argument("--rate", type=float, default=200.0, help="loop rate, Hz")
    ap.add_argument("--receive-hz", type=float, default=125.0,
                    help="RTDE state rate for the executive (-1 = the controller's full rate, 500 Hz on e-Series)")
    ap.add_argument("--stop-decel", type=float, default=2.0, help="stopL deceleration, m/s^2")
    ap.add_argument("--rtde-watchdog-hz", type=float, default=2.0,
                    help="ur_rtde watchdog: the control script stops the arm when this process has not kicked it "
                    "for 1/HZ s (it died or hung: nothing else stops a UR when its RTDE client goes); 0 = off. "
                    "A stall of the executive longer than 1/HZ stops the arm too")
    ap.add_argument("--tcp", default="",
                    help="TCP in the flange frame, x,y,z,rx,ry,rz (m, rad): set on the controller for every program; "
                    "every pose of the handover is a pose of this point. Empty: the controller's active TCP "
                    "(the installation's)")
    ap.add_argument("--trial-gap-s", type=float, default=0.0,
                    help="with --trials > 1, wait this long after a handover ends before the next, so that the "
                    "next operator is reaching when the approach is planned")
    ap.add_argument("--estop-rearm-s", type=float, default=3.0,
                    help="after an ESTOP is released, the next handover starts only once it has stayed released "
                    "this long: releasing an E-stop must not by itself restart the machine (ISO 13850)")
    ap.add_argument("--timer-slack-us", type=float, default=-1.0,
                    help="timer slack for this process's threads, ur_rtde's included: its receive threads poll "
                    "the socket, and slack spares wake-ups. -1 (default): 0.4 of the controller's RTDE period "
                    "(3.2 ms on a CB3, 0.8 ms on an e-Series); 0: the kernel's default")
    ap.add_argument("--priority", type=int, default=0,
                    help="SCHED_FIFO priority for the main thread (the ESTOP, the state machine, the RTDE "
                    "commands) alone: ur_rtde's threads stay on normal scheduling; 0 = normal scheduling")
    return ap


def main(argv: list[str] | None = None, bus: Bus | None = None) -> int:
    """Run the executive; bus: the bus to use (a recorded log's, a test's), else one on --lcm-url."""
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, args.name)
    try:
        tcp = parse_tcp(args.tcp)
    except ValueError as exc:
        print(f"executive: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag().install()
    if bus is None:
        try:
            bus = Bus(args.lcm_url, name=args.name, safety_priority=SAFETY_RX_PRIORITY)
        except BusError as exc:
            print(exc, file=sys.stderr)
            return 2
    hb = Heartbeat(bus, args.name)
    node = ExecutiveNode(bus, args, tcp, hb, stop)  # subscribes ESTOP before connecting
    rcv, ctl, identity = connect(args.robot_host, stop, hb, args.connect_timeout, args.receive_hz,
                                 slack_ns=None if args.timer_slack_us < 0 else int(args.timer_slack_us * 1000))
    node.attach(rcv, ctl, identity)
    log.info("scheduling: %s", thread_fifo(args.priority))  # after connect: ur_rtde's threads stay normal
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
