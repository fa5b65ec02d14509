"""The UR controller emulator driven by the REAL ur_rtde package (RTDEReceiveInterface,
RTDEControlInterface, DashboardClient, RTDEIOInterface), the emulator in its own process on its
own loopback address per test."""

from __future__ import annotations

import itertools
import json
import math
import os
import socket
import time
from pathlib import Path

import dashboard_client
import numpy as np
import pytest
import rtde_control
import rtde_io
import rtde_receive

import gentlegrasp_msgs as msgs
from gentlegrasp.arm import ur5
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import ESTOP, SIM_ARM
from gentlegrasp.sim import ur_emulator

_addr = itertools.count(2)
_net = 10 + os.getpid() % 200


def _next_host() -> str:
    return f"127.0.{_net}.{next(_addr)}"


def _dash(host: str, line: str) -> str:
    """One dashboard command over a raw socket (for the emulator's own 'sim' commands)."""
    with socket.create_connection((host, 29999), timeout=3) as s:
        f = s.makefile("rw", newline="\n")
        f.readline()  # banner
        f.write(line + "\n")
        f.flush()
        return f.readline().strip()


@pytest.fixture
def emulator(procs, tmp_path: Path):
    """start(*extra_args) -> host: an emulator subprocess on a fresh 127.0.x.y, ready to serve."""

    def start(*extra: str, publish_sim: bool = False, host: str | None = None) -> str:
        host = host or _next_host()
        args = ["--unlock-delay", "0", *extra]
        if publish_sim:
            args.append("--publish-sim")
        procs.ur_emulator(host, tmp_path / f"emu-{host}.log", *args, ready_s=10.0)
        return host

    return start


class Robot:
    """The three ur_rtde interfaces a client uses, disconnected at the end."""

    def __init__(self, host: str) -> None:
        self.r = rtde_receive.RTDEReceiveInterface(host)
        self.c = rtde_control.RTDEControlInterface(host)

    def close(self) -> None:
        self.c.disconnect()
        self.r.disconnect()

    def wait_steady(self, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if max(abs(v) for v in self.r.getActualQd()) < 1e-9 and self.c.isSteady():
                return
            time.sleep(0.01)
        raise AssertionError("arm did not come to rest")


@pytest.fixture
def robot(emulator):
    robots: list[Robot] = []

    def make(*extra: str, **kw) -> tuple[str, Robot]:
        host = emulator(*extra, **kw)
        rb = Robot(host)
        robots.append(rb)
        return host, rb

    yield make
    for rb in robots:
        rb.close()


def _eventually(cond, timeout: float = 0.5) -> bool:
    """The receive interface reads its own RTDE connection: a state the control interface has just seen
    reaches it a package or so later (polled here; what the controller holds is read with 'sim state')."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def _assert_pose_consistent(rb: Robot, model: ur5.ArmModel = ur5.UR5, tcp=None) -> None:
    q = np.array(rb.r.getActualQ())
    pose = np.array(rb.r.getActualTCPPose())
    np.testing.assert_allclose(ur5.fk(q, tcp, model), ur5.pose_to_matrix(pose), atol=1e-9)


def test_refuses_non_loopback_bind():
    assert ur_emulator.main(["--host", "0.0.0.0", "--no-lcm"]) == 2
    assert ur_emulator.main(["--host", "10.1.2.3", "--no-lcm"]) == 2
    with pytest.raises(ValueError, match="loopback"):
        ur_emulator.check_bind_address("192.168.1.5")
    assert ur_emulator.check_bind_address("127.0.0.9") == "127.0.0.9"


@pytest.mark.parametrize("model, version", [("UR5", "3.15.8"), ("UR5e", "5.11.0")])
def test_receive_dashboard_and_blocking_moves(robot, model, version):
    host, rb = robot("--model", model)
    kin = ur5.MODELS[model]
    db = dashboard_client.DashboardClient(host)
    db.connect()
    assert db.isConnected()
    assert version in db.polyscopeVersion()
    assert db.getRobotModel() == "UR5"  # the dashboard names the size only
    assert db.isInRemoteControl() == (model == "UR5e")  # ur_rtde: False on PolyScope < 5.6 (no such command)
    assert db.safetymode() == "Safetymode: NORMAL"
    db.disconnect()

    np.testing.assert_allclose(rb.r.getActualQ(), ur5.HOME_Q, atol=1e-12)
    _assert_pose_consistent(rb, kin)

    # Blocking moveL 6 cm down at 0.3 m/s, 1.5 m/s^2: d/v + v/a = 0.2 + 0.2 s
    start = np.array(rb.r.getActualTCPPose())
    target = start.copy()
    target[2] -= 0.06
    t0 = time.monotonic()
    assert rb.c.moveL(target.tolist(), 0.3, 1.5) is True
    elapsed = time.monotonic() - t0
    assert elapsed >= 0.38, elapsed  # it returned only after the motion (no timing upper bound: see tools/)
    np.testing.assert_allclose(ur5.pose_to_matrix(rb.r.getActualTCPPose()), ur5.pose_to_matrix(target), atol=1e-9)
    _assert_pose_consistent(rb, kin)

    # Blocking moveJ: the leading joint moves 0.4 rad at 1.05 rad/s, 1.4 rad/s^2
    q1 = ur5.HOME_Q + np.array([0.4, 0.1, -0.2, 0.0, 0.1, 0.3])
    assert rb.c.moveJ(q1.tolist(), 1.05, 1.4) is True
    np.testing.assert_allclose(_state(host)["q"], q1, atol=1e-9)  # arrived when the call returned
    assert _eventually(lambda: np.allclose(rb.r.getActualQ(), q1, rtol=0, atol=1e-12))
    _assert_pose_consistent(rb, kin)
    np.testing.assert_allclose(rb.c.getForwardKinematics(), rb.r.getActualTCPPose(), atol=1e-9)


def test_async_moves_progress_and_stop(robot):
    host, rb = robot()
    start = np.array(rb.r.getActualTCPPose())
    target = start.copy()
    target[1] += 0.10
    assert rb.c.moveL(target.tolist(), 0.1, 1.0, True) is True  # 1.0 + 0.1 s of motion
    deadline = time.monotonic() + 1  # the move thread writes the progress after the call returned
    while rb.c.getAsyncOperationProgress() < 0 and time.monotonic() < deadline:
        time.sleep(0.002)
    assert rb.c.getAsyncOperationProgress() >= 0  # running
    time.sleep(0.15)
    mid = np.array(rb.r.getActualTCPPose())
    assert start[1] < mid[1] < target[1]
    deadline = time.monotonic() + 3
    while rb.c.getAsyncOperationProgress() >= 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rb.c.getAsyncOperationProgress() < 0  # finished
    np.testing.assert_allclose(rb.r.getActualTCPPose()[:3], target[:3], atol=1e-9)

    # Async moveJ, stopped half-way by stopL: the arm brakes and stays short of the target
    q1 = np.array(rb.r.getActualQ()) + np.array([0.6, 0, 0, 0, 0, 0])
    assert rb.c.moveJ(q1.tolist(), 0.5, 1.0, True) is True
    time.sleep(0.4)
    rb.c.stopL(2.0)
    rb.wait_steady()
    q_end = np.array(rb.r.getActualQ())
    assert q1[0] - q_end[0] > 0.1
    assert rb.c.getAsyncOperationProgress() < 0
    _assert_pose_consistent(rb)


def test_speedl_then_stopl(robot):
    host, rb = robot()
    p0 = np.array(rb.r.getActualTCPPose())
    assert rb.c.speedL([0.05, 0.0, 0.0, 0.0, 0.0, 0.0], 0.5, 0.0) is True
    time.sleep(0.5)
    speed = np.array(rb.r.getActualTCPSpeed())
    np.testing.assert_allclose(speed, [0.05, 0, 0, 0, 0, 0], atol=1e-6)
    rb.c.stopL(1.0)
    rb.wait_steady()
    p1 = np.array(rb.r.getActualTCPPose())
    moved = p1[:3] - p0[:3]
    assert moved[0] > 0.015 and abs(moved[1]) < 1e-6 and abs(moved[2]) < 1e-6  # straight along +x
    np.testing.assert_allclose(p1[3:], p0[3:], atol=1e-6)  # orientation kept
    _assert_pose_consistent(rb)
    # speedStop after a second speedL also brings the arm to rest
    assert rb.c.speedL([0.0, -0.03, 0.0, 0.0, 0.0, 0.0], 0.5, 0.0) is True
    time.sleep(0.2)
    rb.c.speedStop(1.0)
    rb.wait_steady()
    rb.c.stopScript()
    assert not rb.c.isProgramRunning()
    assert rb.c.moveL(list(p0), 0.25, 1.2) is False  # no program: commands are refused


def test_protective_stop_refuses_moves_until_unlocked(robot):
    host, rb = robot()
    db = dashboard_client.DashboardClient(host)
    db.connect()
    assert _dash(host, "sim protective stop test") == "Protective stop triggered"
    assert _eventually(rb.r.isProtectiveStopped)
    pose = rb.r.getActualTCPPose()
    target = list(pose)
    target[2] -= 0.02
    assert rb.c.moveL(target, 0.25, 1.2) is False
    np.testing.assert_allclose(rb.r.getActualTCPPose(), pose, atol=1e-12)  # nothing moved
    db.unlockProtectiveStop()
    assert _eventually(lambda: not rb.r.isProtectiveStopped())
    assert rb.c.reuploadScript()
    time.sleep(0.05)
    assert rb.c.moveL(target, 0.25, 1.2) is True
    db.disconnect()


def test_refused_targets_return_false(robot):
    host, rb = robot()
    pose = np.array(rb.r.getActualTCPPose())
    # Outside the emulated workspace (safety limits): protective stop, no motion
    far = pose.copy()
    far[2] = 1.4
    assert rb.c.moveL(far.tolist(), 0.25, 1.2) is False
    assert _state(host)["safety"] == "PROTECTIVE_STOP"
    assert _eventually(rb.r.isProtectiveStopped)
    np.testing.assert_allclose(rb.r.getActualTCPPose(), pose, atol=1e-12)
    assert _dash(host, "unlock protective stop") == "Protective stop releasing"
    assert rb.c.reuploadScript()
    time.sleep(0.05)
    # Inside the box but out of the arm's reach: no inverse kinematics, the program stops
    unreachable = pose.copy()
    unreachable[:3] = [-0.2, -0.15, 0.95]
    state = json.loads(_dash(host, "sim state"))
    assert state["runtime_state"] == 2
    assert rb.c.moveL(unreachable.tolist(), 0.25, 1.2) is False
    state = json.loads(_dash(host, "sim state"))
    assert state["runtime_state"] == 1 and "inverse kinematics" in state["last_error"]
    assert not rb.r.isProtectiveStopped()
    assert rb.c.reuploadScript()
    time.sleep(0.05)
    # An injected refusal of the next move
    assert _dash(host, "sim refuse next move test") == "Next move will be refused"
    near = pose.copy()
    near[0] += 0.01
    assert rb.c.moveL(near.tolist(), 0.25, 1.2) is False
    assert rb.c.reuploadScript()
    time.sleep(0.05)
    assert rb.c.moveL(near.tolist(), 0.25, 1.2) is True


def test_triggered_protective_stop_and_io(robot):
    host, rb = robot()
    io = rtde_io.RTDEIOInterface(host)
    assert io.setStandardDigitalOut(3, True)
    time.sleep(0.05)
    assert rb.r.getActualDigitalOutputBits() & (1 << 3)
    assert io.setStandardDigitalOut(3, False)
    time.sleep(0.05)
    assert not rb.r.getActualDigitalOutputBits() & (1 << 3)
    io.disconnect()
    rb.c.triggerProtectiveStop()
    assert _eventually(rb.r.isProtectiveStopped)
    assert rb.c.moveJ(list(ur5.HOME_Q), 1.0, 1.0) is False


def test_estop_over_lcm_stops_motion_and_sim_arm_follows(robot, lcm_url):
    bus = Bus(lcm_url)
    got: list = []
    bus.subscribe(SIM_ARM, msgs.sim_arm_t, lambda m, ch, t: got.append(m))
    bus.start_thread()
    host, rb = robot(publish_sim=True)
    start = np.array(rb.r.getActualTCPPose())
    target = start.copy()
    target[0] += 0.2
    assert rb.c.moveL(target.tolist(), 0.25, 1.0, True)
    time.sleep(0.3)
    e = msgs.estop_t()
    e.utime, e.engaged, e.source, e.reason = now_utime(), True, "test", "button"
    bus.publish(ESTOP, e)
    time.sleep(0.15)
    assert rb.r.isEmergencyStopped()
    stopped_at = np.array(rb.r.getActualTCPPose())
    assert start[0] < stopped_at[0] < target[0] - 0.05
    time.sleep(0.1)
    np.testing.assert_allclose(rb.r.getActualTCPPose(), stopped_at, atol=1e-12)
    assert rb.c.moveL(start.tolist(), 0.25, 1.0) is False
    # SIM_ARM followed the arm at about 125 Hz and reports the stop
    time.sleep(0.2)
    assert len(got) > 60
    last = got[-1]
    assert last.protective_stop
    np.testing.assert_allclose(last.tcp_pose, stopped_at, atol=1e-9)
    np.testing.assert_allclose(ur5.fk(last.q), ur5.pose_to_matrix(last.tcp_pose), atol=1e-9)
    xs = [m.tcp_pose[0] for m in got]
    assert max(xs) - min(xs) > 0.02  # it saw the motion
    e.engaged = False
    bus.publish(ESTOP, e)
    time.sleep(0.1)
    assert not rb.r.isEmergencyStopped()
    assert rb.c.reuploadScript()
    time.sleep(0.05)
    assert rb.c.moveL(start.tolist(), 0.5, 2.0) is True
    assert math.isclose(rb.r.getActualTCPPose()[0], start[0], abs_tol=1e-9)
    bus.close()


def _state(host: str) -> dict:
    return json.loads(_dash(host, "sim state"))


def test_async_progress_is_written_by_the_move_thread_after_the_call_returns(robot):
    """ur_rtde's script hands an async move to its move_thread, which writes the progress register on its
    first line, after the call has returned: right after moveL(..., True) the progress still reads < 0 and
    the arm has not moved (widened here to 0.2 s; one control cycle by default)."""
    host, rb = robot("--async-start-delay", "0.2")
    start = np.array(rb.r.getActualTCPPose())
    target = start.copy()
    target[1] += 0.05
    before = rb.c.getAsyncOperationProgressEx()
    assert rb.c.moveL(target.tolist(), 0.25, 1.0, True) is True
    assert rb.c.getAsyncOperationProgress() < 0  # not started yet
    assert not rb.c.getAsyncOperationProgressEx().isAsyncOperationRunning()
    np.testing.assert_allclose(rb.r.getActualTCPPose(), start, atol=1e-12)
    deadline = time.monotonic() + 2
    while rb.c.getAsyncOperationProgress() < 0:
        assert time.monotonic() < deadline, "the move thread never started"
        time.sleep(0.002)
    st = rb.c.getAsyncOperationProgressEx()
    assert st.isAsyncOperationRunning() and st.operationId() == (before.operationId() + 1) % 128
    while rb.c.getAsyncOperationProgressEx().isAsyncOperationRunning():
        assert time.monotonic() < deadline + 2
        time.sleep(0.005)
    np.testing.assert_allclose(rb.r.getActualTCPPose()[:3], target[:3], atol=1e-9)


def test_async_move_that_fails_later_stops_the_program(robot):
    """The async call returns True once the move thread is spawned; what the thread then finds (no inverse
    kinematics on the line, the safety limits, a runtime error on the way) stops the program afterwards.
    The thread dies with the program, so the progress register keeps saying 'running'."""
    host, rb = robot()
    pose = np.array(rb.r.getActualTCPPose())
    unreachable = pose.copy()
    unreachable[:3] = [-0.2, -0.15, 0.95]  # inside the box, out of reach
    assert rb.c.moveL(unreachable.tolist(), 0.25, 1.2, True) is True
    time.sleep(0.1)
    assert not rb.c.isProgramRunning()
    assert rb.r.getRuntimeState() == 1 and "inverse kinematics" in _state(host)["last_error"]
    assert rb.c.getAsyncOperationProgressEx().isAsyncOperationRunning()  # stale: nobody wrote 'finished'
    np.testing.assert_allclose(rb.r.getActualTCPPose(), pose, atol=1e-12)
    assert rb.c.moveL(pose.tolist(), 0.25, 1.2, True) is False  # no program: refused at once

    assert rb.c.reuploadScript()
    time.sleep(0.05)
    assert not rb.c.getAsyncOperationProgressEx().isAsyncOperationRunning()  # a new program resets it
    far = pose.copy()
    far[2] = 1.4  # outside the safety box: a protective stop, after the call returned
    assert rb.c.moveL(far.tolist(), 0.25, 1.2, True) is True
    time.sleep(0.1)
    assert rb.r.isProtectiveStopped() and not rb.c.isProgramRunning()
    assert _dash(host, "unlock protective stop") == "Protective stop releasing"

    assert rb.c.reuploadScript()
    time.sleep(0.05)
    assert _dash(host, "sim fail next move after 0.2 joint limit").startswith("Next move will fail")
    target = pose.copy()
    target[0] += 0.15
    assert rb.c.moveL(target.tolist(), 0.25, 1.2, True) is True
    time.sleep(0.6)
    assert not rb.c.isProgramRunning() and "joint limit" in _state(host)["last_error"]
    assert not _state(host)["moving"]
    stopped = np.array(rb.r.getActualTCPPose())
    assert pose[0] + 0.01 < stopped[0] < target[0] - 0.03  # it moved, then the program stopped it


CLIENT = r"""
import sys, time
import rtde_control, rtde_receive
host, watchdog_hz, mode = sys.argv[1], float(sys.argv[2]), sys.argv[3]
c = rtde_control.RTDEControlInterface(host)
r = rtde_receive.RTDEReceiveInterface(host)
if watchdog_hz > 0:
    c.setWatchdog(watchdog_hz)
q = r.getActualQ()
q[0] += 1.0
assert c.moveJ(q, 0.5, 1.0, True)
print("moving", flush=True)
if mode == "disconnect":
    c.disconnect()
    r.disconnect()
    print("disconnected", flush=True)
while True:
    if watchdog_hz > 0 and mode != "disconnect":
        c.kickWatchdog()
    time.sleep(0.01)
"""


def test_only_the_watchdog_stops_the_arm_when_the_client_goes(emulator, procs):
    """A client that disconnects or dies leaves the program and the arm running; only ur_rtde's watchdog
    (setWatchdog + kickWatchdog: rtde_set_watchdog(..., "stop") in the script) stops them."""
    import signal

    host = emulator()
    q0 = np.array(_state(host)["q"])
    goal = q0[0] + 1.0  # 2.5 s at 0.5 rad/s

    def client(watchdog_hz: float, mode: str):  # noqa: ANN202
        p = procs.start("-c", CLIENT, host, str(watchdog_hz), mode)
        line = p.stdout.readline().decode()
        assert line.strip() == "moving", line + p.stdout.read().decode()
        return p

    def reset() -> None:
        deadline = time.monotonic() + 10
        while _state(host)["moving"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert _dash(host, "sim set q " + ",".join(map(str, q0))) == "ok"

    p = client(0.0, "disconnect")  # disconnect() does not stop the script
    assert p.stdout.readline().decode().strip() == "disconnected"
    time.sleep(0.3)
    st = _state(host)
    assert st["moving"] and st["runtime_state"] == 2
    os.kill(p.pid, signal.SIGKILL)
    reset()

    p = client(0.0, "kill")  # killed without a watchdog: the move goes on to its end
    time.sleep(0.3)
    os.kill(p.pid, signal.SIGKILL)
    time.sleep(0.5)
    assert _state(host)["moving"]
    reset()
    assert abs(_state(host)["q"][0] - q0[0]) < 1e-9

    p = client(5.0, "kill")  # with the watchdog at 5 Hz: the program stops 0.2 s after the last kick
    time.sleep(0.5)
    os.kill(p.pid, signal.SIGKILL)
    killed = time.monotonic()
    while _state(host)["moving"]:
        assert time.monotonic() - killed < 1.0, "the arm kept moving after its client died"
        time.sleep(0.01)
    st = _state(host)
    assert st["runtime_state"] == 1 and "watchdog" in st["last_error"]
    assert st["q"][0] < goal - 0.3


@pytest.mark.parametrize("model", ["UR5", "UR5e"])
def test_controller_inverse_kinematics_with_the_active_tcp(robot, model):
    """getInverseKinematics / moveJ_IK solve with the controller's own kinematics and the TCP set by setTcp;
    the TCP lasts as long as the program (a new one starts with the installation's)."""
    kin = ur5.MODELS[model]
    host, rb = robot("--model", model)
    tcp = [0.01, -0.02, 0.12, 0.0, 0.0, 0.3]
    assert rb.c.setTcp(tcp)
    np.testing.assert_allclose(rb.c.getTCPOffset(), tcp, atol=1e-12)
    _assert_pose_consistent(rb, kin, tcp)
    home = np.array(rb.r.getActualTCPPose())
    goal = home.copy()
    goal[:3] += [0.05, 0.08, -0.04]
    q = np.array(rb.c.getInverseKinematics(goal.tolist(), list(rb.r.getActualQ())))
    np.testing.assert_allclose(ur5.fk(q, tcp, kin), ur5.pose_to_matrix(goal), atol=1e-9)
    other = ur5.UR5E if kin is ur5.UR5 else ur5.UR5
    assert np.linalg.norm(ur5.fk(q, tcp, other)[:3, 3] - goal[:3]) > 0.01  # the models really differ
    assert rb.c.moveJ_IK(goal.tolist(), 1.0, 1.4) is True
    np.testing.assert_allclose(ur5.pose_to_matrix(rb.r.getActualTCPPose()), ur5.pose_to_matrix(goal), atol=1e-9)
    np.testing.assert_allclose(rb.r.getActualQ(), q, atol=1e-9)
    assert rb.c.getInverseKinematics([1.5, 0.0, 0.3, 0.0, 3.14, 0.0]) == []  # no solution: a runtime error
    assert not rb.c.isProgramRunning()
    assert rb.c.reuploadScript()
    time.sleep(0.05)
    np.testing.assert_allclose(rb.c.getTCPOffset(), [0.0] * 6, atol=1e-12)  # the installation's TCP again


def test_e_series_in_local_control_refuses_the_control_interface(emulator):
    """PolyScope 5.6+ in Local Control: ur_rtde's control interface refuses a non-local host, and the robot
    does not run programs sent over the network (so from localhost ur_rtde times out instead)."""
    host = emulator("--model", "UR5e", "--remote-control", "off")
    db = dashboard_client.DashboardClient(host)
    db.connect()
    assert not db.isInRemoteControl()
    with pytest.raises(RuntimeError, match="remote control"):
        rtde_control.RTDEControlInterface(host)
    r = rtde_receive.RTDEReceiveInterface(host)  # reading is allowed
    assert r.getRuntimeState() == 1
    assert _dash(host, "sim remote control on") == "Remote control on"  # switched on the pendant
    assert db.isInRemoteControl()
    c = rtde_control.RTDEControlInterface(host)
    assert c.isProgramRunning()
    c.disconnect()
    r.disconnect()
    db.disconnect()


def test_local_control_from_localhost_times_out(emulator):
    """From 127.0.0.1 ur_rtde skips the Remote Control check; the robot ignores the uploaded script and
    ur_rtde gives up after 5 s (what a client on the robot's own host would see)."""
    host = "127.0.0.1"
    try:
        socket.create_connection((host, 29999), timeout=0.2).close()
        pytest.skip("something already serves 127.0.0.1:29999 (run in tools/netns.sh)")
    except OSError:
        pass
    emulator("--model", "UR5e", "--remote-control", "off", host=host)
    with pytest.raises(RuntimeError, match="Failed to start control script"):
        rtde_control.RTDEControlInterface(host)
    assert "ignored: local control" in _dash(host, "sim events")


def test_the_arms_pose_follows_its_joints_and_tcp() -> None:
    """The emulator computes the TCP pose (and the elbow) once per arm transform (the state stream and
    SIM_ARM read them every cycle): they must still follow every move, teleport and TCP change, and stand
    still at rest."""
    from gentlegrasp.sim.ur.arm import Arm

    q0 = np.array([-0.3, -1.6, 1.6, -1.57, -1.57, 0.0])
    arm = Arm(q0, ur5.Workspace.for_model(ur5.UR5), np.zeros(6))

    def expect() -> np.ndarray:
        return ur5.matrix_to_pose(ur5.fk(arm.q, arm.tcp, arm.model))

    assert np.allclose(arm.pose, expect())
    p_rest = arm.pose
    arm.step(0.008)
    assert arm.pose is p_rest  # at rest: the same pose, not recomputed
    target = ur5.pose_to_matrix(p_rest + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert arm.move_l(target, 0.25, 1.2)[0] == ""
    seen = []
    for _ in range(200):
        arm.step(0.008)
        assert np.allclose(arm.pose, expect(), atol=1e-12)
        assert np.allclose(arm.elbow, ur5.fk_frames(arm.q, arm.model)[2][:3, 3], atol=1e-12)
        seen.append(arm.pose[0])
    assert seen[-1] == pytest.approx(p_rest[0] + 0.05, abs=1e-6) and len(set(seen)) > 10
    before = arm.pose
    arm.set_tcp(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
    assert np.allclose(arm.pose, expect()) and not np.allclose(arm.pose, before)
    arm.teleport(q0)
    assert np.allclose(arm.pose, expect())


def test_a_data_package_packs_every_field_at_its_width_with_its_values() -> None:
    """The packer lays the unchanging fields out once per recipe and fills in the rest each cycle: the
    body must equal every field of the recipe packed in order from this cycle's values, and every
    output variable the emulator names must have a value (unchanging or per cycle, not both)."""
    import struct

    from gentlegrasp.sim.ur.cli import build_parser
    from gentlegrasp.sim.ur.controller import STATIC_OUTPUTS, Controller
    from gentlegrasp.sim.ur.rtde import FMT, OUTPUT_TYPES
    from gentlegrasp.sim.ur.server import OutputPacker

    ctl = Controller(build_parser().parse_args(["--no-lcm"]))
    snap = ctl.snapshot()
    named = [n for n in OUTPUT_TYPES if not n[-1].isdigit() or "registers" in n]
    assert not [n for n in named if (n in snap) == (n in STATIC_OUTPUTS)]
    ctl.regs.out_int[5], ctl.regs.out_double[2] = 7, 0.25
    ctl.arm.step(0.008)
    ctl.tick()
    recipe = ["timestamp", "actual_q", "joint_temperatures", "output_int_register_5", "robot_mode",
              "actual_TCP_pose", "output_double_register_2", "joint_mode", "payload_cog", "runtime_state"]
    types = [OUTPUT_TYPES[n] for n in recipe]
    snap = ctl.snapshot()
    body = OutputPacker(ctl, recipe, types).pack(snap)
    every = dict(STATIC_OUTPUTS, **snap)
    expected = struct.pack(">B", 1)
    for name, t in zip(recipe, types, strict=True):
        value = ctl.value_getter(name)(every)
        expected += struct.pack(">" + FMT[t], *(value if isinstance(value, list | tuple) else [value]))
    assert body == expected
    fields = struct.unpack(">B" + "".join(FMT[t] for t in types), body)
    assert fields[1] == pytest.approx(ctl.timestamp()) and fields[14] == 7 and 0.25 in fields
    assert list(fields[2:8]) == ctl.arm.q.tolist()
