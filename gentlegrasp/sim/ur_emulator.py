"""An emulated UR5 controller that the real ur_rtde package connects to.

    python -m gentlegrasp.sim.ur_emulator --host 127.0.0.1 [--lcm-url URL] [--publish-sim]

It serves, on one loopback address, the three ports ur_rtde uses:

* 29999 dashboard server (text lines: PolyscopeVersion, stop, unlock protective stop, ...),
  plus emulator-only ``sim ...`` commands to inject faults (see ``Dashboard.SIM_HELP``);
* 30004 RTDE (several clients at once: RTDEReceiveInterface, RTDEControlInterface,
  RTDEIOInterface), streaming state at each client's frequency (500 Hz by default);
* 30003 script port: ur_rtde uploads its ``def rtde_control():`` program there. The emulator does
  not interpret URScript; it *is* that program: a register handshake state machine (``ScriptVM``)
  that follows ur_rtde's control script (command in input int 0, done/ready in output int 0,
  async progress in output int 2) and drives the emulated arm.

The arm is a UR5 (gentlegrasp.ur5 kinematics): moveL is a straight line with slerped
orientation under a trapezoidal speed profile; moveJ a synchronised trapezoidal joint move;
speedL/speedJ are acceleration-limited velocity modes; stopL/stopJ/speedStop brake with the given
deceleration. Joint angles and TCP pose always agree (pose = FK(q, TCP offset)).

Safety, as on a robot: a protective stop (a target outside the emulated workspace, a joint speed
limit on the way, ``rtde_c.triggerProtectiveStop()``, dashboard ``sim protective stop``) brakes
hard, stops the program and sets safety_status_bits bit 2, so ur_rtde commands return False;
dashboard ``unlock protective stop`` clears it (after --unlock-delay s, 5 s like PolyScope) and the
client calls ``reuploadScript()`` to run again. An unreachable target (no inverse kinematics) is a
runtime error: the program stops (runtime_state 1) and the move returns False. An engaged
``ESTOP`` on LCM (estop_t) is an emergency stop (bits 5 and 7) until released (not with --ignore-estop,
which leaves stopping to the client, as on a real controller).

It runs in its own process because the ur_rtde Python constructors hold the GIL while they block
on the socket. It binds only 127.x.x.x addresses unless --allow-non-loopback is given; use one
loopback address per emulator (127.0.0.2, 127.0.0.3, ...) to run several side by side.

With --publish-sim it publishes SIM_ARM (sim_arm_t) at 125 Hz so that the simulated world moves
the hand and the object with the arm.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import re
import selectors
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gentlegrasp import ur5
from gentlegrasp.runtime import StopFlag, base_parser, setup_logging

log = logging.getLogger("ur_emulator")

VERSION = (5, 11, 0, 108249)  # e-Series: ur_rtde then streams at 500 Hz
POLYSCOPE = "URSoftware 5.11.0.108249 (Mar 18 2021)"
SERIAL = "20205500001"
TICK_HZ = 500.0
DT = 1.0 / TICK_HZ

# ---------------------------------------------------------------------------- RTDE types ----
FMT = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_V6 = (
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_qdd "
    "actual_current actual_current_as_torque actual_moment joint_control_output actual_TCP_pose "
    "actual_TCP_speed actual_TCP_force target_TCP_pose target_TCP_speed joint_temperatures "
    "actual_joint_voltage ft_raw_wrench payload_inertia tcp_offset"
).split()
_D = (
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
    "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
    "standard_analog_input1 standard_analog_output0 standard_analog_output1 io_current "
    "tool_analog_input0 tool_analog_input1 tool_output_current tool_temperature payload "
    "tcp_force_scalar actual_robot_energy_consumed actual_robot_braking_energy_dissipated"
).split()
OUTPUT_TYPES: dict[str, str] = {n: "VECTOR6D" for n in _V6}
OUTPUT_TYPES.update({n: "DOUBLE" for n in _D})
OUTPUT_TYPES.update(
    {
        "actual_tool_accelerometer": "VECTOR3D",
        "payload_cog": "VECTOR3D",
        "elbow_position": "VECTOR3D",
        "elbow_velocity": "VECTOR3D",
        "actual_digital_input_bits": "UINT64",
        "actual_digital_output_bits": "UINT64",
        "robot_mode": "INT32",
        "safety_mode": "INT32",
        "safety_status": "INT32",
        "joint_mode": "VECTOR6INT32",
        "runtime_state": "UINT32",
        "robot_status_bits": "UINT32",
        "safety_status_bits": "UINT32",
        "analog_io_types": "UINT8",
        "euromap67_input_bits": "UINT32",
        "euromap67_output_bits": "UINT32",
        "tool_mode": "UINT32",
        "tool_analog_input_types": "UINT8",
        "tool_output_voltage": "INT32",
        "output_bit_registers0_to_31": "UINT32",
        "output_bit_registers32_to_63": "UINT32",
        "input_bit_registers0_to_31": "UINT32",
        "input_bit_registers32_to_63": "UINT32",
        "script_control_line": "UINT32",
        "tool_output_mode": "UINT8",
        "tool_digital_output0_mode": "UINT8",
        "tool_digital_output1_mode": "UINT8",
    }
)
for _i in range(48):
    for _io in ("input", "output"):
        OUTPUT_TYPES[f"{_io}_int_register_{_i}"] = "INT32"
        OUTPUT_TYPES[f"{_io}_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    OUTPUT_TYPES[f"output_bit_register_{_i}"] = "BOOL"
    OUTPUT_TYPES[f"input_bit_register_{_i}"] = "BOOL"

INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
}
for _i in range(48):
    INPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    INPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    INPUT_TYPES[f"input_bit_register_{_i}"] = "BOOL"

# RTDE message types
RTDE_PROTOCOL_VERSION = 86  # 'V'
RTDE_GET_URCONTROL_VERSION = 118  # 'v'
RTDE_TEXT_MESSAGE = 77  # 'M'
RTDE_DATA_PACKAGE = 85  # 'U'
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
RTDE_CONTROL_PACKAGE_START = 83  # 'S'
RTDE_CONTROL_PACKAGE_PAUSE = 80  # 'P'

# UR enums
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
ROBOT_MODE_RUNNING = 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_SYSTEM_EMERGENCY_STOP = 1, 3, 6
JOINT_RUNNING_MODE = 253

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


def check_bind_address(host: str, allow_non_loopback: bool = False) -> str:
    """Refuse anything but a 127.x.x.x address unless explicitly allowed (never 0.0.0.0 by default)."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"--host must be an IPv4 address such as 127.0.0.2, got {host!r}") from None
    if not ip.is_loopback and not allow_non_loopback:
        raise ValueError(
            f"refusing to bind {host}: the emulator binds loopback addresses (127.x.x.x) only; "
            "pass --allow-non-loopback to serve a real network on purpose"
        )
    return host


# ============================================================================ the arm =======
@dataclass
class _Motion:
    kind: str  # "movel" | "movej" | "speedl" | "speedj"
    id: int
    t: float = 0.0
    traj: Any = None
    target: np.ndarray | None = None  # speed modes: target velocity (6)
    accel: float = 0.0
    vel: np.ndarray = field(default_factory=lambda: np.zeros(6))
    stopping: bool = False


class Arm:
    """The emulated UR5: joint state, one motion at a time, stepped at a fixed dt."""

    def __init__(
        self,
        q: np.ndarray,
        workspace: ur5.Workspace,
        tcp: np.ndarray | None = None,
        hard_decel: float = 8.0,
    ) -> None:
        self.q = np.array(q, dtype=float)
        self.qd = np.zeros(6)
        self.qdd = np.zeros(6)
        self.tcp = np.zeros(6) if tcp is None else np.asarray(tcp, float)
        self.workspace = workspace
        self.hard_decel = hard_decel
        self.motion: _Motion | None = None
        self._ids = 0
        self.T = ur5.fk(self.q, self.tcp)
        self.tcp_speed = np.zeros(6)
        self.tcp_accel = np.zeros(3)
        self.joint_speed_max = ur5.JOINT_SPEED_MAX
        self.motion_started_at: float | None = None  # monotonic time of the first moving tick

    @property
    def pose(self) -> np.ndarray:
        return ur5.matrix_to_pose(self.T)

    @property
    def moving(self) -> bool:
        return self.motion is not None

    def steady(self) -> bool:
        return self.motion is None and float(np.max(np.abs(self.qd))) < 1e-6

    def set_tcp(self, tcp: np.ndarray) -> None:
        self.tcp = np.asarray(tcp, float)
        self.T = ur5.fk(self.q, self.tcp)

    def _new(self, kind: str, **kw: Any) -> _Motion:
        self._ids += 1
        self.motion = _Motion(kind, self._ids, **kw)
        self.motion_started_at = None
        return self.motion

    # -- commands: return "" when accepted, else why not (the caller decides stop kind) ------
    def check_target_pose(self, T: np.ndarray) -> str:
        return self.workspace.check(T[:3, 3])

    def move_l(self, T1: np.ndarray, v: float, a: float) -> tuple[str, str]:
        """Start a straight-line move. Returns (kind, reason): kind '' ok, 'ik', 'safety'."""
        if v <= 0 or a <= 0:
            return "ik", f"movel: speed {v} and acceleration {a} must be > 0"
        why = self.check_target_pose(T1)
        if why:
            return "safety", f"movel: {why}"
        traj = ur5.CartesianTrajectory(self.T, T1, v, a)
        # Validate the whole line first, as the controller plans before it moves (every 1 cm /
        # 3 deg, at most 100 points: about 0.3 ms each).
        n = min(100, max(2, int(max(traj.dist / 0.01, traj.angle / 0.05)) + 1))
        q = self.q.copy()
        for s in np.linspace(0.0, 1.0, n)[1:]:
            qn = ur5.ik(traj.at_s(s), q, self.tcp)
            if qn is None:
                return "ik", f"movel: no inverse kinematics at {100 * s:.0f}% of the line (out of reach)"
            q = qn
        self._new("movel", traj=traj)
        return "", ""

    def move_j(self, q1: np.ndarray, v: float, a: float) -> tuple[str, str]:
        q1 = np.asarray(q1, float)
        if v <= 0 or a <= 0:
            return "ik", f"movej: speed {v} and acceleration {a} must be > 0"
        if not np.all(np.isfinite(q1)) or not ur5.within_joint_limits(q1):
            return "safety", "movej: target outside the joint limits"
        why = self.check_target_pose(ur5.fk(q1, self.tcp))
        if why:
            return "safety", f"movej: {why}"
        self._new("movej", traj=ur5.JointTrajectory(self.q, q1, v, a))
        return "", ""

    def speed(self, kind: str, target: np.ndarray, accel: float) -> None:
        """speedL (base-frame twist [v; w]) or speedJ (joint velocities); a new target just
        updates a running speed mode of the same kind."""
        target = np.asarray(target, float)
        accel = max(accel, 1e-6)
        m = self.motion
        if m is not None and m.kind == kind and not m.stopping:
            m.target, m.accel = target, accel
            return
        vel = np.zeros(6)
        if m is not None:  # switching mode: carry the current velocity over
            vel = self.tcp_speed.copy() if kind == "speedl" else self.qd.copy()
        self._new(kind, target=target, accel=accel, vel=vel)

    def stop(self, decel: float) -> None:
        """Brake the current motion to rest with decel (m/s^2 Cartesian, rad/s^2 joint)."""
        m = self.motion
        if m is None or m.stopping:
            if m is not None and decel > m.accel:  # a harder stop overrides a softer one
                m.accel = decel
                if m.kind in ("movel", "movej"):
                    self._stop_traj(m, decel)
            return
        m.stopping = True
        m.accel = max(decel, 1e-6)
        if m.kind in ("movel", "movej"):
            self._stop_traj(m, m.accel)
        else:
            m.target = np.zeros(6)

    def _stop_traj(self, m: _Motion, decel: float) -> None:
        if m.kind == "movel":
            m.traj.stop(m.t, decel, decel_rot=decel)
        else:
            m.traj.stop(m.t, decel)

    def halt(self) -> None:
        """Protective / emergency stop: brake at the hard deceleration."""
        self.stop(self.hard_decel)

    def teleport(self, q: np.ndarray) -> None:
        self.motion = None
        self.q = np.array(q, float)
        self.qd[:] = 0.0
        self.qdd[:] = 0.0
        self.T = ur5.fk(self.q, self.tcp)
        self.tcp_speed[:] = 0.0
        self.tcp_accel[:] = 0.0

    # -- stepping ------------------------------------------------------------------------------
    def step(self, dt: float) -> str:
        """Advance dt; returns '' or a protective-stop reason (joint speed limit, left workspace)."""
        m = self.motion
        q_prev, qd_prev, T_prev, v_prev = self.q, self.qd, self.T, self.tcp_speed[:3]
        fault = ""
        if m is None:
            q_new = self.q
        else:
            m.t += dt
            q_new, done, fault = self._advance(m, dt)
            if done:
                self.motion = None
        if fault:
            q_new = q_prev  # the controller refuses the step and brakes: hold here
        self.q = np.asarray(q_new, float)
        self.qd = (self.q - q_prev) / dt
        self.qdd = (self.qd - qd_prev) / dt
        self.T = ur5.fk(self.q, self.tcp)
        lin = (self.T[:3, 3] - T_prev[:3, 3]) / dt
        ang = T_prev[:3, :3] @ ur5.matrix_to_rotvec(T_prev[:3, :3].T @ self.T[:3, :3]) / dt
        self.tcp_speed = np.concatenate([lin, ang])
        self.tcp_accel = (lin - v_prev) / dt
        if fault:
            self.motion = None
            self.qd[:] = 0.0
            self.tcp_speed[:] = 0.0
        if self.motion_started_at is None and m is not None and np.any(self.q != q_prev):
            self.motion_started_at = time.monotonic()
        return fault

    def _advance(self, m: _Motion, dt: float) -> tuple[np.ndarray, bool, str]:
        if m.kind == "movel":
            T, _ = m.traj.at(m.t)
            q = ur5.ik(T, self.q, self.tcp)
            if q is None:
                return self.q, True, "movel: lost inverse kinematics on the way (singularity)"
            if float(np.max(np.abs(q - self.q))) > 1.5 * self.joint_speed_max * dt:
                return self.q, True, "movel: joint speed limit exceeded (close to a singularity)"
            return q, m.t >= m.traj.duration, ""
        if m.kind == "movej":
            q, _ = m.traj.at(m.t)
            return q, m.t >= m.traj.duration, ""
        # speed modes: accelerate the velocity toward its target, then integrate
        assert m.target is not None
        step = m.accel * dt
        if m.kind == "speedl":
            m.vel[:3] = ur5.limit_vector_step(m.vel[:3], m.target[:3], step)
            m.vel[3:] = ur5.limit_vector_step(m.vel[3:], m.target[3:], step)
            # Integrate the commanded twist into a pose and solve for it exactly: no drift, and
            # pose and joints agree to the solver's precision.
            T = self.T.copy()
            T[:3, 3] += m.vel[:3] * dt
            T[:3, :3] = ur5.rotvec_to_matrix(m.vel[3:] * dt) @ T[:3, :3]
            q = ur5.ik(T, self.q, self.tcp)
            if q is None:
                return self.q, True, "speedl: no inverse kinematics (out of reach)"
            if float(np.max(np.abs(q - self.q))) > 1.5 * self.joint_speed_max * dt:
                return self.q, True, "speedl: joint speed limit exceeded (close to a singularity)"
        else:
            m.vel = ur5.limit_vector_step(m.vel, m.target, step)
            q = self.q + m.vel * dt
        if not ur5.within_joint_limits(q):
            return self.q, True, f"{m.kind}: joint limit reached"
        why = self.workspace.check(ur5.fk(q, self.tcp)[:3, 3])
        if why:
            return self.q, True, f"{m.kind}: {why}"
        done = m.stopping and not np.any(m.vel)
        return q, done, ""


# ==================================================================== registers & safety ====
class Registers:
    """The controller's RTDE register bank and I/O, shared by every RTDE connection."""

    def __init__(self) -> None:
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.in_bits = 0  # input_bit_registers 0..63
        self.out_bits = 0
        self.in_bit_regs = [False] * 128
        self.out_bit_regs = [False] * 128
        self.digital_out = 0  # actual_digital_output_bits: 0-7 standard, 8-15 configurable, 16-17 tool
        self.speed_slider = 1.0
        self.analog_out = [0.0, 0.0]
        self.external_ft = [0.0] * 6
        self.in_int_written: dict[int, float] = {}  # register -> monotonic time of the last write

    def apply_inputs(self, values: dict[str, Any], now: float) -> None:
        """Apply one decoded input package (all fields of its recipe)."""
        for name, val in values.items():
            if name.startswith("input_int_register_"):
                i = int(name.rsplit("_", 1)[1])
                self.in_int[i] = int(val)
                self.in_int_written[i] = now
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(val)
            elif name.startswith("input_bit_register_"):
                self.in_bit_regs[int(name.rsplit("_", 1)[1])] = bool(val)
            elif name == "input_bit_registers0_to_31":
                self.in_bits = (self.in_bits & ~0xFFFFFFFF) | int(val)
            elif name == "input_bit_registers32_to_63":
                self.in_bits = (self.in_bits & 0xFFFFFFFF) | (int(val) << 32)
            elif name == "external_force_torque":
                self.external_ft = list(val)
        for prefix, shift in (("standard", 0), ("configurable", 8), ("tool", 16)):
            mask = values.get(f"{prefix}_digital_output_mask")
            if mask:
                bits = int(values.get(f"{prefix}_digital_output", 0))
                self.digital_out = (self.digital_out & ~(mask << shift)) | ((bits & mask) << shift)
        if values.get("speed_slider_mask") == 1:
            self.speed_slider = min(1.0, max(0.0, float(values.get("speed_slider_fraction", 1.0))))
        amask = values.get("standard_analog_output_mask")
        if amask:
            for i in range(2):
                if amask & (1 << i):
                    self.analog_out[i] = float(values.get(f"standard_analog_output_{i}", 0.0))


@dataclass
class Safety:
    protective_stop: bool = False
    emergency_stop: bool = False
    reason: str = ""
    since: float = 0.0  # monotonic time of the protective stop

    @property
    def stopped(self) -> bool:
        return self.protective_stop or self.emergency_stop

    @property
    def mode(self) -> int:
        if self.emergency_stop:
            return SAFETY_SYSTEM_EMERGENCY_STOP
        if self.protective_stop:
            return SAFETY_PROTECTIVE_STOP
        return SAFETY_NORMAL

    @property
    def status_bits(self) -> int:
        bits = 0
        if not self.stopped:
            bits |= 1 << 0  # normal mode
        if self.protective_stop:
            bits |= 1 << 2
        if self.emergency_stop:
            bits |= (1 << 5) | (1 << 7)  # system emergency stopped, emergency stopped
        if self.stopped:
            bits |= 1 << 10  # stopped due to safety
        return bits


# =============================================================== the control program ========
class ScriptVM:
    """Stands in for ur_rtde's rtde_control.script: the same register handshake, executed once
    per controller cycle. Commands run on the emulated arm; blocking ones hold 'done' back until
    the motion has finished, as the URScript would."""

    def __init__(self, ctl: Controller) -> None:
        self.ctl = ctl
        self.running = False
        self.name = ""
        self.offset = 0
        self.executing = False
        self.busy: tuple[str, int] | None = None  # ("motion", id) or ("steady", 0)
        self.async_motion: int | None = None
        self.async_wr_count = 0
        self.async_op_id = 0
        self.watchdog_hz = 0.0
        self.refuse_next: str = ""  # injected fault for the next move command
        self.last_error = ""
        self.commands = 0

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self, name: str, offset: int) -> None:
        self.running, self.name, self.offset = True, name, offset
        self.executing, self.busy, self.async_motion = False, None, None
        self.watchdog_hz = 0.0
        self._progress(-1)
        self._out_int(0, 1)  # signal_ready
        log.info("program %s started (register offset %d)", name, offset)

    def stop(self, why: str) -> None:
        if self.running:
            log.info("program %s stopped: %s", self.name, why)
        if self.async_motion is not None:
            self.async_motion = None
            self._progress(-1)
        self.running, self.busy, self.executing = False, None, False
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
        if self.async_motion is not None and (arm.motion is None or arm.motion.id != self.async_motion):
            self.async_motion = None
            self._progress(-1)  # move_thread / stop_thread finished
        if self.watchdog_hz > 0:
            last = self.ctl.regs.in_int_written.get(self.offset, 0.0)
            if now - last > 1.0 / self.watchdog_hz:
                self.ctl.program_fault(f"RTDE watchdog: input_int_register_{self.offset} not updated "
                                       f"for {now - last:.3f} s (min {self.watchdog_hz:g} Hz)")
                return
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

    def _start_async(self, mid: int) -> None:
        if self.async_motion is not None:
            self._progress(-1)
        self.async_motion = mid
        self._progress(0)

    def _stop_async_move(self) -> None:
        if self.async_motion is not None:
            self.async_motion = None
            self._progress(-1)

    def _move(self, kind: str, target: Any, v: float, a: float, asynchronous: bool) -> None:
        arm, ctl = self.ctl.arm, self.ctl
        self._stop_async_move()
        if self.refuse_next:
            why, self.refuse_next = self.refuse_next, ""
            ctl.program_fault(f"{kind}: injected fault: {why}")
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
        if asynchronous:
            self._start_async(arm.motion.id)
        else:
            self.busy = ("motion", arm.motion.id)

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
                q = ur5.ik(ur5.pose_to_matrix(target), arm.q, arm.tcp)
                if q is None:
                    ctl.program_fault("movej_ik: get_inverse_kin failed (out of reach)")
                else:
                    self._move("movej", q, v, a, asynchronous)
            elif cmd == CMD_MOVEL:
                self._move("movel", ur5.pose_to_matrix(target), v, a, asynchronous)
            else:
                self._move("movel", ur5.fk(target, arm.tcp), v, a, asynchronous)
        elif cmd in (CMD_SPEEDL, CMD_SPEEDJ):
            self._stop_async_move()
            arm.speed("speedl" if cmd == CMD_SPEEDL else "speedj", self._in_vec(0), self._in_d(6))
        elif cmd in (CMD_SPEED_STOP, CMD_SERVO_STOP):
            arm.stop(max(self._in_d(0), 1e-3))
            self.busy = ("steady", 0)
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            self._stop_async_move()
            arm.stop(max(self._in_d(0), 1e-3))
            if self._in_int(1) == 1:
                if arm.motion is not None:
                    self._start_async(arm.motion.id)
            else:
                self.busy = ("steady", 0)
        elif cmd == CMD_SET_TCP:
            arm.set_tcp(self._in_vec(0))
        elif cmd == CMD_GET_TCP_OFFSET:
            self._out_vec(0, arm.tcp)
        elif cmd == CMD_FK_DEFAULT:
            self._out_vec(0, arm.pose)
        elif cmd == CMD_FK_ARGS:
            self._out_vec(0, ur5.fk_pose(self._in_vec(0), self._in_vec(6)))
        elif cmd == CMD_FLANGE_POSE:
            self._out_vec(0, ur5.fk_pose(arm.q))
        elif cmd in (CMD_IK_DEFAULT, CMD_IK_ARGS):
            seed = self._in_vec(6) if cmd == CMD_IK_ARGS else arm.q
            q = ur5.ik(ur5.pose_to_matrix(self._in_vec(0)), seed, arm.tcp)
            if q is None:
                ctl.program_fault("get_inverse_kin: no solution")
                return True
            self._out_vec(0, q)
        elif cmd in (CMD_IK_HAS_SOLUTION, CMD_IK_HAS_SOLUTION_ARGS):
            seed = self._in_vec(6) if cmd == CMD_IK_HAS_SOLUTION_ARGS else arm.q
            ok = ur5.ik(ur5.pose_to_matrix(self._in_vec(0)), seed, arm.tcp) is not None
            self._out_int(1, int(ok))
        elif cmd == CMD_POSE_SAFE:
            self._out_int(1, int(arm.workspace.contains(self._in_vec(0)[:3])))
        elif cmd == CMD_JOINTS_SAFE:
            q = self._in_vec(0)
            ok = ur5.within_joint_limits(q) and arm.workspace.contains(ur5.fk(q, arm.tcp)[:3, 3])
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


# ================================================================= the controller ==========
class Controller:
    """Everything the controller knows: arm, registers, safety, program; stepped at 500 Hz."""

    def __init__(self, args: Any) -> None:
        q0 = np.array(args.home_q, float)
        ws = ur5.Workspace(tuple(args.workspace[:3]), tuple(args.workspace[3:]))
        self.arm = Arm(q0, ws, np.array(args.tcp, float), hard_decel=args.hard_decel)
        self.regs = Registers()
        self.safety = Safety()
        self.vm = ScriptVM(self)
        self.stop_decel = args.stop_decel
        self.unlock_delay = args.unlock_delay
        self.t0 = time.monotonic()
        self.ticks = 0
        self.events: list[str] = []
        self.dt = 1.0 / float(getattr(args, "cycle_hz", TICK_HZ))  # the control cycle

    # -- program / safety events ------------------------------------------------------------
    @property
    def runtime_state(self) -> int:
        return RUNTIME_PLAYING if self.vm.running else RUNTIME_STOPPED

    def start_program(self, name: str, offset: int) -> bool:
        if self.safety.stopped:
            log.warning("program %s not started: robot is %s", name, self.safety_name())
            return False
        self.vm.start(name, offset)
        return True

    def end_program(self, why: str) -> None:
        self.vm.stop(why)

    def program_fault(self, why: str) -> None:
        """A runtime error in the program: it stops (runtime_state 1), the arm brakes."""
        log.warning("program fault: %s", why)
        self.vm.last_error = why
        self.events.append(f"fault: {why}")
        self.arm.stop(self.stop_decel)
        self.vm.stop(why)

    def protective_stop(self, why: str) -> None:
        if not self.safety.protective_stop:
            log.warning("PROTECTIVE STOP: %s", why)
            self.events.append(f"protective stop: {why}")
        self.safety.protective_stop = True
        self.safety.reason = why
        self.safety.since = time.monotonic()
        self.arm.halt()
        self.vm.stop(f"protective stop: {why}")

    def emergency_stop(self, engaged: bool, why: str) -> None:
        if engaged and not self.safety.emergency_stop:
            log.warning("EMERGENCY STOP: %s", why)
            self.events.append(f"emergency stop: {why}")
        elif not engaged and self.safety.emergency_stop:
            log.info("emergency stop released")
        self.safety.emergency_stop = engaged
        if engaged:
            self.safety.reason = why
            self.arm.halt()
            self.vm.stop(f"emergency stop: {why}")

    def unlock_protective_stop(self) -> str:
        if not self.safety.protective_stop:
            return "Protective stop releasing"
        if time.monotonic() - self.safety.since < self.unlock_delay:
            return ("Cannot unlock protective stop until 5s after occurrence. "
                    "Always inspect cause of protective stop before unlocking")
        self.safety.protective_stop = False
        self.safety.reason = ""
        log.info("protective stop released")
        return "Protective stop releasing"

    def safety_name(self) -> str:
        if self.safety.emergency_stop:
            return "SYSTEM_EMERGENCY_STOP"
        return "PROTECTIVE_STOP" if self.safety.protective_stop else "NORMAL"

    # -- the cycle -------------------------------------------------------------------------
    def tick(self) -> None:
        now = time.monotonic()
        self.vm.step(now)
        fault = self.arm.step(self.dt)
        if fault:
            self.protective_stop(fault)
        self.ticks += 1

    def timestamp(self) -> float:
        return self.ticks * self.dt

    def snapshot(self) -> dict[str, Any]:
        """Every non-register output field, for this cycle."""
        arm, s, regs = self.arm, self.safety, self.regs
        q = arm.q.tolist()
        pose = arm.pose.tolist()
        speed = arm.tcp_speed.tolist()
        zeros6 = [0.0] * 6
        grav_tool = (arm.T[:3, :3].T @ np.array([0.0, 0.0, 9.81])).tolist()
        elbow = ur5.fk_frames(arm.q)[2][:3, 3].tolist()
        running = self.vm.running
        return {
            "timestamp": self.timestamp(),
            "target_q": q, "actual_q": q,
            "target_qd": arm.qd.tolist(), "actual_qd": arm.qd.tolist(),
            "target_qdd": arm.qdd.tolist(), "actual_qdd": arm.qdd.tolist(),
            "target_current": zeros6, "actual_current": zeros6, "actual_current_as_torque": zeros6,
            "target_moment": zeros6, "actual_moment": zeros6, "joint_control_output": zeros6,
            "actual_TCP_pose": pose, "target_TCP_pose": pose,
            "actual_TCP_speed": speed, "target_TCP_speed": speed,
            "actual_TCP_force": zeros6, "ft_raw_wrench": zeros6,
            "joint_temperatures": [32.0] * 6, "actual_joint_voltage": [48.0] * 6,
            "payload_inertia": zeros6, "tcp_offset": arm.tcp.tolist(),
            "actual_execution_time": 0.3, "speed_scaling": 1.0 if not s.stopped else 0.0,
            "target_speed_fraction": regs.speed_slider, "actual_momentum": 0.0,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0, "actual_robot_current": 0.6,
            "standard_analog_input0": 0.0, "standard_analog_input1": 0.0,
            "standard_analog_output0": regs.analog_out[0], "standard_analog_output1": regs.analog_out[1],
            "io_current": 0.0, "tool_analog_input0": 0.0, "tool_analog_input1": 0.0,
            "tool_output_current": 0.0, "tool_temperature": 30.0, "payload": 0.0, "tcp_force_scalar": 0.0,
            "actual_robot_energy_consumed": 0.0, "actual_robot_braking_energy_dissipated": 0.0,
            "actual_tool_accelerometer": grav_tool, "payload_cog": [0.0, 0.0, 0.0],
            "elbow_position": elbow, "elbow_velocity": [0.0, 0.0, 0.0],
            "actual_digital_input_bits": 0, "actual_digital_output_bits": regs.digital_out,
            "robot_mode": ROBOT_MODE_RUNNING, "safety_mode": s.mode, "safety_status": s.mode,
            "joint_mode": [JOINT_RUNNING_MODE] * 6,
            "runtime_state": self.runtime_state,
            "robot_status_bits": 1 | (2 if running else 0),
            "safety_status_bits": s.status_bits,
            "analog_io_types": 0, "euromap67_input_bits": 0, "euromap67_output_bits": 0, "tool_mode": 0,
            "tool_analog_input_types": 0, "tool_output_voltage": 0,
            "output_bit_registers0_to_31": regs.out_bits & 0xFFFFFFFF,
            "output_bit_registers32_to_63": regs.out_bits >> 32,
            "input_bit_registers0_to_31": regs.in_bits & 0xFFFFFFFF,
            "input_bit_registers32_to_63": regs.in_bits >> 32,
            "script_control_line": 0, "tool_output_mode": 0,
            "tool_digital_output0_mode": 0, "tool_digital_output1_mode": 0,
        }

    def value_getter(self, name: str) -> Callable[[dict[str, Any]], Any]:
        regs = self.regs
        m = re.fullmatch(r"(input|output)_(int|double|bit)_register_(\d+)", name)
        if m:
            io, kind, i = m.group(1), m.group(2), int(m.group(3))
            bank = {
                ("input", "int"): regs.in_int, ("output", "int"): regs.out_int,
                ("input", "double"): regs.in_double, ("output", "double"): regs.out_double,
                ("input", "bit"): regs.in_bit_regs, ("output", "bit"): regs.out_bit_regs,
            }[(io, kind)]
            return lambda snap: bank[i]
        return lambda snap: snap[name]

    def state_json(self) -> str:
        a = self.arm
        return json.dumps({
            "q": [round(x, 9) for x in a.q], "tcp_pose": [round(x, 9) for x in a.pose],
            "tcp": a.tcp.tolist(), "moving": a.moving, "runtime_state": self.runtime_state,
            "program": self.vm.name if self.vm.running else "", "safety": self.safety_name(),
            "reason": self.safety.reason, "last_error": self.vm.last_error,
            "out_int0": self.regs.out_int[self.vm.offset], "ticks": self.ticks,
        })


# ======================================================================= networking =========
class Conn:
    """One accepted TCP connection with buffered non-blocking output."""

    def __init__(self, sock: socket.socket, server: Server) -> None:
        self.sock = sock
        self.server = server
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.closed = False
        sock.setblocking(False)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass

    def send(self, data: bytes) -> None:
        if self.closed:
            return
        self.outbuf += data
        self.flush()

    def flush(self) -> None:
        while self.outbuf and not self.closed:
            try:
                n = self.sock.send(self.outbuf)
            except BlockingIOError:
                break
            except OSError:
                self.close()
                return
            del self.outbuf[:n]
        self.server.want_write(self, bool(self.outbuf))

    def on_data(self, data: bytes) -> None:
        self.inbuf += data

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.server.drop(self)
            try:
                self.sock.close()
            except OSError:
                pass


class RTDEConn(Conn):
    MAX_BACKLOG = 256 * 1024  # a client that stops reading loses data packages, never framing

    def __init__(self, sock: socket.socket, server: Server) -> None:
        super().__init__(sock, server)
        self.inputs: list[tuple[list[str], struct.Struct]] = []
        self.out_names: list[str] = []
        self.out_struct: struct.Struct | None = None
        self.out_getters: list[Callable[[dict[str, Any]], Any]] = []
        self.period = server.ctl.dt
        self.started = False
        self.next_send = 0.0
        self.sent = 0
        self.dropped = 0
        self.bad_inputs = 0

    def _reply(self, mtype: int, payload: bytes = b"") -> None:
        self.send(struct.pack(">HB", len(payload) + 3, mtype) + payload)

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        while len(self.inbuf) >= 3:
            size, mtype = struct.unpack_from(">HB", self.inbuf)
            if size < 3:
                log.warning("RTDE: bad package size %d; closing the connection", size)
                self.close()
                return
            if len(self.inbuf) < size:
                return
            payload = bytes(self.inbuf[3:size])
            del self.inbuf[:size]
            self.handle(mtype, payload)

    def handle(self, mtype: int, payload: bytes) -> None:
        ctl = self.server.ctl
        if mtype == RTDE_PROTOCOL_VERSION:
            self._reply(mtype, struct.pack(">B", 1))
        elif mtype == RTDE_GET_URCONTROL_VERSION:
            self._reply(mtype, struct.pack(">IIII", *VERSION))
        elif mtype == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            freq = struct.unpack_from(">d", payload)[0] if len(payload) >= 8 else 125.0
            names = [n.strip() for n in payload[8:].decode("ascii", "replace").split(",") if n.strip()]
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            missing = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            if missing:
                log.warning("RTDE: output variables not emulated: %s", ", ".join(missing))
            else:
                self.out_names = names
                self.out_struct = struct.Struct(">B" + "".join(FMT[t] for t in types))
                self.out_getters = [ctl.value_getter(n) for n in names]
                self.period = max(ctl.dt, 1.0 / max(1.0, freq))  # at most one packet a cycle
            self._reply(mtype, struct.pack(">B", 0 if missing else 1) + ",".join(types).encode())
        elif mtype == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]
            types = [INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            if "NOT_FOUND" in types:
                log.warning("RTDE: input variables not emulated: %s",
                            ", ".join(n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"))
                self._reply(mtype, struct.pack(">B", 0) + ",".join(types).encode())
                return
            self.inputs.append((names, struct.Struct(">" + "".join(FMT[t] for t in types))))
            self._reply(mtype, struct.pack(">B", len(self.inputs)) + ",".join(types).encode())
        elif mtype == RTDE_CONTROL_PACKAGE_START:
            ok = self.out_struct is not None or not self.out_names
            self.started = True
            self.next_send = time.monotonic()
            self._reply(mtype, struct.pack(">B", int(ok)))
        elif mtype == RTDE_CONTROL_PACKAGE_PAUSE:
            self.started = False
            self._reply(mtype, struct.pack(">B", 1))
        elif mtype == RTDE_DATA_PACKAGE:
            self.on_input(payload)
        elif mtype == RTDE_TEXT_MESSAGE:
            log.info("RTDE text message from client: %r", payload[:200])
        else:
            log.warning("RTDE: unknown package type %d ignored", mtype)

    def on_input(self, payload: bytes) -> None:
        if not payload:
            return
        rid = payload[0]
        if rid < 1 or rid > len(self.inputs):
            self.bad_inputs += 1
            log.warning("RTDE: input package for unknown recipe %d ignored", rid)
            return
        names, st = self.inputs[rid - 1]
        if len(payload) - 1 != st.size:
            self.bad_inputs += 1
            log.warning("RTDE: input package for recipe %d has %d bytes, expected %d; ignored",
                        rid, len(payload) - 1, st.size)
            return
        flat = st.unpack_from(payload, 1)
        values: dict[str, Any] = {}
        k = 0
        for n in names:
            width = {"VECTOR6D": 6, "VECTOR3D": 3}.get(INPUT_TYPES[n], 1)
            values[n] = flat[k] if width == 1 else flat[k:k + width]
            k += width
        self.server.ctl.regs.apply_inputs(values, time.monotonic())

    def maybe_stream(self, now: float, snap_fn: Callable[[], dict[str, Any]]) -> None:
        if not self.started or self.out_struct is None or now < self.next_send:
            return
        self.next_send += self.period
        if now - self.next_send > 10 * self.period:  # fell far behind: do not burst
            self.next_send = now + self.period
        if len(self.outbuf) > self.MAX_BACKLOG:
            self.dropped += 1
            return
        snap = snap_fn()
        vals: list[Any] = [1]
        for g in self.out_getters:
            v = g(snap)
            if isinstance(v, list | tuple):
                vals.extend(v)
            else:
                vals.append(v)
        body = self.out_struct.pack(*vals)
        self.send(struct.pack(">HB", len(body) + 3, RTDE_DATA_PACKAGE) + body)
        self.sent += 1


class DashboardConn(Conn):
    SIM_HELP = (
        "sim commands: 'sim protective stop [reason]', 'sim refuse next move [reason]', "
        "'sim state', 'sim set q q1,q2,q3,q4,q5,q6', 'sim events'"
    )

    def __init__(self, sock: socket.socket, server: Server) -> None:
        super().__init__(sock, server)
        self.send(b"Connected: Universal Robots Dashboard Server\n")

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        while b"\n" in self.inbuf:
            line, _, rest = bytes(self.inbuf).partition(b"\n")
            self.inbuf = bytearray(rest)
            cmd = line.decode("utf-8", "replace").strip()
            if not cmd:
                continue
            reply = self.server.dashboard(cmd)
            self.send((reply + "\n").encode())
            if cmd.lower() == "quit":
                self.close()
                return


class ScriptConn(Conn):
    """Port 30003: collects uploaded programs (ur_rtde never reads from this socket)."""

    MAX = 2 * 1024 * 1024

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        if len(self.inbuf) > self.MAX:
            log.warning("script port: %d bytes without a complete program; discarded", len(self.inbuf))
            self.inbuf.clear()
            return
        text = self.inbuf.decode("utf-8", "replace")
        stripped = text.rstrip()
        if re.match(r"\s*def\s+\w+\s*\(\s*\)\s*:", text) and re.search(r"(^|\n)end$", stripped):
            self.inbuf.clear()
            self.server.on_program(text)
        elif not re.match(r"\s*def\s", text) and text.endswith("\n"):
            self.inbuf.clear()  # a single script line (secondary program)
            log.info("script port: ignoring a one-line script: %r", text.strip()[:120])


class Server:
    """All listening sockets and connections on one selector, plus the 500 Hz controller cycle."""

    def __init__(self, args: Any, ctl: Controller, bus: Any = None) -> None:
        self.args = args
        self.ctl = ctl
        self.bus = bus
        self.sel = selectors.DefaultSelector()
        self.conns: list[Conn] = []
        self.listeners: dict[socket.socket, type[Conn]] = {}
        for port, cls in ((args.dashboard_port, DashboardConn), (args.rtde_port, RTDEConn),
                          (args.script_port, ScriptConn)):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((args.host, port))
            s.listen(8)
            s.setblocking(False)
            self.listeners[s] = cls
            self.sel.register(s, selectors.EVENT_READ, ("listen", s))
        self._snap: dict[str, Any] | None = None
        self.late_ticks = 0
        self.sim_published = 0

    # -- connection bookkeeping -------------------------------------------------------------
    def want_write(self, conn: Conn, flag: bool) -> None:
        if conn.closed:
            return
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if flag else 0)
        try:
            self.sel.modify(conn.sock, ev, ("conn", conn))
        except (KeyError, ValueError):
            pass

    def drop(self, conn: Conn) -> None:
        try:
            self.sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        if conn in self.conns:
            self.conns.remove(conn)

    def _accept(self, lsock: socket.socket) -> None:
        try:
            sock, _ = lsock.accept()
        except OSError:
            return
        conn = self.listeners[lsock].__new__(self.listeners[lsock])
        self.sel.register(sock, selectors.EVENT_READ, ("conn", conn))
        self.conns.append(conn)
        conn.__init__(sock, self)  # may send a banner, which needs the registration

    # -- programs & dashboard -------------------------------------------------------------
    def on_program(self, text: str) -> None:
        name = re.match(r"\s*def\s+(\w+)", text).group(1)  # type: ignore[union-attr]
        m = re.search(r"# int register offset\n\s*(\d+)", text)
        offset = int(m.group(1)) if m else 0
        if "RTDE Control Script" in text or name == "rtde_control":
            self.ctl.vm.stop("replaced by a new program")
            self.ctl.start_program(name, offset)
        else:
            # A custom program (sendCustomScript*): not interpreted. Report it done, as ur_rtde's
            # wrapper would, and stop, so the client re-uploads its control script.
            log.warning("program %s is not rtde_control; it is not interpreted (reported done)", name)
            self.ctl.vm.stop("replaced by a custom program")
            self.ctl.regs.out_int[offset] = 2

    def dashboard(self, cmd: str) -> str:
        ctl = self.ctl
        low = cmd.lower()
        if low.startswith("sim"):
            return self._sim(cmd[3:].strip())
        if low == "polyscopeversion":
            return POLYSCOPE
        if low == "get serial number":
            return SERIAL
        if low == "get robot model":
            return "UR5"
        if low == "is in remote control":
            return "true"
        if low == "robotmode":
            return "Robotmode: RUNNING"
        if low == "safetymode":
            return f"Safetymode: {ctl.safety_name()}"
        if low == "safetystatus":
            return f"Safetystatus: {ctl.safety_name()}"
        if low == "programstate":
            return f"PLAYING {ctl.vm.name}.urp" if ctl.vm.running else "STOPPED <unnamed>"
        if low == "running":
            return f"Program running: {'true' if ctl.vm.running else 'false'}"
        if low == "stop":
            if ctl.vm.running:
                ctl.arm.stop(ctl.stop_decel)
                ctl.end_program("dashboard stop")
            return "Stopped"
        if low == "pause":
            return "Pausing program"
        if low == "play":
            return "Failed to execute: play"
        if low == "unlock protective stop":
            return ctl.unlock_protective_stop()
        if low == "close popup":
            return "closing popup"
        if low == "close safety popup":
            return "closing safety popup"
        if low == "power on":
            return "Powering on"
        if low == "power off":
            return "Powering off"
        if low == "brake release":
            return "Brake releasing"
        if low == "restart safety":
            return "Restarting safety"
        if low == "get loaded program":
            return "No program loaded"
        if low == "isprogramsaved":
            return "true <unnamed>"
        if low.startswith("load "):
            return f"Loading program: {cmd[5:].strip()}"
        if low.startswith("popup "):
            return "showing popup"
        if low.startswith("addtolog "):
            return "Added log message"
        if low.startswith("setuserrole "):
            return f"Setting user role: {cmd.split(None, 1)[1]}"
        if low == "get operational mode":
            return "NONE"
        if low == "quit":
            return "Disconnected"
        if low == "shutdown":
            return "Shutting down"
        return f"could not understand: '{cmd}'"

    def _sim(self, rest: str) -> str:
        ctl = self.ctl
        low = rest.lower()
        if low.startswith("protective stop"):
            ctl.protective_stop(rest[len("protective stop"):].strip() or "injected by 'sim protective stop'")
            return "Protective stop triggered"
        if low.startswith("refuse next move"):
            why = rest[len("refuse next move"):].strip()
            ctl.vm.refuse_next = why or "injected by 'sim refuse next move'"
            return "Next move will be refused"
        if low == "state":
            return ctl.state_json()
        if low == "events":
            return json.dumps(ctl.events[-20:])
        if low.startswith("set q "):
            try:
                q = np.array([float(x) for x in rest[6:].replace(" ", "").split(",")])
            except ValueError:
                return "error: sim set q needs 6 comma-separated joint angles (rad)"
            if q.shape != (6,) or not ur5.within_joint_limits(q):
                return "error: sim set q needs 6 joint angles within +-2 pi"
            if ctl.arm.moving:
                return "error: arm is moving"
            ctl.arm.teleport(q)
            return "ok"
        return self.SIM_HELP

    # -- main loop --------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        if self._snap is None:
            self._snap = self.ctl.snapshot()
        return self._snap

    def _io(self, timeout: float) -> None:
        for key, mask in self.sel.select(timeout):
            tag, obj = key.data
            if tag == "listen":
                self._accept(obj)
            else:
                conn: Conn = obj
                if mask & selectors.EVENT_READ and not conn.closed:
                    try:
                        data = conn.sock.recv(65536)
                    except (BlockingIOError, InterruptedError):
                        data = None
                    except OSError:
                        data = b""
                    if data == b"":
                        conn.close()
                        continue
                    if data:
                        try:
                            conn.on_data(data)
                        except Exception:  # one bad client must not take the controller down
                            log.exception("error handling data from a client; closing it")
                            conn.close()
                            continue
                if mask & selectors.EVENT_WRITE and not conn.closed:
                    conn.flush()

    def run(self, stop: StopFlag, on_tick: Callable[[int], None]) -> None:
        next_tick = time.monotonic()
        while not stop:
            now = time.monotonic()
            wait = next_tick - now
            if wait > 0.0012:
                self._io(wait - 0.001)  # epoll rounds to ms: leave the last ms to a fine sleep
                continue
            if wait > 0:
                self._io(0)
                rem = next_tick - time.monotonic()
                if rem > 0:
                    time.sleep(rem)
            if self.bus is not None:
                # ESTOP is read once a cycle (a real UR samples its E-stop input each cycle too); woken by
                # every datagram, the emulator spent its time on the whole group's ~3,000 messages/s.
                self.bus.drain(1_000_000)
            self.ctl.tick()
            self._snap = None
            now = time.monotonic()
            for c in list(self.conns):
                if isinstance(c, RTDEConn):
                    c.maybe_stream(now, self.snapshot)
            on_tick(self.ctl.ticks)
            next_tick += self.ctl.dt
            if now - next_tick > 0.05:  # stalled (machine busy): resume without a burst
                self.late_ticks += 1
                next_tick = now + self.ctl.dt

    def close(self) -> None:
        for c in list(self.conns):
            c.close()
        for s in self.listeners:
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()


# ============================================================================== main ========
def _floats(n: int) -> Callable[[str], list[float]]:
    def parse(text: str) -> list[float]:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x]
        if len(vals) != n:
            raise ValueError(f"expected {n} comma-separated numbers, got {len(vals)}")
        return vals

    parse.__name__ = f"{n} comma-separated numbers"
    return parse


def build_parser() -> Any:
    ap = base_parser("Emulated UR5 controller (dashboard, RTDE, script ports) for the real ur_rtde",
                     "ur_emulator")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (127.x.x.x only by default)")
    ap.add_argument("--allow-non-loopback", action="store_true",
                    help="allow binding a non-loopback address (serves a real network: only on purpose)")
    ap.add_argument("--dashboard-port", type=int, default=29999)
    ap.add_argument("--rtde-port", type=int, default=30004)
    ap.add_argument("--script-port", type=int, default=30003)
    ap.add_argument("--publish-sim", action="store_true", help="publish SIM_ARM (sim_arm_t) at 125 Hz")
    ap.add_argument("--sim-rate", type=float, default=125.0, help="SIM_ARM rate, Hz (divides the cycle rate)")
    ap.add_argument("--cycle-hz", type=float, default=TICK_HZ,
                    help="control cycle and fastest RTDE rate: 500 (e-Series, default) or 125 (CB-series UR5)")
    ap.add_argument("--ignore-estop", action="store_true",
                    help="do not act on LCM ESTOP, as a real UR controller (which hears no LCM): only the "
                    "client's stopL over RTDE stops the arm (to test and measure that path)")
    ap.add_argument("--no-lcm", action="store_true",
                    help="no LCM at all (no ESTOP, no heartbeat, no SIM_ARM)")
    ap.add_argument("--home-q", type=_floats(6), default=list(ur5.HOME_Q), help="start joints, rad")
    ap.add_argument("--tcp", type=_floats(6), default=[0.0] * 6,
                    help="initial TCP offset x,y,z,rx,ry,rz in the flange frame (setTcp changes it)")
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
    from gentlegrasp.bus import now_utime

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
    stop = StopFlag().install()
    ctl = Controller(args)
    bus = hb = None
    if not args.no_lcm:
        import gentlegrasp_msgs as msgs
        from gentlegrasp.bus import Bus, BusError
        from gentlegrasp.channels import ESTOP, SIM_ARM
        from gentlegrasp.estop import EstopLatch
        from gentlegrasp.runtime import Heartbeat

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
    log.info("UR5 emulator on %s: dashboard %d, RTDE %d, script %d%s", args.host, args.dashboard_port,
             args.rtde_port, args.script_port, ", publishing SIM_ARM" if args.publish_sim else "")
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
