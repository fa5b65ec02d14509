"""The UR controller over ur_rtde, as the executive uses it: connect, identify, set up each control program,
judge async moves and the robot's state, stop, reconnect.

Against the controller as it is: an async move counts as done only once seen started and then ended
(AsyncMotion); the control program and the safety mode are checked every tick; the TCP is set on every
new program; the RTDE watchdog, when armed, stops the arm when the executive dies or hangs, which nothing
else on the controller does. ur_rtde blocks for good, holding the GIL, when a command finds its
connection gone: commands are only sent on a connected link.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.node.runtime import Heartbeat, StopFlag, set_timer_slack

log = logging.getLogger("executive")
HB = msgs.heartbeat_t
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


def receive_thread_slack_ns(identity: str, receive_hz: float) -> int:
    """Timer slack for ur_rtde's receive threads: 0.4 of the controller's RTDE period (CB3 125 Hz: 3.2 ms;
    e-Series 500 Hz, or --receive-hz above it: 0.8 ms or less).

    Each thread tests its socket and, with nothing there, sleeps 0.1 ms, in a loop: thousands of wake-ups a
    second whatever the stream's rate, each of which costs a virtual machine tens of us of CPU
    (docs/perf-system.md). With slack the sleeps end up to that much later; at 0.4 of a period a thread
    still looks at its socket at least twice per package, so a package waits at most 0.4 of a period."""
    stream_hz = max(receive_hz, 500.0 if "e-Series" in identity else 125.0)
    return int(0.4e9 / stream_hz)


def connect(host: str, stop: StopFlag, hb: Heartbeat, timeout_s: float, receive_hz: float,
            slack_ns: int | None = None):
    """Connect ur_rtde receive + control interfaces, retrying until timeout; clear error otherwise.
    Returns (receive, control, what the controller says it is). Before the interfaces start their
    threads, this thread's timer slack is set to slack_ns, or with None to the controller's own
    (receive_thread_slack_ns, once its identity is known); ur_rtde's threads inherit it, and so do those
    its reconnects start from this thread. 0: the kernel's default."""
    import rtde_control
    import rtde_receive

    end = time.monotonic() + timeout_s
    last = ""
    while not stop and time.monotonic() < end:
        try:
            identity = arm_identity(host)
            set_timer_slack(receive_thread_slack_ns(identity, receive_hz) if slack_ns is None else slack_ns)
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


@dataclass
class AsyncMotion:
    """One asynchronous ur_rtde move, judged from the control script's async progress register
    (getAsyncOperationProgressEx: operation id, running bit).

    The script hands the move to its move thread, which writes the register on its first line, after the
    call has returned: right after the call the register still shows the previous operation, so "not
    running" then does not mean "done". Started = a new operation id, or running where nothing ran before
    the call; done = started, then not running (a move that started and ended between two looks counts
    too: its operation id changed)."""

    op_before: int  # operation id read just before the call
    running_before: bool
    started: bool = False
    done: bool = False

    def update(self, op_id: int, running: bool) -> None:
        if not self.started and (op_id != self.op_before or (running and not self.running_before)):
            self.started = True
        if self.started and not running:
            self.done = True
