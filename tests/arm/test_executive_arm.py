"""The executive process against the emulated UR controller behaving as a real one: async progress written
after the call returns, a move that fails after it was accepted, a move that never starts, a killed
executive (the RTDE watchdog), home by the controller's own inverse kinematics with the TCP set on a UR5e,
an e-Series in Local Control. Two processes (emulator, executive) on a private bus, no world."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import rtde_control  # noqa: F401  (ur-rtde is a dependency: a missing one fails here, not skips)

import gentlegrasp_msgs as msgs
from gentlegrasp.arm import ur5
from gentlegrasp.comms.bus import Bus
from gentlegrasp.comms.channels import HANDOVER_STATUS
from gentlegrasp.handover.executive import ExecutiveConfig

S = msgs.handover_status_t
HOME_Q = np.array([-0.325085, -1.703243, 4.177581, -0.903542, -1.570796, -1.245711])  # sim.toml: TCP at home
HOME = np.array(ExecutiveConfig().home)
_addr = iter(range(2, 250))
_net = 10 + (os.getpid() + 77) % 200


def _csv(q) -> str:  # noqa: ANN001
    return ",".join(f"{v:.6f}" for v in q)


def _dash(host: str, line: str) -> str:
    with socket.create_connection((host, 29999), timeout=3) as s:
        f = s.makefile("rw", newline="\n")
        f.readline()
        f.write(line + "\n")
        f.flush()
        return f.readline().strip()


def _state(host: str) -> dict:
    return json.loads(_dash(host, "sim state"))


class Cell:
    """One emulated controller and one executive; HANDOVER_STATUS as the executive publishes it."""

    def __init__(self, procs, tmp: Path, lcm_url: str) -> None:  # noqa: ANN001
        self.procs, self.tmp = procs, tmp
        self.host = f"127.0.{_net}.{next(_addr)}"
        self.bus = Bus(lcm_url)
        self.statuses: list[msgs.handover_status_t] = []
        self.bus.subscribe(HANDOVER_STATUS, msgs.handover_status_t, lambda m, c, r: self.statuses.append(m))
        self.exe: subprocess.Popen | None = None

    def emulator(self, *extra: str) -> None:
        self.procs.ur_emulator(self.host, self.tmp / "emulator.log", "--no-lcm", "--unlock-delay", "0", *extra)

    def executive(self, *extra: str) -> subprocess.Popen:
        log = open(self.tmp / "executive.log", "w")  # noqa: SIM115
        self.exe = self.procs.start("-m", "procs.executive", "--robot-host", self.host, "--trials", "1",
                                    "--rate", "100", *extra, stdout=log, stderr=subprocess.STDOUT)
        return self.exe

    def log(self) -> str:
        return (self.tmp / "executive.log").read_text()

    def wait(self, cond, timeout: float, what: str):  # noqa: ANN001, ANN201
        deadline = time.monotonic() + timeout
        while True:
            got = cond()
            if got:
                return got
            assert self.exe is None or self.exe.poll() is None, f"executive exited:\n{self.log()[-3000:]}"
            assert time.monotonic() < deadline, f"timed out waiting for {what}; executive:\n{self.log()[-3000:]}"
            self.bus.handle(0.01)

    def phase(self, phase: int, timeout: float) -> msgs.handover_status_t:
        def seen():  # noqa: ANN202
            return next((s for s in self.statuses if s.phase == phase), None)

        return self.wait(seen, timeout, f"phase {phase}")


@pytest.fixture
def cell(procs, tmp_path: Path, lcm_url: str) -> Cell:
    return Cell(procs, tmp_path, lcm_url)


@pytest.mark.timeout(90)
def test_home_counts_as_done_only_after_the_move_started_and_ended(cell: Cell) -> None:
    """The move thread writes the progress after the call returned (widened to 0.3 s here): the executive
    took 'progress < 0' on its next tick for 'done' and started the approach with the arm still away."""
    cell.emulator("--home-q", _csv(HOME_Q + [0.6, 0, 0, 0, 0, 0]), "--async-start-delay", "0.3")
    cell.executive()
    cell.phase(S.APPROACH, 30)
    st = _state(cell.host)
    assert np.linalg.norm(np.array(st["tcp_pose"][:3]) - HOME[:3]) < 0.005, st["tcp_pose"]
    assert not st["moving"]


@pytest.mark.timeout(90)
def test_a_move_that_fails_after_it_was_accepted_aborts_with_the_reason(cell: Cell) -> None:
    """The controller accepted the async home move, then stopped the program 0.3 s into it (a runtime error
    on the way): the progress register keeps saying 'running', and the executive waited for ever."""
    cell.emulator("--home-q", _csv(HOME_Q + [0.6, 0, 0, 0, 0, 0]))
    assert _dash(cell.host, "sim fail next move after 0.3 joint limit").startswith("Next move will fail")
    cell.executive()
    aborted = cell.phase(S.ABORTED, 30)
    assert "program" in aborted.detail and "stopped" in aborted.detail, aborted.detail
    assert "handover aborted" in cell.log() and aborted.detail in cell.log()
    assert _state(cell.host)["runtime_state"] == 1


@pytest.mark.timeout(90)
def test_a_move_that_never_starts_times_out(cell: Cell) -> None:
    """A move whose thread has not started within the start timeout (2 s) is aborted and stopped: the
    executive took it as done at once and moved on."""
    cell.emulator("--home-q", _csv(HOME_Q + [0.6, 0, 0, 0, 0, 0]), "--async-start-delay", "6")
    cell.executive()
    aborted = cell.phase(S.ABORTED, 30)
    assert "did not start" in aborted.detail, aborted.detail
    time.sleep(6.0)  # past the thread's start: the abort's stop killed it
    np.testing.assert_allclose(_state(cell.host)["q"], HOME_Q + [0.6, 0, 0, 0, 0, 0], atol=1e-6)


@pytest.mark.timeout(90)
def test_a_killed_executive_stops_the_arm(cell: Cell) -> None:
    """Nothing stops a real arm when its RTDE client dies but ur_rtde's watchdog, which the executive now
    arms by default (2 Hz): SIGKILL it during the move home and the program stops within 0.5 s."""
    away = HOME_Q + [1.2, 0, 0, 0, 0, 0]  # 2.2 s home at 0.8 rad/s
    cell.emulator("--home-q", _csv(away))
    cell.executive()
    cell.wait(lambda: _state(cell.host)["moving"], 30, "the arm moving home")
    time.sleep(0.3)
    os.kill(cell.exe.pid, signal.SIGKILL)
    cell.exe.wait()
    killed = time.monotonic()
    cell.exe = None
    while _state(cell.host)["moving"]:
        assert time.monotonic() - killed < 1.5, "the arm kept moving after the executive was killed"
        time.sleep(0.01)
    st = _state(cell.host)
    assert st["runtime_state"] == 1 and "watchdog" in st["last_error"], st
    assert abs(st["q"][0] - HOME_Q[0]) > 0.3  # stopped well short of home


@pytest.mark.timeout(90)
def test_home_by_the_controllers_inverse_kinematics_with_the_tcp_on_a_ur5e(cell: Cell) -> None:
    """The executive sets its TCP on the controller and homes by the controller's IK: on a UR5e with a 10 cm
    TCP its own UR5 (CB3) inverse without a TCP put the tool centimetres off home."""
    tcp = [0.0, 0.0, 0.10, 0.0, 0.0, 0.0]
    q_home = ur5.ik(ur5.pose_to_matrix(HOME), HOME_Q, tcp, model=ur5.UR5E)
    assert q_home is not None
    cell.emulator("--model", "UR5e", "--home-q", _csv(q_home + [0.5, 0, 0, 0, 0, 0]))
    cell.executive("--tcp", _csv(tcp))
    cell.phase(S.APPROACH, 30)
    st = _state(cell.host)
    np.testing.assert_allclose(st["tcp"], tcp, atol=1e-12)
    assert np.linalg.norm(np.array(st["tcp_pose"][:3]) - HOME[:3]) < 0.002, st["tcp_pose"]
    assert "UR5e" in cell.log()  # the model, as the controller reports it


@pytest.mark.timeout(60)
def test_local_control_gives_an_error_that_says_what_to_change_on_the_pendant(cell: Cell) -> None:
    cell.emulator("--model", "UR5e", "--remote-control", "off")
    p = cell.executive("--connect-timeout", "2")
    assert p.wait(timeout=40) != 0
    out = cell.log()
    assert "Local Control" in out and "Settings > System > Remote Control" in out, out[-2000:]
