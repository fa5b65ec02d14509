"""The arm path under faults: the executive and the emulated UR controller (plus the logger), no world.

The emulator starts away from the executive's home, so every handover begins with a joint move home:
a motion to disturb without targets, sensors or a hand. Between faults the arm is teleported away again
(dashboard 'sim set q') and an ESTOP pulse ends the current handover, so the next one moves again.
Faults: ESTOP during the move (the arm's E-stop latency through ur_rtde: the emulator runs with
--ignore-estop, as a real UR), a refused move, a protective stop (and the wait for its unlock), the UR
controller killed, the executive killed (with the ur_rtde watchdog armed: the arm must stop by itself).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import fresh_lcm_url
from faultlib import LogView, S, SystemRun, faults, report

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import now_utime

pytestmark = [pytest.mark.system, pytest.mark.timeout(900)]  # the shared scenario runs in the first test

HOME_Q = np.array([-0.325085, -1.703243, 4.177581, -0.903542, -1.570796, -1.245711])
AWAY_Q = HOME_Q + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])  # a base rotation: about 1 s back home
ESTOP_SAMPLES = 4
WATCHDOG_HZ = 2.0


def _csv(q: np.ndarray) -> str:
    return ",".join(f"{v:.6f}" for v in q)


@dataclass
class ArmScenario:
    view: LogView
    marks: dict[str, float] = field(default_factory=dict)  # event -> utime (s)
    info: dict = field(default_factory=dict)


def _run(tmp: Path) -> ArmScenario:
    profile = faults.derive_profile(
        tmp / "arm.toml", name="faults-arm", stop_when="",
        drop=("sim_world", "tactile_thumb", "tactile_index", "tactile_middle", "tactile_ring", "tactile_little",
              "hand_driver", "grasp_controller", "aruco_tracker"),
        options={"ur_emulator": {"--ignore-estop": "", "--sim-rate": "500", "--unlock-delay": "0",
                                 "--home-q": _csv(AWAY_Q)},
                 "executive": {"--trials": "40", "--rtde-watchdog-hz": str(WATCHDOG_HZ)}},
    )
    run = SystemRun(tmp, fresh_lcm_url(), profile)
    sc = ArmScenario(view=None)  # type: ignore[arg-type]
    m = sc.marks
    requests: list[tuple[int, int]] = []
    run.start()
    assert run.bus is not None
    run.bus.subscribe(C.GRASP_REQUEST, msgs.grasp_request_t, lambda r, c, t: requests.append((t, r.mode)))

    def moving_home(timeout: float = 60.0) -> None:
        run.wait_for(lambda: run.phase == S.IDLE and "home" in run.statuses[-1].msg.detail
                     and run.arm_speed > 0.05, timeout, "the arm moving home")

    def next_move() -> None:
        """Arm idle -> teleport away -> end this handover (ESTOP pulse) -> the next one moves home."""
        run.wait_for(lambda: run.arm_speed < 1e-4, 30, "the arm at rest")
        time.sleep(0.2)
        faults.dashboard(f"sim set q {_csv(AWAY_Q)}")
        trial = run.trial
        faults.publish_estop(run.bus, True, "arm test: end the handover")
        run.wait_phase(S.ABORTED, 10, trial=trial)
        time.sleep(0.3)
        faults.publish_estop(run.bus, False, "arm test: release")
        run.wait_for(lambda: run.trial > trial, 20, "the next handover")

    try:
        for i in range(ESTOP_SAMPLES):
            moving_home()
            time.sleep(0.15)
            m[f"estop {i}"] = faults.publish_estop(run.bus, True, "arm test: E-stop during a move") * 1e-6
            run.wait_for(lambda: run.arm_speed < 1e-4, 10, "the arm stopping on ESTOP")
            time.sleep(0.3)
            faults.publish_estop(run.bus, False, "arm test: release")
            run.wait_for(lambda: run.phase != S.ABORTED or run.trial > 0, 5, "")
            next_move()
        # a refused move: the next handover's first move (home) is refused
        run.wait_for(lambda: run.arm_speed < 1e-4, 30, "the arm at rest")
        assert faults.dashboard("sim refuse next move fault test") == "Next move will be refused"
        trial = run.trial
        faults.dashboard(f"sim set q {_csv(AWAY_Q)}")
        faults.publish_estop(run.bus, True, "arm test: end the handover")
        run.wait_phase(S.ABORTED, 10, trial=trial)
        faults.publish_estop(run.bus, False, "arm test: release")
        m["refuse"] = now_utime() * 1e-6
        refused = run.wait_phase(S.ABORTED, 20, trial=trial + 1)
        sc.info["refused_detail"] = refused.msg.detail
        m["refused"] = refused.recv * 1e-6
        moving_home(30)  # the next handover uploaded the control script again and moves
        m["moved after refuse"] = now_utime() * 1e-6
        # a protective stop during a move: no new handover until it is unlocked
        time.sleep(0.15)
        trial = run.trial
        m["pstop"] = now_utime() * 1e-6
        faults.dashboard("sim protective stop fault test")
        stopped = run.wait_phase(S.ABORTED, 10, trial=trial)
        sc.info["pstop_detail"] = stopped.msg.detail
        time.sleep(2.0)
        sc.info["trial_during_pstop"] = (trial, run.trial)
        m["unlock"] = now_utime() * 1e-6
        faults.dashboard("unlock protective stop")
        moving_home(30)
        m["moved after unlock"] = now_utime() * 1e-6
        # the UR controller killed during a move: the executive survives, the next handover works again
        time.sleep(0.15)
        exe_pid = run.table.pid("executive")
        k = run.kill("ur_emulator")
        m["emulator killed"] = k.utime * 1e-6
        run.wait_back(k, 60)
        moving_home(60)  # the emulator came back away from home: the next handover moves home
        m["moved after emulator"] = now_utime() * 1e-6
        sc.info["executive_pid"] = (exe_pid, run.table.pid("executive"))
        # the executive killed during a move: the ur_rtde watchdog stops the arm
        next_move()
        moving_home(30)
        time.sleep(0.15)
        k = run.kill("executive")
        m["executive killed"] = k.utime * 1e-6
        run.wait_back(k, 60)
        m["executive back"] = k.back_utime * 1e-6
        time.sleep(2.0)
        # the executive killed during an ESTOP: the restarted one must not move (the ESTOP was sent once;
        # the supervisor repeats it), and moves again after the release
        run.wait_for(lambda: run.arm_speed < 1e-4, 30, "the arm at rest")
        faults.dashboard(f"sim set q {_csv(AWAY_Q)}")  # a new handover would move home from here
        time.sleep(0.3)
        m["estop before kill"] = faults.publish_estop(run.bus, True, "arm test: ESTOP, then a restart") * 1e-6
        time.sleep(0.5)
        k = run.kill("executive")
        run.wait_back(k, 60)
        m["executive back in estop"] = k.back_utime * 1e-6
        time.sleep(5.0)  # longer than its start, the ESTOP re-arm wait (3 s) and a handover's first move
        m["release after restart"] = faults.publish_estop(run.bus, False, "arm test: release") * 1e-6
        moving_home(30)
        m["moved after release"] = now_utime() * 1e-6
    finally:
        run.stop()
    sc.view = LogView.load(run.log)
    sc.info["requests"] = requests
    return sc


@pytest.fixture(scope="module")
def arm(tmp_path_factory: pytest.TempPathFactory) -> ArmScenario:
    return _run(tmp_path_factory.mktemp("arm"))


def test_estop_stops_the_arm_through_ur_rtde(arm: ArmScenario) -> None:
    lat = [r for r in arm.view.estop_latencies() if np.isfinite(r.get("arm_decel", np.nan))]
    assert len(lat) >= ESTOP_SAMPLES, lat
    decel = np.array([r["arm_decel"] for r in lat])
    rest = np.array([r["arm_stopped"] for r in lat])
    report("estop-arm", arm_decel_ms=(decel * 1e3).round(1).tolist(), arm_stopped_ms=(rest * 1e3).round(1).tolist(),
           speeds=[round(r["arm_speed"], 3) for r in lat])
    assert np.all(decel < 0.5) and np.median(decel) < 0.1, decel
    assert np.all(rest < 1.5)


def test_refused_move_aborts_stops_and_holds(arm: ArmScenario) -> None:
    m, v = arm.marks, arm.view
    assert "refused" in arm.info["refused_detail"], arm.info["refused_detail"]
    moving = LogView.window(v.sim_arm, m["refuse"] + 0.5, m["refused"] + 0.3)
    assert len(moving) and moving[:, 1].max() < 1e-3, "the arm moved although the move was refused"
    holds = [mode for t, mode in arm.info["requests"] if t * 1e-6 >= m["refused"] - 0.2]
    assert msgs.grasp_request_t.HOLD in holds[:20], "the abort did not ask the hand to hold"
    assert m["moved after refuse"] > m["refused"]


def test_protective_stop_aborts_and_waits_for_the_unlock(arm: ArmScenario) -> None:
    m, v = arm.marks, arm.view
    assert "protective stop" in arm.info["pstop_detail"], arm.info["pstop_detail"]
    before, during = arm.info["trial_during_pstop"]
    assert during == before, "handovers were started (and aborted) while the arm was protective-stopped"
    after = LogView.window(v.sim_arm, m["pstop"] + 0.5, m["unlock"])
    assert len(after) and after[:, 1].max() < 1e-3
    assert m["moved after unlock"] > m["unlock"]


def test_controller_kill_executive_survives_and_recovers(arm: ArmScenario) -> None:
    old, new = arm.info["executive_pid"]
    assert old and old == new, "the executive died when the UR controller went away"
    st = [s for t, s in arm.view.statuses if arm.marks["emulator killed"] <= t <= arm.marks["moved after emulator"]]
    assert any(s.phase == S.ABORTED and ("RTDE" in s.detail or "move failed" in s.detail) for s in st), \
        {s.detail for s in st}


def test_executive_kill_the_watchdog_stops_the_arm(arm: ArmScenario) -> None:
    m, v = arm.marks, arm.view
    w = LogView.window(v.sim_arm, m["executive killed"], m["executive killed"] + 5.0)
    assert len(w) and w[0, 1] > 0.05, "the arm was not moving when the executive was killed"
    rest = w[w[:, 1] < 1e-3]
    assert len(rest), "the arm never stopped"
    stop_s = rest[0, 0] - m["executive killed"]  # (a restarted executive may move it again later)
    report("executive-kill-arm", arm_moving_after_kill_s=round(stop_s, 3), watchdog_hz=WATCHDOG_HZ,
           executive_down_s=round(m["executive back"] - m["executive killed"], 3))
    assert stop_s < 1.0 / WATCHDOG_HZ + 0.5, f"the arm kept moving {stop_s:.2f} s without its executive"


def test_executive_restarted_during_an_estop_does_not_move(arm: ArmScenario) -> None:
    """An ESTOP is sent once. The supervisor repeats it while engaged, so an executive that restarts
    during it learns it (gentlegrasp.comms.estop) and starts nothing until the release."""
    m, v = arm.marks, arm.view
    w = LogView.window(v.sim_arm, m["estop before kill"] + 0.3, m["release after restart"])
    assert len(w) and w[:, 1].max() < 1e-3, "the arm moved while the ESTOP was engaged (restarted executive)"
    seen = [t for t, e in v.estops_logged if e.engaged and abs(e.utime * 1e-6 - m["estop before kill"]) < 1e-3]
    repeats_after_restart = [t for t in seen if t > m["executive back in estop"]]
    assert len(repeats_after_restart) >= 3, "the supervisor did not repeat the engaged ESTOP"
    assert m["moved after release"] > m["release after restart"]
    report("estop-restart", repeats=len(seen), repeats_after_restart=len(repeats_after_restart),
           executive_down_s=round(m["executive back in estop"] - m["estop before kill"] - 0.5, 3))
