"""The dashboard server's replies (port 29999, one text line per command), plus the emulator-only
``sim ...`` commands that inject faults and read the emulator's state."""

from __future__ import annotations

import json
import re
from typing import TYPE_CHECKING

import numpy as np

from gentlegrasp.arm import ur5

if TYPE_CHECKING:
    from gentlegrasp.sim.ur.controller import Controller

SIM_HELP = (
    "sim commands: 'sim protective stop [reason]', 'sim refuse next move [reason]', "
    "'sim fail next move [after S] [reason]', 'sim remote control on|off', "
    "'sim state', 'sim set q q1,q2,q3,q4,q5,q6', 'sim events'"
)


class Dashboard:
    def __init__(self, ctl: Controller) -> None:
        self.ctl = ctl

    def reply(self, cmd: str) -> str:
        ctl = self.ctl
        low = cmd.lower()
        if low.startswith("sim"):
            return self._sim(cmd[3:].strip())
        if low == "polyscopeversion":
            return ctl.model.polyscope
        if low == "get serial number":
            return ctl.model.serial
        if low == "get robot model":
            return "UR5"  # the dashboard names the size only, UR5 for the CB3 and the e-Series alike
        if low == "is in remote control" and ctl.model.has_remote_control:
            return "true" if ctl.remote_control else "false"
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
        if low.startswith("fail next move"):
            m = re.fullmatch(r"fail next move(?:\s+after\s+([0-9.]+)\s*s?)?\s*(.*)", rest, re.IGNORECASE | re.DOTALL)
            if m is None:
                return "error: sim fail next move [after S] [reason]"
            after = float(m.group(1)) if m.group(1) else 0.0
            why = m.group(2).strip() or "injected by 'sim fail next move'"
            ctl.vm.fail_next = (after, f"runtime error during the move: {why}")
            return f"Next move will fail {after:g} s after it starts"
        if low.startswith("remote control"):
            arg = low[len("remote control"):].strip()
            if not ctl.model.has_remote_control:
                return "error: remote control exists on PolyScope 5.6+ (start with --model UR5e)"
            if arg not in ("on", "off"):
                return "error: sim remote control on|off"
            ctl.remote_control = arg == "on"
            return f"Remote control {arg}"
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
        return SIM_HELP
