"""ur_rtde's control program (``rtde_control.script``), executed once per controller cycle.

The emulator does not interpret URScript; ``ScriptVM`` *is* that program: the same register handshake
(command in input int 0, ready 1 / done 2 in output int 0, async progress in output int 2, arguments in
the double registers) and the same threads. What a client can see, as on a real controller:

* An asynchronous move is handed to the script's ``move_thread``: the main loop spawns it and signals
  "done" at once, so the call returns before the thread has run its first line
  (``signal_async_operation_started``). The progress register therefore still shows the previous
  operation right after the call; the thread starts ``thread_start_ticks`` cycles later (one by
  default). ur_rtde's own async example waits for progress >= 0 before it polls for the end.
* Errors found by the thread (no inverse kinematics on the line, a target outside the safety limits)
  come after the call returned True: the program stops (runtime_state 1) or the robot makes a
  protective stop. The thread dies with the program, so the progress register keeps saying "running".
* Output registers keep their values when the program stops; a new program starts its counters
  (operation id, write count) from 0 again and forgets the watchdog and the TCP set by ``set_tcp``.
* ``rtde_set_watchdog(..., "stop")``: the program stops when input int register 0 is not written for
  1/f s. Nothing else stops the program when the client goes away (``disconnect()`` does not).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from gentlegrasp.arm import ur5

if TYPE_CHECKING:
    from gentlegrasp.sim.ur.controller import Controller

log = logging.getLogger("ur_emulator")

# ur_rtde control-script command ids (input int register 0)
CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK = 1, 2, 3, 4
CMD_SPEEDJ, CMD_SPEEDL, CMD_SERVOJ, CMD_SPEED_STOP, CMD_SERVO_STOP = 9, 10, 11, 15, 16
CMD_SET_PAYLOAD, CMD_SET_SPEED_SLIDER, CMD_SERVOL = 17, 22, 24
CMD_SET_TCP, CMD_IK_ARGS, CMD_PROTECTIVE_STOP, CMD_STOPL, CMD_STOPJ, CMD_SET_WATCHDOG = 29, 30, 31, 33, 34, 35
CMD_POSE_SAFE, CMD_JOINTS_SAFE, CMD_POSE_TRANS, CMD_GET_TCP_OFFSET = 36, 37, 39, 40
CMD_FK_DEFAULT, CMD_FK_ARGS, CMD_IK_DEFAULT, CMD_IS_STEADY, CMD_FLANGE_POSE = 43, 44, 46, 47, 58
CMD_IK_HAS_SOLUTION, CMD_IK_HAS_SOLUTION_ARGS, CMD_SET_TARGET_PAYLOAD = 60, 61, 65
CMD_WATCHDOG_KICK, CMD_STOP_SCRIPT = 99, 255
RT_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58}  # processed at once, then "ready" again


@dataclass
class AsyncThread:
    """The script's move_thread (kind movel/movej) or stop_thread (kind stop), spawned by the main loop;
    it runs its first line at start_tick."""

    kind: str
    target: Any = None
    v: float = 0.0
    a: float = 0.0
    start_tick: int = 0
    started: bool = False
    motion_id: int | None = None


class ScriptVM:
    """Stands in for ur_rtde's rtde_control.script (see the module docstring)."""

    def __init__(self, ctl: Controller, thread_start_ticks: int = 1) -> None:
        self.ctl = ctl
        self.thread_start_ticks = max(1, int(thread_start_ticks))
        self.running = False
        self.name = ""
        self.offset = 0
        self.executing = False
        self.busy: tuple[str, int] | None = None  # ("motion", id) or ("steady", 0)
        self.thread: AsyncThread | None = None
        self.async_wr_count = 0
        self.async_op_id = 0
        self.watchdog_hz = 0.0
        self.refuse_next: str = ""  # injected: the next move command is a runtime error in the main loop
        self.fail_next: tuple[float, str] | None = None  # injected: the next motion fails this long after it starts
        self._fail_at: tuple[float, str, int] | None = None  # (monotonic time, why, motion id)
        self.last_error = ""
        self.commands = 0

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self, name: str, offset: int) -> None:
        """A new program: its globals start over (counters, threads, watchdog), then it signals ready."""
        self.running, self.name, self.offset = True, name, offset
        self.executing, self.busy, self.thread, self._fail_at = False, None, None, None
        self.watchdog_hz = 0.0
        self.async_wr_count = self.async_op_id = 0
        self._progress(-1)  # reset_async_progress()
        self._out_int(0, 1)  # signal_ready
        log.info("program %s started (register offset %d)", name, offset)

    def stop(self, why: str) -> None:
        """The program ends; its threads die with it and the output registers keep their values."""
        if self.running:
            log.info("program %s stopped: %s", self.name, why)
        self.running, self.busy, self.executing, self.thread, self._fail_at = False, None, False, None, None
        self.watchdog_hz = 0.0

    # -- registers -----------------------------------------------------------------------------
    def _in_int(self, i: int) -> int:
        return self.ctl.regs.in_int[i + self.offset]

    def _in_d(self, i: int) -> float:
        return self.ctl.regs.in_double[i + self.offset]

    def _in_vec(self, i: int, n: int = 6) -> np.ndarray:
        return np.array([self._in_d(i + k) for k in range(n)])

    def _out_int(self, i: int, v: int) -> None:
        self.ctl.regs.out_int[i + self.offset] = int(v)

    def _out_vec(self, i: int, v: Any) -> None:
        for k, x in enumerate(v):
            self.ctl.regs.out_double[i + self.offset + k] = float(x)

    def _progress(self, value: int) -> None:
        """write_async_progress_register of the control script (bits: op id, counter, running)."""
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._out_int(2, reg)

    # -- one controller cycle ------------------------------------------------------------------
    def step(self, now: float) -> None:
        if not self.running:
            return
        arm = self.ctl.arm
        if self.watchdog_hz > 0:
            last = self.ctl.regs.in_int_written.get(self.offset, 0.0)
            if now - last > 1.0 / self.watchdog_hz:
                self.ctl.program_fault(f"RTDE watchdog: input_int_register_{self.offset} not updated "
                                       f"for {now - last:.3f} s (min {self.watchdog_hz:g} Hz)")
                return
        if self._fail_at is not None:
            t, why, mid = self._fail_at
            if arm.motion is None or arm.motion.id != mid:
                self._fail_at = None
            elif now >= t:
                self._fail_at = None
                self.ctl.program_fault(why)
                return
        self._main(arm)
        if self.running:
            self._step_thread(now)  # threads run after the main loop's sync()

    def _main(self, arm: Any) -> None:
        """The main loop's iteration: the register handshake and one command."""
        if self.busy is not None:
            kind, mid = self.busy
            finished = (arm.motion is None or arm.motion.id != mid) if kind == "motion" else arm.steady()
            if not finished:
                return
            self.busy = None
            self._out_int(0, 2)  # signal_done_with_cmd
            return
        cmd = self._in_int(0)
        if cmd in RT_COMMANDS:
            self._process(cmd)
            if self.running:
                self._out_int(0, 1)
        elif cmd == 0:
            self.executing = False
            self._out_int(0, 1)
        elif not self.executing:
            self.executing = True
            keep = self._process(cmd)
            if keep and self.running and self.busy is None:
                self._out_int(0, 2)

    def _step_thread(self, now: float) -> None:
        th, arm, ctl = self.thread, self.ctl.arm, self.ctl
        if th is None:
            return
        if not th.started:
            if ctl.ticks < th.start_tick:
                return
            th.started = True
            self._progress(0)  # signal_async_operation_started: the thread's first line
            if th.kind == "stop":
                arm.stop(max(th.a, 1e-3))
                return
            if th.kind == "movel":
                err_kind, why = arm.move_l(th.target, th.v, th.a)
            else:
                err_kind, why = arm.move_j(th.target, th.v, th.a)
            if err_kind:
                self.thread = None  # dies with the program: progress stays "running"
                if err_kind == "safety":
                    ctl.protective_stop(why)
                else:
                    ctl.program_fault(why)
                return
            assert arm.motion is not None
            th.motion_id = arm.motion.id
            self._arm_fault_injection(now, arm.motion.id)
            return
        finished = arm.steady() if th.kind == "stop" else (arm.motion is None or arm.motion.id != th.motion_id)
        if finished:
            self.thread = None
            self._progress(-1)  # signal_async_operation_finished

    def _arm_fault_injection(self, now: float, motion_id: int) -> None:
        if self.fail_next is not None:
            after, why = self.fail_next
            self.fail_next = None
            self._fail_at = (now + after, why, motion_id)

    def _spawn(self, th: AsyncThread) -> None:
        th.start_tick = self.ctl.ticks + self.thread_start_ticks
        self.thread = th

    def _stop_async_move(self) -> None:
        """stop_async_move(): kill a move thread (started or not) and signal the operation finished."""
        if self.thread is not None and self.thread.kind != "stop":
            self.thread = None
            self._progress(-1)

    def _move(self, kind: str, target: Any, v: float, a: float, asynchronous: bool) -> None:
        arm, ctl = self.ctl.arm, self.ctl
        self._stop_async_move()
        if self.refuse_next:
            why, self.refuse_next = self.refuse_next, ""
            ctl.program_fault(f"{kind}: injected fault: {why}")
            return
        if asynchronous:
            self._spawn(AsyncThread(kind, target, v, a))
            return
        if kind == "movel":
            err_kind, why = arm.move_l(target, v, a)
        else:
            err_kind, why = arm.move_j(target, v, a)
        if err_kind == "safety":
            ctl.protective_stop(why)
            return
        if err_kind:
            ctl.program_fault(why)
            return
        assert arm.motion is not None
        self.busy = ("motion", arm.motion.id)
        self._arm_fault_injection(time.monotonic(), arm.motion.id)

    def _stop(self, decel: float, asynchronous: bool) -> None:
        """exec_stopl_stopj: end a running async stop or an async move, then stop (async: in stop_thread)."""
        arm = self.ctl.arm
        if self.thread is not None and self.thread.kind == "stop":
            self.thread = None
            self._progress(-1)
        else:
            self._stop_async_move()
        if asynchronous:
            self._spawn(AsyncThread("stop", a=decel))
        else:
            arm.stop(decel)
            self.busy = ("steady", 0)

    def _process(self, cmd: int) -> bool:
        """Execute one command; False for stopScript (the program ends)."""
        ctl, arm = self.ctl, self.ctl.arm
        self.commands += 1
        if cmd in (CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK):
            target = self._in_vec(0)
            v, a, asynchronous = self._in_d(6), self._in_d(7), self._in_int(1) == 1
            if cmd == CMD_MOVEJ:
                self._move("movej", target, v, a, asynchronous)
            elif cmd == CMD_MOVEJ_IK:
                q = arm.ik(ur5.pose_to_matrix(target), arm.q)  # in the main loop, before the move thread
                if q is None:
                    ctl.program_fault("movej_ik: get_inverse_kin failed (no solution: out of reach)")
                else:
                    self._move("movej", q, v, a, asynchronous)
            elif cmd == CMD_MOVEL:
                self._move("movel", ur5.pose_to_matrix(target), v, a, asynchronous)
            else:
                self._move("movel", arm.fk(target), v, a, asynchronous)
        elif cmd in (CMD_SPEEDL, CMD_SPEEDJ):
            self._stop_async_move()
            arm.speed("speedl" if cmd == CMD_SPEEDL else "speedj", self._in_vec(0), self._in_d(6))
        elif cmd in (CMD_SPEED_STOP, CMD_SERVO_STOP):
            arm.stop(max(self._in_d(0), 1e-3))
            self.busy = ("steady", 0)
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            self._stop(max(self._in_d(0), 1e-3), self._in_int(1) == 1)
        elif cmd == CMD_SET_TCP:
            arm.set_tcp(self._in_vec(0))
        elif cmd == CMD_GET_TCP_OFFSET:
            self._out_vec(0, arm.tcp)
        elif cmd == CMD_FK_DEFAULT:
            self._out_vec(0, arm.pose)
        elif cmd == CMD_FK_ARGS:
            self._out_vec(0, ur5.matrix_to_pose(arm.fk(self._in_vec(0), self._in_vec(6))))
        elif cmd == CMD_FLANGE_POSE:
            self._out_vec(0, ur5.matrix_to_pose(arm.fk(arm.q, np.zeros(6))))
        elif cmd in (CMD_IK_DEFAULT, CMD_IK_ARGS):
            seed = self._in_vec(6) if cmd == CMD_IK_ARGS else arm.q
            q = arm.ik(ur5.pose_to_matrix(self._in_vec(0)), seed)
            if q is None:  # a runtime error in URScript: the program stops, ur_rtde returns []
                ctl.program_fault("get_inverse_kin: no solution (out of reach)")
                return True
            self._out_vec(0, q)
        elif cmd in (CMD_IK_HAS_SOLUTION, CMD_IK_HAS_SOLUTION_ARGS):
            seed = self._in_vec(6) if cmd == CMD_IK_HAS_SOLUTION_ARGS else arm.q
            ok = arm.ik(ur5.pose_to_matrix(self._in_vec(0)), seed) is not None
            self._out_int(1, int(ok))
        elif cmd == CMD_POSE_SAFE:
            self._out_int(1, int(arm.workspace.contains(self._in_vec(0)[:3])))
        elif cmd == CMD_JOINTS_SAFE:
            q = self._in_vec(0)
            ok = ur5.within_joint_limits(q) and arm.workspace.contains(arm.fk(q)[:3, 3])
            self._out_int(1, int(ok))
        elif cmd == CMD_POSE_TRANS:
            T = ur5.pose_to_matrix(self._in_vec(0)) @ ur5.pose_to_matrix(self._in_vec(6))
            self._out_vec(0, ur5.matrix_to_pose(T))
        elif cmd == CMD_IS_STEADY:
            self._out_int(1, int(arm.steady()))
        elif cmd == CMD_PROTECTIVE_STOP:
            ctl.protective_stop("protective_stop() called by the program")
        elif cmd == CMD_SET_WATCHDOG:
            self.watchdog_hz = max(0.0, self._in_d(0))
            self.ctl.regs.in_int_written[self.offset] = time.monotonic()
        elif cmd in (CMD_SET_PAYLOAD, CMD_SET_TARGET_PAYLOAD, CMD_WATCHDOG_KICK):
            pass
        elif cmd == CMD_STOP_SCRIPT:
            arm.stop(ctl.stop_decel)
            ctl.end_program("stopScript received")
            return False
        else:
            log.warning("command %d is not emulated; acknowledged without effect", cmd)
        return True
