"""The emulator's command line: ``python -m gentlegrasp.sim.ur_emulator`` (see the package docstring)."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from typing import Any

from gentlegrasp.arm import ur5
from gentlegrasp.node.runtime import StopFlag, base_parser, setup_logging
from gentlegrasp.sim.ur.controller import CONTROLLERS, Controller
from gentlegrasp.sim.ur.server import RTDEConn, Server, check_bind_address

log = logging.getLogger("ur_emulator")


def _floats(n: int) -> Callable[[str], list[float]]:
    def parse(text: str) -> list[float]:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x]
        if len(vals) != n:
            raise ValueError(f"expected {n} comma-separated numbers, got {len(vals)}")
        return vals

    parse.__name__ = f"{n} comma-separated numbers"
    return parse


def build_parser() -> Any:
    ap = base_parser("Emulated UR5 / UR5e controller (dashboard, RTDE, script ports) for the real ur_rtde",
                     "ur_emulator")
    ap.add_argument("--model", choices=sorted(CONTROLLERS), default="UR5",
                    help="UR5: a CB3 (PolyScope 3.15, 125 Hz, UR5 kinematics); UR5e: an e-Series (PolyScope 5.11, "
                    "500 Hz, UR5e kinematics, Local/Remote Control)")
    ap.add_argument("--remote-control", choices=("on", "off"), default="on",
                    help="e-Series only: off = Local Control, as set on the pendant: 'is in remote control' says "
                    "false and programs sent to the script port are not run ('sim remote control on|off' switches)")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (127.x.x.x only by default)")
    ap.add_argument("--allow-non-loopback", action="store_true",
                    help="allow binding a non-loopback address (serves a real network: only on purpose)")
    ap.add_argument("--dashboard-port", type=int, default=29999)
    ap.add_argument("--rtde-port", type=int, default=30004)
    ap.add_argument("--script-port", type=int, default=30003)
    ap.add_argument("--publish-sim", action="store_true", help="publish SIM_ARM (sim_arm_t) at 125 Hz")
    ap.add_argument("--sim-rate", type=float, default=125.0, help="SIM_ARM rate, Hz (divides the cycle rate)")
    ap.add_argument("--cycle-hz", type=float, default=None,
                    help="control cycle and fastest RTDE rate, Hz (default: the model's, 125 for the CB3 and 500 for "
                    "the e-Series)")
    ap.add_argument("--async-start-delay", type=float, default=None,
                    help="seconds from an async move's 'done' to the first line of the script's move thread, which "
                    "writes the progress register and starts the motion (default: one control cycle)")
    ap.add_argument("--ignore-estop", action="store_true",
                    help="do not act on LCM ESTOP, as a real UR controller (which hears no LCM): only the "
                    "client's stopL over RTDE stops the arm (to test and measure that path)")
    ap.add_argument("--no-lcm", action="store_true",
                    help="no LCM at all (no ESTOP, no heartbeat, no SIM_ARM)")
    ap.add_argument("--home-q", type=_floats(6), default=list(ur5.HOME_Q), help="start joints, rad")
    ap.add_argument("--tcp", type=_floats(6), default=[0.0] * 6,
                    help="the installation's TCP offset x,y,z,rx,ry,rz in the flange frame: active when a program "
                    "starts (set_tcp changes it for that program)")
    ap.add_argument("--workspace", type=_floats(6), default=[-0.95, -0.95, -0.10, 0.95, 0.95, 1.00],
                    help="safety box xmin,ymin,zmin,xmax,ymax,zmax (base frame, m); outside: protective stop")
    ap.add_argument("--stop-decel", type=float, default=3.0,
                    help="deceleration of a program stop / stopScript, m/s^2 or rad/s^2")
    ap.add_argument("--hard-decel", type=float, default=8.0,
                    help="deceleration of a protective or emergency stop, m/s^2 or rad/s^2")
    ap.add_argument("--unlock-delay", type=float, default=5.0,
                    help="seconds after a protective stop before 'unlock protective stop' is accepted "
                    "(PolyScope: 5)")
    return ap


def _sim_arm_msg(ctl: Controller) -> Any:
    import gentlegrasp_msgs as msgs
    from gentlegrasp.comms.bus import now_utime

    m = msgs.sim_arm_t()
    m.utime = now_utime()
    m.tcp_pose = ctl.arm.pose.tolist()
    m.tcp_speed = ctl.arm.tcp_speed.tolist()
    m.tcp_accel = ctl.arm.tcp_accel.tolist()
    m.q = ctl.arm.q.tolist()
    m.protective_stop = bool(ctl.safety.stopped)
    return m


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, args.name)
    try:
        check_bind_address(args.host, args.allow_non_loopback)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    if args.remote_control == "off" and not CONTROLLERS[args.model].has_remote_control:
        log.error("--remote-control off needs an e-Series controller (--model UR5e): a CB3 has no Local/Remote "
                  "Control")
        return 2
    stop = StopFlag().install()
    ctl = Controller(args)
    bus = hb = None
    if not args.no_lcm:
        import gentlegrasp_msgs as msgs
        from gentlegrasp.comms.bus import Bus, BusError
        from gentlegrasp.comms.channels import ESTOP, SIM_ARM
        from gentlegrasp.comms.estop import EstopLatch
        from gentlegrasp.node.runtime import Heartbeat

        try:
            bus = Bus(args.lcm_url, name=args.name)
        except BusError as exc:
            log.error("%s", exc)
            return 2

        latch = EstopLatch()

        def on_estop(msg: Any, _ch: str, _recv: int) -> None:
            if latch.update(msg):  # news, not the supervisor's repeat of an engagement
                ctl.emergency_stop(latch.engaged, f"ESTOP from {msg.source or '?'}: {msg.reason}")

        if not args.ignore_estop:
            bus.subscribe(ESTOP, msgs.estop_t, on_estop)
        hb = Heartbeat(bus, args.name)
    try:
        server = Server(args, ctl, bus)
    except OSError as exc:
        log.error("cannot listen on %s (ports %d/%d/%d): %s", args.host, args.dashboard_port,
                  args.rtde_port, args.script_port, exc.strerror or exc)
        if hb is not None:
            hb.set(msgs.heartbeat_t.FAULT, f"cannot listen on {args.host}: {exc.strerror or exc}")
        return 2
    log.info("%s emulator (%s) on %s: dashboard %d, RTDE %d, script %d%s%s", args.model, ctl.model.polyscope,
             args.host, args.dashboard_port, args.rtde_port, args.script_port,
             ", publishing SIM_ARM" if args.publish_sim else "", ", Local Control" if ctl.local_control else "")
    sim_every = max(1, round(1.0 / ctl.dt / max(1.0, args.sim_rate)))

    def on_tick(ticks: int) -> None:
        if bus is None:
            return
        if args.publish_sim and ticks % sim_every == 0:
            bus.publish(SIM_ARM, _sim_arm_msg(ctl))
            server.sim_published += 1
        if ticks % 50 == 0 and hb is not None:
            rtde = [c for c in server.conns if isinstance(c, RTDEConn)]
            hb.counters.update(
                ticks=ticks, late_ticks=server.late_ticks, rtde_clients=len(rtde),
                rtde_packages=sum(c.sent for c in rtde), commands=ctl.vm.commands,
                runtime_state=ctl.runtime_state, safety_mode=ctl.safety.mode,
                sim_arm=server.sim_published,
            )
            state = msgs.heartbeat_t.DEGRADED if ctl.safety.stopped else msgs.heartbeat_t.OK
            detail = f"{ctl.safety_name()} {ctl.safety.reason}".strip() if ctl.safety.stopped else (
                f"program {ctl.vm.name}" if ctl.vm.running else "no program")
            if hb.state != state or hb.detail != detail:
                hb.set(state, detail)
            hb.poll()

    if hb is not None:
        hb.set(msgs.heartbeat_t.OK, "no program")
    try:
        server.run(stop, on_tick)
    finally:
        if hb is not None:
            hb.set(msgs.heartbeat_t.STOPPING, "stopping")
        server.close()
        if bus is not None:
            bus.close()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
