"""SoftHand driver process: the qbrobotics serial link <-> LCM (HAND_COMMAND in, HAND_STATE out).

The driver node (gentlegrasp.hand.driver_node: link, limits, the safety rule, reconnects) on a serial
port and the bus. Bad settings exit with code 2 before the port is opened.
"""

from __future__ import annotations

import logging
import sys

from gentlegrasp.comms.bus import SAFETY_RX_PRIORITY, Bus, BusError
from gentlegrasp.hand import qbproto as qb
from gentlegrasp.hand.driver_node import HB, HandConfigError, HandDriver, settings_problems
from gentlegrasp.hand.model import MODEL_CHOICES
from gentlegrasp.hand.safety import STOP_MODES
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging

log = logging.getLogger("hand_driver")


def build_parser():
    ap = base_parser("SoftHand driver: qbrobotics serial protocol <-> HAND_COMMAND / HAND_STATE", "hand_driver")
    ap.add_argument("--port", required=True, help="serial port (/dev/ttyUSB0) or the emulator's pty link")
    ap.add_argument("--baud", type=int, default=2000000)
    ap.add_argument("--device-id", type=int, default=qb.DEFAULT_ID)
    ap.add_argument("--reply-timeout-ms", type=float, default=30.0,
                    help="reply timeout in the loop, at least (raised to 4x the slowest connect round trip)")
    ap.add_argument("--connect-timeout-ms", type=float, default=qb.VENDOR_REPLY_TIMEOUT_S * 1e3,
                    help="reply timeout while connecting, and the loop's ceiling (qbrobotics' tools: 200)")
    ap.add_argument("--info-timeout-ms", type=float, default=(qb.INFO_WAIT_S + qb.INFO_QUIET_S) * 1e3,
                    help="wait this long for the GET_INFO text (qbAPI reads it after 200 ms, then every 50 ms)")
    ap.add_argument("--max-timeouts", type=int, default=5, help="timeouts in a row before reconnecting")
    ap.add_argument("--retry-s", type=float, default=0.5, help="pause between connection attempts")
    ap.add_argument("--give-up-s", type=float, default=0.0, help="exit 1 if no link for this long (0: never)")
    ap.add_argument(
        "--max-rate-hz", type=float, default=1000.0,
        help="cap the round-trip rate (0: as fast as the link; the emulator allows ~5 kHz, which would "
        "only flood the bus and the 2-core machine: the controller runs at 1 kHz)",
    )
    ap.add_argument("--hand-model", choices=MODEL_CHOICES, default="auto",
                    help="for a hand whose GET_INFO does not give its limits (auto: the hand's own)")
    ap.add_argument("--max-ticks", type=int, default=None,
                    help="closure limit, ticks: narrows the hand's own range (default: the hand's)")
    ap.add_argument("--warn-current-ma", type=float, default=350.0, help="warning level (paper: 350 mA)")
    ap.add_argument("--hard-current-ma", type=float, default=500.0, help="never close further above this")
    ap.add_argument("--firmware-current-limit-ma", type=float, default=None,
                    help="the hand's own current limit, if it does not report it (default: the model's)")
    ap.add_argument("--overcurrent-backoff-ticks", type=int, default=200)
    ap.add_argument("--max-duty", type=float, default=0.3,
                    help="the share of a core the loop may take (0 = no cap): a machine too slow for the rate "
                         "runs fewer round trips (reported) rather than starving every normal process")
    ap.add_argument("--command-timeout-ms", type=float, default=200.0, help="hold when no fresh command")
    ap.add_argument("--on-estop", choices=STOP_MODES, default="hold")
    ap.add_argument("--on-shutdown", choices=STOP_MODES, default="open")
    ap.add_argument("--shutdown-timeout-s", type=float, default=1.5, help="time allowed to open on shutdown")
    ap.add_argument("--open-tolerance-ticks", type=int, default=300, help="counts as open on shutdown")
    return ap


def main(argv: list[str] | None = None, bus: Bus | None = None) -> int:
    """Run the node; bus: the bus to use (a recorded log's, a test's), else one on --lcm-url."""
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, args.name)
    problems = settings_problems(args)
    if problems:
        for p in problems:
            print(f"{args.name}: {p}", file=sys.stderr)
        return 2
    stop = StopFlag().install()
    if bus is None:
        try:
            bus = Bus(args.lcm_url, name=args.name, safety_priority=SAFETY_RX_PRIORITY)
        except BusError as exc:
            print(f"{args.name}: {exc}", file=sys.stderr)
            return 2
    hb = Heartbeat(bus, args.name)
    hb.set(HB.STARTING, f"opening {args.port}")
    driver = HandDriver(args, bus, hb, stop)
    try:
        rc = driver.run()
    except HandConfigError as exc:
        log.error("%s; the motor was not activated", exc)
        hb.send()
        return 2
    log.info("stopped: %s", ", ".join(f"{k}={v}" for k, v in hb.counters.items()))
    return rc


if __name__ == "__main__":
    sys.exit(main())
