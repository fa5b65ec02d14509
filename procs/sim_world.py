"""Simulated world: owns the physics and stands behind the hardware interfaces.

The SoftHand plant answers the real qbrobotics protocol on a pseudo-terminal (the hand driver's
port); the object sits in the operator's hand until the robot hand arrives; the arm's motion comes
from the emulated UR controller (SIM_ARM); the fingertip contact states go out on SIM_CONTACT for
the simulated TacTip sources, marker poses on SIM_MARKERS for the simulated camera, and ground
truth on SIM_OBJECT / SIM_EVENT for scoring. One thread: select on the pty and the bus until the
next 1 kHz physics step.
"""

from __future__ import annotations

import logging
import sys

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import Bus, BusError
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging
from gentlegrasp.sim.model import MODELS
from gentlegrasp.sim.objects import ObjectSpecError, load_objects, object_by_id
from gentlegrasp.sim.softhand_emulator import add_firmware_args
from gentlegrasp.sim.world_node import run_world

log = logging.getLogger("sim_world")
HB = msgs.heartbeat_t
S = msgs.handover_status_t


def main(argv: list[str] | None = None, bus: Bus | None = None) -> int:
    """Run the world; bus: the bus to use (a test's), else one on --lcm-url."""
    ap = base_parser(__doc__, "sim_world")
    ap.add_argument("--pty-link", required=True, help="symlink for the SoftHand pty (the driver's --port)")
    ap.add_argument("--object", type=int, default=20, help="object ID (gentlegrasp/data/objects.toml)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", choices=sorted(MODELS), default="ideal",
                    help="simulation model (gentlegrasp.sim.model); calibrated also delays SIM_CONTACT by the "
                         "cameras' exposure latency")
    ap.add_argument("--rate", type=float, default=1000.0, help="physics step rate, Hz")
    ap.add_argument("--contact-rate", type=float, default=100.0,
                    help="SIM_CONTACT rate, Hz (the 30 Hz cameras see a contact at most 10 ms old)")
    ap.add_argument("--markers-rate", type=float, default=60.0, help="SIM_MARKERS rate, Hz")
    ap.add_argument("--object-rate", type=float, default=50.0, help="SIM_OBJECT rate, Hz")
    ap.add_argument("--max-duty", type=float, default=0.45,
                    help="share of wall time the world may compute (0..1): a machine too slow for real time "
                         "runs the physics slower than the clock (reported) instead of taking a whole core")
    add_firmware_args(ap)
    ap.add_argument("--next-trial-s", type=float, default=2.0,
                    help="after a handover ends, offer the next object this much later (0 = never)")
    args = ap.parse_args(argv)
    setup_logging(args.log_level, args.name)
    stop = StopFlag().install()
    try:
        specs = load_objects()
        spec = object_by_id(args.object, specs)
    except (ObjectSpecError, KeyError, ValueError) as exc:
        print(f"sim_world: {exc}", file=sys.stderr)
        return 2
    if bus is None:
        try:
            bus = Bus(args.lcm_url, name=args.name)
        except BusError as exc:
            print(exc, file=sys.stderr)
            return 2
    hb = Heartbeat(bus, args.name)
    return run_world(bus, args, spec, hb, stop)


if __name__ == "__main__":
    sys.exit(main())
