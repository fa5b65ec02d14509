"""The executive node: the handover state machine (gentlegrasp.handover.executive) against a UR controller.

The same code drives the emulated controller in simulation and a real UR5 or UR5e. ESTOP is handled in
the loop's bus wait, so the arm is stopped within one bus wakeup of it (the ESTOP's group has a real-time
receive thread of its own when the process asks for one). Each tick: kick the RTDE watchdog, read the
arm (pose, joints, faults, the program, the async move in progress), take the newest HANDOVER_TARGET,
GRASP_STATE and HAND_STATE, step the state machine and carry out its actions (moves, stops, grasp
requests); HANDOVER_STATUS and the wanted grasp mode go out every 0.1 s and on every phase change. A new
handover starts after one ended only when nothing stands in its way (next_trial_due). The node takes its
bus, its heartbeat and the controller's ur_rtde interfaces.
"""

from __future__ import annotations

import logging
import math
import select
import time
from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.arm.rtde_client import (
    AsyncMotion,
    arm_fault,
    arm_stop,
    restart_program,
    rtde_lost,
    setup_program,
)
from gentlegrasp.comms.bus import Latest, now_utime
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
from gentlegrasp.grasp.control import HOLD_FOR_DATA
from gentlegrasp.node.runtime import Heartbeat, RateKeeper, StopFlag

from .executive import Executive, ExecutiveConfig, Grasp, Inputs, Move, MoveJ, Stop

log = logging.getLogger("executive")
HB = msgs.heartbeat_t
S = msgs.handover_status_t


class ExecutiveNode:
    """One executive on one bus. args: its settings, the process's parsed command line
    (procs.executive.build_parser); tcp: the parsed --tcp."""

    def __init__(self, bus: Any, args: Any, tcp: list[float] | None, hb: Heartbeat, stop: StopFlag) -> None:
        self.bus, self.args, self.tcp, self.hb, self.stop = bus, args, tcp, hb, stop
        self.latest = Latest(bus)
        # The hand loop's two channels come at 1 kHz and are read at the executive's rate: decoded when read.
        self.latest.track(HANDOVER_TARGET, msgs.handover_target_t).track(GRASP_STATE, msgs.grasp_state_t, lazy=True)
        self.latest.track(HAND_STATE, msgs.hand_state_t, lazy=True)
        self.latch = EstopLatch()
        self.released = time.monotonic()  # when the ESTOP was last released (the next handover waits after it)
        self.ctl: Any = None  # the RTDE control interface, once connected
        self.rcv: Any = None
        self.identity = ""  # what the controller says it is, once connected
        self.setup_error = ""  # why the program could not be set up ("" = TCP and watchdog set)
        # Before connecting: an ESTOP engaged while this process was down is repeated by the supervisor,
        # and its repeats wait in the queue to be handled before the first handover step.
        bus.subscribe(ESTOP, msgs.estop_t, self._on_estop, queue=200)

    def _on_estop(self, m: msgs.estop_t, _c: str, recv: int) -> None:
        if not self.latch.update(m):
            return  # the supervisor's repeat of what this process knows
        if self.latch.engaged:
            if self.ctl is None:
                log.warning("ESTOP from %s: %s (engaged before the arm was connected)", m.source, m.reason)
                return
            sent = now_utime()
            arm_stop(self.ctl, 10.0)  # stop at once, in this thread: no wait for the next tick
            log.warning("ESTOP from %s: %s; arm stop sent %.1f ms after the ESTOP's utime (its handler "
                        "ran at %.1f ms; stopL returned after %.1f ms more)", m.source, m.reason,
                        (sent - m.utime) / 1e3, (recv - m.utime) / 1e3, (now_utime() - sent) / 1e3)
        else:
            self.released = time.monotonic()
            log.warning("ESTOP released by %s; the next handover waits %.1f s", m.source, self.args.estop_rearm_s)

    def attach(self, rcv: Any, ctl: Any, identity: str) -> None:
        """The connected controller's receive and control interfaces."""
        self.rcv, self.ctl = rcv, ctl
        log.info("UR controller at %s: %s", self.args.robot_host, identity)
        self.identity = identity

    def _resetup(self) -> None:
        self.setup_error = setup_program(self.ctl, self.tcp, self.args.rtde_watchdog_hz)
        if self.setup_error:
            log.error("%s: no handover moves until it is set", self.setup_error)

    def run(self) -> int:
        """Handovers until stopped; the arm is stopped and the control script ended on the way out."""
        args, bus, hb, stop, latest, latch = self.args, self.bus, self.hb, self.stop, self.latest, self.latch
        rcv, ctl = self.rcv, self.ctl
        log.info("ESTOP: %s", bus.safety_note)
        self._resetup()
        if args.rtde_watchdog_hz <= 0:
            log.warning("RTDE watchdog off: the arm keeps moving if this process dies")
        hb.set(HB.OK, f"connected to {args.robot_host}: {self.identity}")
        trial = 1
        exe = Executive(ExecutiveConfig(), trial=trial)
        kicks = WatchdogKicks(args.rtde_watchdog_hz)
        rk = executive_rate_keeper(bus, args.rate)
        next_status = 0
        last_phase = -1
        ended_at = 0.0  # when the current handover ended (monotonic s), 0 while it runs
        motion: AsyncMotion | None = None  # the async move in progress
        grasp_mode: int | None = None
        while not stop:
            wait_cycle(bus, rk)
            if kicks.due(time.monotonic()) and ctl.isConnected():
                try:
                    ctl.kickWatchdog()
                except RuntimeError:
                    pass
            now = now_utime()
            x = Inputs(now=now)
            try:
                lost = rtde_lost(rcv, ctl, self._resetup)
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
            if self.setup_error and not x.arm_fault:
                x.arm_fault = self.setup_error
            tgt, _ = latest.get(HANDOVER_TARGET)
            if tgt is not None:
                x.target_bd = np.asarray(tgt.bd_base)
                x.target_valid, x.target_quality, x.target_utime = tgt.valid, tgt.quality, tgt.utime
            gs, grecv = latest.get(GRASP_STATE)
            if gs is not None:
                take_grasp_state(x, gs, grecv)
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
            clear_s = time.monotonic() - self.released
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
                self._resetup()  # a new program forgets the TCP and the watchdog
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


def take_grasp_state(x: Inputs, gs: msgs.grasp_state_t, recv_utime: int) -> None:
    """What the executive reads of the controller's newest GRASP_STATE (received at recv_utime): contact,
    stable and settle time, the controller's mode, and whether it holds for want of fresh data (a busy
    machine: the executive says so, and names it if the grasp times out)."""
    x.contact, x.stable, x.settle_time_s = bool(gs.epsilon), bool(gs.stable), float(gs.settle_time_s)
    x.grasp_utime, x.grasp_mode = recv_utime, int(gs.mode)
    x.grasp_held = int(gs.safety) in HOLD_FOR_DATA


class WatchdogKicks:
    """When to kick the RTDE watchdog, which stops the control script when no kick comes within
    1 / hz: ten kicks in that time leave a stalled cycle nearly all of it, without an RTDE send every
    cycle. hz <= 0 (the watchdog off): never."""

    PER_PERIOD = 10

    def __init__(self, hz: float) -> None:
        self.interval = 1.0 / (self.PER_PERIOD * hz) if hz > 0 else math.inf
        self._next = 0.0 if hz > 0 else math.inf

    def due(self, now: float) -> bool:
        """True if a kick is due at monotonic time now (and counts it as sent)."""
        if now < self._next:
            return False
        self._next = now + self.interval
        return True


def executive_rate_keeper(bus: Any, rate_hz: float) -> RateKeeper:
    """The executive's cycle at rate_hz, its waits spent serving the safety group (serve_safety)."""
    return RateKeeper(rate_hz, spin_s=0.0, sleep=lambda s: serve_safety(bus, s))


def wait_cycle(bus: Any, rk: RateKeeper) -> None:
    """Wait for the next cycle (an ESTOP is acted on as it arrives), then take whatever is already
    waiting, even when the loop is late: after a stall (a loaded machine) the newest GRASP_STATE must be
    seen before its age is judged, or a live controller is taken for a silent one."""
    rk.wait()
    # All of it: after a stall of 0.5 s the sockets hold more datagrams than drain()'s default limit of
    # 1,000, and the newest GRASP_STATE must be read before its age is judged.
    bus.drain(limit=1_000_000)


def serve_safety(bus: Any, seconds: float) -> None:
    """Sleep `seconds`, woken only by the safety group (an ESTOP is handled as it arrives): the 1 kHz hand
    loop and the rest wait in their sockets until the cycle starts, so the executive does not wake for
    each of them. Returns at the end of the time, never early. The deadline is on time.perf_counter,
    RateKeeper's clock, so that a RateKeeper sleeping through this never spins out a gap between clocks."""
    t_end = time.perf_counter() + seconds
    safety = bus.safety_filenos()
    while True:
        left = t_end - time.perf_counter()
        if left <= 0:
            return
        if not safety:  # nothing of the safety group subscribed: just wait
            time.sleep(left)
            return
        ready, _, _ = select.select(safety, [], [], left)
        if ready:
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


def publish_request(bus: Any, now: int, mode: int, source: str) -> None:
    req = msgs.grasp_request_t()
    req.utime, req.mode, req.source = now, mode, source
    bus.publish(GRASP_REQUEST, req)


def publish_arm(bus: Any, rcv, now: int, x: Inputs) -> None:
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
