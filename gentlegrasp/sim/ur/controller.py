"""The emulated controller: arm, registers, safety and program together, stepped once per control cycle,
and what the model says about the controller (arm kinematics, software version, cycle rate)."""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from gentlegrasp.arm import ur5
from gentlegrasp.sim.ur.arm import Arm
from gentlegrasp.sim.ur.registers import (
    JOINT_RUNNING_MODE,
    ROBOT_MODE_RUNNING,
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    Registers,
    Safety,
)
from gentlegrasp.sim.ur.script import ScriptVM

log = logging.getLogger("ur_emulator")


@dataclass(frozen=True)
class ControllerModel:
    """What a client can read about the robot: its arm, software version and control cycle."""

    arm: ur5.ArmModel
    version: tuple[int, int, int, int]  # the RTDE 'v' reply: major, minor, bugfix, build
    polyscope: str  # the dashboard's PolyscopeVersion reply
    serial: str
    cycle_hz: float  # control cycle and fastest RTDE rate

    @property
    def e_series(self) -> bool:
        return self.version[0] >= 5

    @property
    def has_remote_control(self) -> bool:
        """PolyScope 5.6+: the dashboard answers 'is in remote control' and ur_rtde checks it."""
        return self.version[0] == 5 and self.version[1] > 5


CONTROLLERS = {
    "UR5": ControllerModel(ur5.UR5, (3, 15, 8, 106339), "URSoftware 3.15.8.106339", "2017300001", 125.0),
    "UR5e": ControllerModel(ur5.UR5E, (5, 11, 0, 108249), "URSoftware 5.11.0.108249 (Mar 18 2021)",
                            "20205500001", 500.0),
}


_Z6 = (0.0,) * 6
# Output fields whose values never change in this emulator (no force sensor, joint currents or tool
# I/O; fixed voltages and temperatures): a client's recipe lays them out once, not every cycle.
STATIC_OUTPUTS: dict[str, Any] = {
    "target_current": _Z6, "actual_current": _Z6, "actual_current_as_torque": _Z6,
    "target_moment": _Z6, "actual_moment": _Z6, "joint_control_output": _Z6,
    "actual_TCP_force": _Z6, "ft_raw_wrench": _Z6, "payload_inertia": _Z6,
    "joint_temperatures": (32.0,) * 6, "actual_joint_voltage": (48.0,) * 6,
    "actual_execution_time": 0.3, "actual_momentum": 0.0,
    "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0, "actual_robot_current": 0.6,
    "standard_analog_input0": 0.0, "standard_analog_input1": 0.0,
    "io_current": 0.0, "tool_analog_input0": 0.0, "tool_analog_input1": 0.0,
    "tool_output_current": 0.0, "tool_temperature": 30.0, "payload": 0.0, "tcp_force_scalar": 0.0,
    "actual_robot_energy_consumed": 0.0, "actual_robot_braking_energy_dissipated": 0.0,
    "payload_cog": (0.0, 0.0, 0.0), "elbow_velocity": (0.0, 0.0, 0.0),
    "actual_digital_input_bits": 0, "robot_mode": ROBOT_MODE_RUNNING,
    "joint_mode": (JOINT_RUNNING_MODE,) * 6,
    "analog_io_types": 0, "euromap67_input_bits": 0, "euromap67_output_bits": 0, "tool_mode": 0,
    "tool_analog_input_types": 0, "tool_output_voltage": 0,
    "script_control_line": 0, "tool_output_mode": 0,
    "tool_digital_output0_mode": 0, "tool_digital_output1_mode": 0,
}


class Controller:
    """Everything the controller knows: arm, registers, safety, program; stepped once per cycle."""

    def __init__(self, args: Any) -> None:
        self.model = CONTROLLERS[getattr(args, "model", "UR5")]
        q0 = np.array(args.home_q, float)
        ws = ur5.Workspace.for_model(self.model.arm, tuple(args.workspace[:3]), tuple(args.workspace[3:]))
        self.installation_tcp = np.array(args.tcp, float)  # the default TCP of the installation
        self.arm = Arm(q0, ws, self.installation_tcp, hard_decel=args.hard_decel, model=self.model.arm)
        self.regs = Registers()
        self.safety = Safety()
        cycle_hz = getattr(args, "cycle_hz", None) or self.model.cycle_hz
        self.dt = 1.0 / float(cycle_hz)  # the control cycle
        delay = getattr(args, "async_start_delay", None)
        self.vm = ScriptVM(self, 1 if delay is None else max(1, round(delay / self.dt)))
        self.stop_decel = args.stop_decel
        self.unlock_delay = args.unlock_delay
        self.remote_control = getattr(args, "remote_control", "on") == "on"  # PolyScope 5.6+: Local/Remote
        self.t0 = time.monotonic()
        self.ticks = 0
        self.events: list[str] = []

    # -- program / safety events ------------------------------------------------------------
    @property
    def runtime_state(self) -> int:
        return RUNTIME_PLAYING if self.vm.running else RUNTIME_STOPPED

    @property
    def local_control(self) -> bool:
        """An e-Series in Local Control: programs and script code from the network are not run."""
        return self.model.has_remote_control and not self.remote_control

    def on_program(self, text: str) -> None:
        """A program arrived on the script port."""
        name = re.match(r"\s*def\s+(\w+)", text).group(1)  # type: ignore[union-attr]
        if self.local_control:
            log.warning("program %s ignored: the robot is in Local Control (PolyScope runs programs sent over "
                        "the network only in Remote Control)", name)
            self.events.append(f"program {name} ignored: local control")
            return
        m = re.search(r"# int register offset\n\s*(\d+)", text)
        offset = int(m.group(1)) if m else 0
        if "RTDE Control Script" in text or name == "rtde_control":
            self.vm.stop("replaced by a new program")
            self.start_program(name, offset)
        else:
            # A custom program (sendCustomScript*): not interpreted. Report it done, as ur_rtde's
            # wrapper would, and stop, so the client re-uploads its control script.
            log.warning("program %s is not rtde_control; it is not interpreted (reported done)", name)
            self.vm.stop("replaced by a custom program")
            self.regs.out_int[offset] = 2

    def start_program(self, name: str, offset: int) -> bool:
        if self.safety.stopped:
            log.warning("program %s not started: robot is %s", name, self.safety_name())
            return False
        self.arm.set_tcp(self.installation_tcp)  # set_tcp lasts as long as the program that called it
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
        """The output fields that change, for this cycle (the rest: STATIC_OUTPUTS)."""
        arm, s, regs = self.arm, self.safety, self.regs
        q = arm.q.tolist()
        qd = arm.qd.tolist()
        qdd = arm.qdd.tolist()
        pose = arm.pose.tolist()
        speed = arm.tcp_speed.tolist()
        running = self.vm.running
        return {
            "timestamp": self.timestamp(),
            "target_q": q, "actual_q": q, "target_qd": qd, "actual_qd": qd, "target_qdd": qdd, "actual_qdd": qdd,
            "actual_TCP_pose": pose, "target_TCP_pose": pose, "actual_TCP_speed": speed, "target_TCP_speed": speed,
            "tcp_offset": arm.tcp.tolist(), "speed_scaling": 1.0 if not s.stopped else 0.0,
            "target_speed_fraction": regs.speed_slider,
            "standard_analog_output0": regs.analog_out[0], "standard_analog_output1": regs.analog_out[1],
            "actual_tool_accelerometer": arm.tool_gravity, "elbow_position": arm.elbow,
            "actual_digital_output_bits": regs.digital_out,
            "safety_mode": s.mode, "safety_status": s.mode,
            "runtime_state": self.runtime_state,
            "robot_status_bits": 1 | (2 if running else 0),
            "safety_status_bits": s.status_bits,
            "output_bit_registers0_to_31": regs.out_bits & 0xFFFFFFFF,
            "output_bit_registers32_to_63": regs.out_bits >> 32,
            "input_bit_registers0_to_31": regs.in_bits & 0xFFFFFFFF,
            "input_bit_registers32_to_63": regs.in_bits >> 32,
        }

    @staticmethod
    def static_output(name: str) -> Any:
        """The value of an output field that never changes here, else None."""
        return STATIC_OUTPUTS.get(name)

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
            "model": self.model.arm.name, "remote_control": self.remote_control,
        })

