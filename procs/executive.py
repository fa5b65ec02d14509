"""UR5 executive: runs the handover state machine (gentlegrasp.handover.executive) against a UR controller with ur_rtde.

The same code drives the emulated controller in simulation (127.0.0.1) and a real UR5 or UR5e (its address
from the profile). ESTOP is handled in the main loop's bus wait, so the arm is stopped within one bus wakeup;
with --priority that thread is real-time (ur_rtde's threads and LCM's for the busy groups stay on normal
scheduling; the ESTOP's group has a real-time receive thread of its own), so the wakeup does not wait
behind the rest of the machine.

Against the controller as it is: an async move counts as done only once seen started and then ended
(gentlegrasp.handover.executive.AsyncMotion); the control program and the safety mode are checked every tick; the
TCP is set from --tcp and home is solved by the controller's own inverse kinematics; the RTDE watchdog
(on by default) stops the arm when this process dies or hangs, which nothing else on the controller does.
"""

from __future__ import annotations

import logging
import select
import sys
import time

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import SAFETY_RX_PRIORITY, Bus, BusError, Latest, now_utime
from gentlegrasp.comms.channels import (
    ARM_STATE,
    ESTOP,
    GRASP_REQUEST,
    GRASP_STATE,
    HAND_STATE,
    HANDOVER_STATUS,
    HANDOVER_TARGET,
)
from gentlegrasp.comms.estop import EstopLatch
from gentlegrasp.handover.executive import AsyncMotion, Executive, ExecutiveConfig, Grasp, Inputs, Move, MoveJ, Stop
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, set_timer_slack, setup_logging, thread_fifo

log = logging.getLogger("executive")
HB = msgs.heartbeat_t
S = msgs.handover_status_t
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}  # RTDE safety_mode
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}  # RTDE robot_mode


class LocalControl(RuntimeError):
    """An e-Series (PolyScope 5.6+) in Local Control: it runs no program sent over the network."""


def local_control_message(host: str) -> str:
    return (f"the UR controller at {host} is in Local Control, and PolyScope 5.6+ runs no program sent over the "
            "network then: on the teach pendant enable Settings > System > Remote Control, then switch the "
            "Local/Remote Control icon at the top right of the header to Remote Control")


def arm_identity(host: str) -> str:
    """The arm model and software as the controller reports them (dashboard), e.g. 'UR5e (PolyScope
    5.11.0.108249)'; raises LocalControl for an e-Series in Local Control, RuntimeError if unreachable."""
    import dashboard_client

    db = dashboard_client.DashboardClient(host)
    db.connect()
    try:
        version = db.polyscopeVersion().strip()  # d.d.d.d
        size = db.getRobotModel().strip()  # UR3/UR5/UR10/UR16...: the dashboard names the size only
        try:
            major, minor = (int(v) for v in version.split(".")[:2])
        except ValueError:
            raise RuntimeError(f"unexpected PolyscopeVersion reply {version!r}") from None
        if major == 5 and minor > 5 and not db.isInRemoteControl():
            raise LocalControl(local_control_message(host))
    finally:
        db.disconnect()
    if not size.startswith("UR"):
        size = f"unknown model (dashboard: {size!r})"
    model = f"{size}e" if major >= 5 and size in ("UR3", "UR5", "UR10", "UR16") else size
    return f"{model} ({'e-Series' if major >= 5 else 'CB3'}, PolyScope {version})"


def connect(host: str, stop: StopFlag, hb: Heartbeat, timeout_s: float, receive_hz: float):
    """Connect ur_rtde receive + control interfaces, retrying until timeout; clear error otherwise.
    Returns (receive, control, what the controller says it is)."""
    import rtde_control
    import rtde_receive

    end = time.monotonic() + timeout_s
    last = ""
    while not stop and time.monotonic() < end:
        try:
            identity = arm_identity(host)
            rcv = rtde_receive.RTDEReceiveInterface(host, receive_hz)
            ctl = rtde_control.RTDEControlInterface(host)
            return rcv, ctl, identity
        except RuntimeError as exc:
            last = str(exc)
            if isinstance(exc, LocalControl) or "remote control" in last.lower():  # ur_rtde's own check
                last = local_control_message(host)
            hb.set(HB.FAULT if "Local Control" in last else HB.STARTING, f"waiting for UR controller at {host}: {last}")
            hb.poll()
            stop.wait(0.5)
    raise SystemExit(f"executive: cannot connect to a UR controller at {host}: {last or 'stopped'}")


def parse_tcp(text: str) -> list[float] | None:
    """--tcp: x,y,z,rx,ry,rz of the TCP in the flange frame (m, rad), or '' to keep the controller's."""
    if not text.strip():
        return None
    try:
        tcp = [float(v) for v in text.split(",")]
    except ValueError:
        tcp = []
    if len(tcp) != 6 or not all(np.isfinite(tcp)) or np.linalg.norm(tcp[:3]) > 1.0:
        raise ValueError(f"--tcp (profile var tcp) must be 6 numbers x,y,z,rx,ry,rz (m, rad; under 1 m from the "
                         f"flange) or empty, got {text!r}")
    return tcp


def setup_program(ctl, tcp: list[float] | None, watchdog_hz: float) -> str:  # noqa: ANN001
    """Set what a control program forgets when it ends: the TCP (set_tcp) and the RTDE watchdog.
    '' when done, else why not (no move may then be made: the TCP poses would be off)."""
    try:
        if tcp is not None:
            if not ctl.setTcp(tcp):
                return "arm: the controller did not take the TCP (setTcp refused)"
            got = ctl.getTCPOffset()
            if len(got) != 6 or not np.allclose(got, tcp, atol=1e-6):
                return f"arm: the controller's TCP reads {np.round(got, 4).tolist()}, not the configured {tcp}"
        log.info("TCP %s (%s)", np.round(ctl.getTCPOffset(), 4).tolist(),
                 "set from --tcp" if tcp is not None else "the controller's own: --tcp not given")
    except RuntimeError as exc:
        return f"arm: cannot set the TCP: {exc}"
    watchdog(ctl, watchdog_hz)
    return ""


def main(argv: list[str] | None = None) -> int:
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
    ap.add_argument("--timer-slack-us", type=float, default=1000.0,
                    help="timer slack for this process's threads, ur_rtde's included (0 = the kernel's default): "
                    "its receive threads poll the socket, and 1 ms lets the kernel coalesce those wake-ups")
    ap.add_argument("--priority", type=int, default=0,
                    help="SCHED_FIFO priority for the main thread (the ESTOP, the state machine, the RTDE "
                    "commands) alone: ur_rtde's threads stay on normal scheduling; 0 = normal scheduling")
    args = ap.parse_args(argv)
    setup_logging(args.log_level, args.name)
    try:
        tcp = parse_tcp(args.tcp)
    except ValueError as exc:
        print(f"executive: {exc}", file=sys.stderr)
        return 2
    if args.timer_slack_us > 0:  # before ur_rtde starts its threads, which inherit it
        set_timer_slack(int(args.timer_slack_us * 1000))
    stop = StopFlag().install()
    try:
        bus = Bus(args.lcm_url, name=args.name, safety_priority=SAFETY_RX_PRIORITY)
    except BusError as exc:
        print(exc, file=sys.stderr)
        return 2
    hb = Heartbeat(bus, args.name)
    latest = Latest(bus)
    latest.track(HANDOVER_TARGET, msgs.handover_target_t).track(GRASP_STATE, msgs.grasp_state_t)
    latest.track(HAND_STATE, msgs.hand_state_t)
    latch = EstopLatch()
    released = [time.monotonic()]  # when the ESTOP was last released (the next handover waits after it)
    arm: dict = {"ctl": None}  # the RTDE control interface, once connected

    def on_estop(m: msgs.estop_t, _c: str, recv: int) -> None:
        if not latch.update(m):
            return  # the supervisor's repeat of what this process knows
        if latch.engaged:
            if arm["ctl"] is None:
                log.warning("ESTOP from %s: %s (engaged before the arm was connected)", m.source, m.reason)
                return
            sent = now_utime()
            arm_stop(arm["ctl"], 10.0)  # stop at once, in this thread: no wait for the next tick
            log.warning("ESTOP from %s: %s; arm stop sent %.1f ms after the ESTOP's utime (its handler "
                        "ran at %.1f ms; stopL returned after %.1f ms more)", m.source, m.reason,
                        (sent - m.utime) / 1e3, (recv - m.utime) / 1e3, (now_utime() - sent) / 1e3)
        else:
            released[0] = time.monotonic()
            log.warning("ESTOP released by %s; the next handover waits %.1f s", m.source, args.estop_rearm_s)

    # Before connecting: an ESTOP engaged while this process was down is repeated by the supervisor,
    # and its repeats wait in the queue to be handled before the first handover step.
    bus.subscribe(ESTOP, msgs.estop_t, on_estop, queue=200)
    rcv, ctl, identity = connect(args.robot_host, stop, hb, args.connect_timeout, args.receive_hz)
    arm["ctl"] = ctl
    log.info("UR controller at %s: %s", args.robot_host, identity)
    log.info("scheduling: %s", thread_fifo(args.priority))  # after connect: ur_rtde's threads stay normal
    log.info("ESTOP: %s", bus.safety_note)
    setup = {"error": ""}  # why the program could not be set up ("" = TCP and watchdog set)

    def resetup() -> None:
        setup["error"] = setup_program(ctl, tcp, args.rtde_watchdog_hz)
        if setup["error"]:
            log.error("%s: no handover moves until it is set", setup["error"])

    resetup()
    if args.rtde_watchdog_hz <= 0:
        log.warning("RTDE watchdog off: the arm keeps moving if this process dies")
    hb.set(HB.OK, f"connected to {args.robot_host}: {identity}")
    trial = 1
    exe = Executive(ExecutiveConfig(), trial=trial)
    period = 1.0 / args.rate
    next_status = 0
    last_phase = -1
    ended_at = 0.0  # when the current handover ended (monotonic s), 0 while it runs
    motion: AsyncMotion | None = None  # the async move in progress
    grasp_mode: int | None = None
    while not stop:
        wait_period(bus, time.monotonic() + period)
        if args.rtde_watchdog_hz > 0 and ctl.isConnected():
            try:
                ctl.kickWatchdog()
            except RuntimeError:
                pass
        now = now_utime()
        x = Inputs(now=now)
        try:
            lost = rtde_lost(rcv, ctl, resetup)
            if lost:
                raise RuntimeError(lost)
            x.tcp_pose = np.asarray(rcv.getActualTCPPose())
            x.q = np.asarray(rcv.getActualQ())
            x.arm_utime = now
            x.arm_fault = arm_fault(rcv)
            x.program_running = ctl.isProgramRunning()
            if motion is not None:
                st = ctl.getAsyncOperationProgressEx()
                motion.update(st.operationId(), st.isAsyncOperationRunning())
                x.motion_started, x.motion_done = motion.started, motion.done
                if motion.done:
                    motion = None
            publish_arm(bus, rcv, now, x)
        except RuntimeError as exc:
            x.arm_fault = f"RTDE error: {exc}"
        live_fault = x.arm_fault  # what the next handover waits on (the operator clears it)
        if setup["error"] and not x.arm_fault:
            x.arm_fault = setup["error"]
        tgt, _ = latest.get(HANDOVER_TARGET)
        if tgt is not None:
            x.target_bd = np.asarray(tgt.bd_base)
            x.target_valid, x.target_quality, x.target_utime = tgt.valid, tgt.quality, tgt.utime
        gs, grecv = latest.get(GRASP_STATE)
        if gs is not None:
            x.contact, x.stable, x.settle_time_s = bool(gs.epsilon), gs.stable, gs.settle_time_s
            x.grasp_utime, x.grasp_mode = grecv, int(gs.mode)
        hs, _ = latest.get(HAND_STATE)
        if hs is not None:
            x.hand_position, x.current_ma = float(hs.position[0]), int(hs.current_ma[0])
        x.estop = latch.engaged
        actions = exe.step(x)
        while actions:
            act = actions.pop(0)
            if isinstance(act, (Move, MoveJ)):
                motion, why = start_move(ctl, act, x.q)
                if motion is None:  # abort: carry out what the abort asks for (stop the arm, hold the hand)
                    actions = exe.step(Inputs(now=now, arm_fault=why, tcp_pose=x.tcp_pose, arm_utime=now))
            elif isinstance(act, Stop):
                arm_stop(ctl, args.stop_decel)
                motion = None
                log.warning("arm stopped: %s", act.reason)
            elif isinstance(act, Grasp):
                grasp_mode = act.mode
                publish_request(bus, now, grasp_mode, args.name)
        if exe.phase != last_phase or now >= next_status:
            # Stateless: the wanted grasp mode is repeated, so a restarted controller picks it up at once.
            if grasp_mode is not None:
                publish_request(bus, now, grasp_mode, args.name)
            if exe.phase == S.ABORTED and last_phase != S.ABORTED:
                log.warning("handover aborted: %s", exe.detail)
            elif exe.phase != last_phase:
                log.info("phase %s: %s", exe.status(now).phase_name, exe.detail)
            last_phase = exe.phase
            next_status = now + 100_000
            bus.publish(HANDOVER_STATUS, exe.status(now))
        clear_s = time.monotonic() - released[0]
        if exe.phase in (msgs.handover_status_t.DONE, msgs.handover_status_t.ABORTED):
            ended_at = ended_at or time.monotonic()
        else:
            ended_at = 0.0
        if next_trial_due(exe.phase, trial, args.trials, latch.engaged, live_fault,
                          clear_s=clear_s, rearm_s=args.estop_rearm_s,
                          since_end_s=time.monotonic() - ended_at, gap_s=args.trial_gap_s):
            trial += 1
            exe = Executive(ExecutiveConfig(), trial=trial)
            grasp_mode = None
            motion = None
            restart_program(ctl, rcv)
            resetup()  # a new program forgets the TCP and the watchdog
        hb.counters["trial"] = trial
        hb.counters["phase"] = exe.phase
        hb.poll(now)
    arm_stop(ctl, args.stop_decel)
    try:
        if ctl.isConnected():
            ctl.stopScript()
    except RuntimeError:
        pass
    return 0


def start_move(ctl, act: Move | MoveJ, q_now) -> tuple[AsyncMotion | None, str]:  # noqa: ANN001
    """Send one async move; (its tracker, '') if the controller took it, else (None, why not).
    A joint move's joints come from the controller's inverse kinematics (its kinematics, its active TCP),
    nearest the present joints."""
    try:
        if not ctl.isConnected():  # a command on a lost link blocks in ur_rtde for good
            raise RuntimeError("RTDE lost")
        st = ctl.getAsyncOperationProgressEx()
        track = AsyncMotion(st.operationId(), st.isAsyncOperationRunning())
        if isinstance(act, Move):
            ok = ctl.moveL(list(act.pose), act.speed, act.accel, True)
        else:
            q = ctl.getInverseKinematics(list(act.pose), list(q_now) if q_now is not None else [])
            if len(q) != 6:  # a runtime error in the control script: the program has stopped
                return None, (f"the controller has no inverse kinematics for {np.round(act.pose, 3).tolist()} "
                              "with its TCP (no move made)")
            ok = ctl.moveJ(list(q), act.speed, act.accel, True)
    except RuntimeError as exc:  # the controller is gone (RTDE lost): no move was made
        return None, f"move failed: {exc}"
    return (track, "") if ok else (None, "move refused by the controller")


def arm_fault(rcv) -> str:  # noqa: ANN001
    """'' while the robot runs normally, else its safety or robot mode (what stops it)."""
    if rcv.isProtectiveStopped():
        return "protective stop"
    if rcv.isEmergencyStopped():
        return "emergency stop"
    safety = int(rcv.getSafetyMode())
    if safety not in (1, 2):  # NORMAL, REDUCED
        return f"safety mode {SAFETY_MODES.get(safety, safety)}"
    robot = int(rcv.getRobotMode())
    if robot != 7:
        return f"robot mode {ROBOT_MODES.get(robot, robot)} (not RUNNING: power on and release the brakes)"
    return ""


def arm_stop(ctl, decel: float) -> None:  # noqa: ANN001
    """stopL, never raising: with the controller unreachable there is nothing more this process can do
    (the RTDE watchdog, when armed, stops the program once this process stops kicking it)."""
    try:
        if not ctl.isConnected():  # ur_rtde would block (holding the GIL) trying to reconnect
            log.error("cannot stop the arm: RTDE connection lost")
            return
        ctl.stopL(decel, False)
    except RuntimeError as exc:
        log.error("cannot stop the arm: %s", exc)


def rtde_lost(rcv, ctl, on_reconnect=None) -> str:  # noqa: ANN001
    """'' when both RTDE interfaces are connected, reconnecting them if not (that fails fast while the
    controller is away), else why not. Commands are only sent on a connected link: ur_rtde blocks for good,
    holding the GIL (no heartbeat, no ESTOP), when a command finds its connection gone. on_reconnect runs
    after the control interface reconnected (its program may be a new one)."""
    try:
        if not rcv.isConnected():
            rcv.reconnect()
        if not ctl.isConnected():
            ctl.reconnect()
            log.info("RTDE control interface reconnected")
            if on_reconnect is not None:
                on_reconnect()
    except RuntimeError as exc:
        return f"RTDE lost: {exc}"
    return "" if rcv.isConnected() and ctl.isConnected() else "RTDE lost"


def watchdog(ctl, hz: float) -> None:  # noqa: ANN001
    """Arm the control script's watchdog (so a dead or hung executive stops the arm); 0 = off."""
    if hz <= 0 or not ctl.isConnected():
        return
    try:
        ctl.setWatchdog(hz)
        ctl.kickWatchdog()
    except RuntimeError as exc:
        log.error("cannot set the RTDE watchdog: %s", exc)


def restart_program(ctl, rcv) -> None:  # noqa: ANN001
    """Before a new handover: if the control script stopped (a refused move, a program fault, an RTDE
    reconnect), upload it again; a protective or emergency stop is left for the operator to clear (the
    next handover then aborts with that reason)."""
    try:
        if not ctl.isConnected():
            ctl.reconnect()
        if ctl.isProgramRunning() or rcv.isProtectiveStopped() or rcv.isEmergencyStopped():
            return
        if ctl.reuploadScript():  # returns once sent: the controller starts the program at its next cycles
            end = time.monotonic() + 2.0
            while not ctl.isProgramRunning() and time.monotonic() < end:
                time.sleep(0.01)
            log.info("control script uploaded again for the next handover")
    except RuntimeError as exc:
        log.error("cannot restart the control script: %s", exc)


def wait_period(bus: Bus, t_end: float) -> None:
    """Serve the bus until t_end (an ESTOP is acted on as it arrives), then take whatever is already
    waiting, even when the loop is late: after a stall (a loaded machine) the newest GRASP_STATE must be
    seen before its age is judged, or a live controller is taken for a silent one."""
    safety = bus.safety_filenos()
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            break
        if not safety:  # nothing of the safety group subscribed: just wait
            time.sleep(left)
            break
        # Woken by an ESTOP alone: the 1 kHz hand loop and the rest wait in their sockets until the end
        # of the period, so the executive does not wake for each of them.
        ready, _, _ = select.select(safety, [], [], left)
        if ready:
            bus.drain(limit=1_000_000)
    # All of it: after a stall of 0.5 s the sockets hold more datagrams than drain()'s default limit of
    # 1,000, and the newest GRASP_STATE must be read before its age is judged.
    bus.drain(limit=1_000_000)


def next_trial_due(phase: int, trial: int, trials: int, estop_engaged: bool, arm_fault: str = "",
                   clear_s: float = float("inf"), rearm_s: float = 0.0, since_end_s: float = float("inf"),
                   gap_s: float = 0.0) -> bool:
    """Start the next handover after one ended, but never while the ESTOP is engaged or the arm is faulted
    (protective stop, RTDE lost): every step would abort at once and use up the remaining trials. After an
    ESTOP release (clear_s ago) the next handover waits rearm_s: a pulsed or bouncing ESTOP starts nothing.
    It also waits gap_s after the last one ended (since_end_s ago): the next person needs time to come."""
    ended = phase in (msgs.handover_status_t.DONE, msgs.handover_status_t.ABORTED)
    return (ended and trial < trials and not estop_engaged and not arm_fault and clear_s >= rearm_s
            and since_end_s >= gap_s)


def publish_request(bus: Bus, now: int, mode: int, source: str) -> None:
    req = msgs.grasp_request_t()
    req.utime, req.mode, req.source = now, mode, source
    bus.publish(GRASP_REQUEST, req)


def publish_arm(bus: Bus, rcv, now: int, x: Inputs) -> None:
    m = msgs.arm_state_t()
    m.utime = now
    m.tcp_pose = list(x.tcp_pose)
    m.q = list(x.q) if x.q is not None else [0.0] * 6
    m.tcp_speed = list(rcv.getActualTCPSpeed())
    m.protective_stop = x.arm_fault == "protective stop"
    m.emergency_stop = x.arm_fault == "emergency stop"
    m.connected = True
    m.robot_mode = int(rcv.getRobotMode())
    m.safety_mode = int(rcv.getSafetyMode())
    m.runtime_state = int(rcv.getRuntimeState())
    bus.publish(ARM_STATE, m)


if __name__ == "__main__":
    sys.exit(main())
