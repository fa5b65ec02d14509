"""The handover state machine: phases in order, safety stops, no motion on stale or implausible targets."""

from __future__ import annotations

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.handover.executive import PALM_DOWN, Executive, ExecutiveConfig, Grasp, Inputs, Move, MoveJ, Stop

S = msgs.handover_status_t
R = msgs.grasp_request_t
HOME = np.array([0.40, -0.25, 0.35, 0, 0, 0])
HOME_Q = np.array([-0.325085, -1.703243, 4.177581, -0.903542, -1.570796, -1.245711])


class World:
    """Feeds the executive plausible inputs; advances time in 10 ms ticks."""

    def __init__(self) -> None:
        self.t = 1_000_000_000_000
        self.tcp = HOME.copy()
        self.bd = np.array([0.20, 0.10, 0.15])
        self.contact = self.stable = False
        self.moves: list[Move] = []
        self.actions: list = []

    def inputs(self, **kw) -> Inputs:
        x = Inputs(now=self.t, tcp_pose=self.tcp.copy(), q=HOME_Q, arm_utime=self.t, motion_done=True,
                   target_bd=self.bd.copy(), target_valid=True, target_quality=0.9, target_utime=self.t - 30_000,
                   contact=self.contact, stable=self.stable, grasp_utime=self.t, settle_time_s=1.4,
                   hand_position=8000.0, current_ma=200)
        for k, v in kw.items():
            setattr(x, k, v)
        return x

    def run(self, exe: Executive, ticks: int, **kw) -> list:
        out = []
        for _ in range(ticks):
            self.t += 10_000
            acts = exe.step(self.inputs(**kw))
            for a in acts:
                if isinstance(a, (Move, MoveJ)):
                    self.moves.append(a)
                    self.bd = self.bd - (np.asarray(a.pose[:3]) - self.tcp[:3])  # the operator stays put
                    self.tcp[:] = a.pose  # the move completes by the next tick
            out.extend(acts)
        return out


def test_full_handover_in_order() -> None:
    w, exe = World(), Executive()
    start = w.tcp[:3].copy()
    goal = start + w.bd + np.asarray(exe.cfg.approach_offset)
    w.run(exe, 60)
    assert exe.phase == S.WAIT_OBJECT
    assert len(w.moves) == 2  # fast, then slow near the operator
    assert w.moves[0].speed == exe.cfg.fast_speed and w.moves[1].speed == exe.cfg.near_speed
    np.testing.assert_allclose(w.moves[1].pose[:3], goal, atol=1e-9)
    assert w.moves[1].pose[3:] == (0.0, 0.0, 0.0)  # palm up, translation only
    w.contact = True
    acts = w.run(exe, 1)
    assert exe.phase == S.GRASP and any(isinstance(a, Grasp) and a.mode == R.GRASP for a in acts)
    w.stable = True
    w.run(exe, 1)
    assert exe.phase == S.CARRY and w.moves[-1].pose[3:] == PALM_DOWN
    acts = w.run(exe, 1)
    assert exe.phase == S.RELEASE and any(isinstance(a, Grasp) and a.mode == R.RELEASE for a in acts)
    w.run(exe, 1, hand_position=100.0)
    assert exe.phase == S.RETURN
    home = w.moves[-1]
    assert isinstance(home, MoveJ) and home.pose == exe.cfg.home  # home by a joint move (the controller's IK)
    w.run(exe, 1)
    assert exe.phase == S.DONE and exe.outcome == S.OUTCOME_SUCCESS
    assert exe.settle_time_s == 1.4 and exe.peak_current_ma == 200


def test_no_motion_on_stale_target() -> None:
    w, exe = World(), Executive()
    acts = w.run(exe, 100, target_utime=0)
    assert not any(isinstance(a, Move) for a in acts) and exe.phase == S.APPROACH
    assert "stale" in exe.detail


def test_no_motion_on_invalid_or_poor_target() -> None:
    w, exe = World(), Executive()
    assert not any(isinstance(a, Move) for a in w.run(exe, 100, target_valid=False))
    w2, exe2 = World(), Executive()
    assert not any(isinstance(a, Move) for a in w2.run(exe2, 100, target_quality=0.1))


def test_implausible_or_out_of_workspace_target_aborts() -> None:
    w, exe = World(), Executive()
    w.bd = np.array([2.0, 0, 0])
    acts = w.run(exe, 60)
    assert exe.phase == S.ABORTED and not any(isinstance(a, Move) for a in acts)
    w, exe = World(), Executive(ExecutiveConfig(workspace_max=(0.5, 0.45, 0.8)))
    w.bd = np.array([0.3, 0.0, 0.0])
    acts = w.run(exe, 60)
    assert exe.phase == S.ABORTED and "outside workspace" in exe.detail
    assert not any(isinstance(a, Move) for a in acts)


def test_estop_and_protective_stop_stop_the_arm() -> None:
    for kw in ({"estop": True}, {"arm_fault": "protective stop"}):
        w, exe = World(), Executive()
        w.run(exe, 55)
        acts = w.run(exe, 1, **kw)
        assert exe.phase == S.ABORTED and any(isinstance(a, Stop) for a in acts)
        assert not w.run(exe, 10)  # nothing more once aborted


def test_stale_arm_state_stops() -> None:
    w, exe = World(), Executive()
    w.run(exe, 55)
    acts = w.run(exe, 1, arm_utime=0)
    assert exe.phase == S.ABORTED and any(isinstance(a, Stop) for a in acts)


def test_contact_lost_while_carrying_is_a_failure() -> None:
    w, exe = World(), Executive()
    w.run(exe, 60)
    w.contact = True
    w.run(exe, 1)
    w.stable = True
    w.run(exe, 1)
    assert exe.phase == S.CARRY
    w.contact = False
    w.run(exe, 40, motion_done=False)
    w.run(exe, 1)
    assert exe.phase == S.RELEASE and exe.outcome == S.OUTCOME_FAILURE


def test_moves_home_first_when_not_at_home() -> None:
    w, exe = World(), Executive()
    w.tcp = np.array([-0.49, -0.11, 0.43, 2.2214, 2.2214, 0.0])  # a UR's usual start, tool down
    acts = w.run(exe, 51)
    assert isinstance(acts[0], MoveJ) and acts[0].pose == exe.cfg.home
    assert exe.phase == S.IDLE and "home" in exe.detail
    w.bd = np.array([0.20, 0.10, 0.15])  # the operator, seen from home
    w.run(exe, 60)
    assert exe.phase == S.WAIT_OBJECT


def test_grasps_on_contact_or_after_the_grace_time() -> None:
    w, exe = World(), Executive(ExecutiveConfig(grasp_after_s=2.0))
    w.run(exe, 60)
    assert exe.phase == S.WAIT_OBJECT
    w.run(exe, 150)
    assert exe.phase == S.WAIT_OBJECT
    acts = w.run(exe, 60)
    assert exe.phase == S.GRASP and any(isinstance(a, Grasp) and a.mode == R.GRASP for a in acts)
    w, exe = World(), Executive(ExecutiveConfig(grasp_after_s=0))
    w.run(exe, 60 + 500)
    assert exe.phase == S.WAIT_OBJECT


def _carry_faults(palm_down: tuple[float, ...], starts: list[tuple[float, float, float]],
                  first: bool = False) -> list[str]:
    """Run home -> handover pose -> bin through the emulated UR's motion checks; the faults met."""
    from gentlegrasp.arm import ur5
    from gentlegrasp.sim.ur.arm import Arm

    DT = 0.002  # an e-Series control cycle: the finest stepping of the motion checks

    cfg = ExecutiveConfig()
    home_q = ur5.ik(ur5.pose_to_matrix(cfg.home), ur5.HOME_Q)  # the executive's joint move home
    bin_T = ur5.pose_to_matrix((*cfg.bin[:3], *palm_down))
    out = []
    for p in starts:
        arm = Arm(home_q, ur5.Workspace())
        for T, v in ((ur5.pose_to_matrix((*p, 0.0, 0.0, 0.0)), cfg.fast_speed), (bin_T, cfg.fast_speed)):
            kind, why = arm.move_l(T, v, cfg.accel)
            while not kind and arm.motion is not None:
                why = arm.step(DT)
                if why:
                    break
            if kind or why:
                out.append(f"{p}: {why}")
                break
        if out and first:
            break
    return out


def test_the_carry_line_stays_clear_of_the_wrist_singularity():
    """The carry is a straight line that turns the palm over. About base x, from most handover poses
    it passed the wrist singularity: the emulated UR (as a real one) made a protective stop mid-carry."""
    from gentlegrasp.sim.scene import SceneConfig

    sc = SceneConfig()
    stop = np.asarray(sc.palm_handover) + np.asarray(sc.approach_offset)  # where the hand meets the operator
    starts = [tuple(stop + d) for d in ((0, 0, 0), (-0.08, -0.08, -0.04), (0.08, 0.08, 0.04), (-0.08, 0.08, 0.0),
                                         (0.08, -0.08, 0.0))]
    assert _carry_faults(PALM_DOWN, starts) == []
    assert _carry_faults((np.pi, 0.0, 0.0), starts, first=True), "the scan no longer finds the singular turn"


def test_a_move_not_seen_started_in_time_aborts() -> None:
    w, exe = World(), Executive()
    w.run(exe, 51)
    assert exe.phase == S.APPROACH and len(w.moves) == 1  # the fast stage was sent
    acts = w.run(exe, 150, motion_started=False, motion_done=False)
    assert not acts
    acts = w.run(exe, 60, motion_started=False, motion_done=False)  # past the 2 s start timeout
    assert exe.phase == S.ABORTED and "did not start" in exe.detail and any(isinstance(a, Stop) for a in acts)


def test_a_move_running_far_past_its_profile_aborts() -> None:
    w, exe = World(), Executive()
    w.run(exe, 51)
    n = len(w.moves)
    start = w.tcp.copy()
    w.run(exe, 300, motion_done=False)
    assert exe.phase == S.APPROACH  # 3 s: within the bound (2 x profile + 3 s)
    acts = w.run(exe, 1000, motion_done=False)
    assert exe.phase == S.ABORTED and "still running" in exe.detail and any(isinstance(a, Stop) for a in acts)
    assert len(w.moves) == n and np.allclose(w.tcp, start)


def test_every_wait_for_a_target_ends() -> None:
    """A stale (or poor) target used to keep the approach waiting for ever; invalid ones aborted."""
    for kw in ({"target_utime": 0}, {"target_quality": 0.1}, {"target_valid": False}):
        w, exe = World(), Executive()
        w.run(exe, 1500, **kw)
        assert exe.phase == S.APPROACH, kw
        w.run(exe, 60, **kw)
        assert exe.phase == S.ABORTED and "no usable handover target" in exe.detail, (kw, exe.detail)


def test_a_stopped_control_program_aborts() -> None:
    w, exe = World(), Executive()
    w.run(exe, 55)
    acts = w.run(exe, 1, program_running=False)
    assert exe.phase == S.ABORTED and "program stopped" in exe.detail and any(isinstance(a, Stop) for a in acts)
    w, exe = World(), Executive()
    w.run(exe, 20, program_running=False)  # just (re)started: the start delay waits for it
    assert exe.phase == S.IDLE
    w.run(exe, 40, program_running=False)
    assert exe.phase == S.ABORTED


def test_a_home_move_that_ends_away_from_home_aborts() -> None:
    w, exe = World(), Executive()
    w.tcp = np.array([-0.49, -0.11, 0.43, 2.2214, 2.2214, 0.0])
    w.run(exe, 51)
    assert exe._homing
    away = w.tcp.copy()
    away[:3] += [0.05, 0.0, 0.0]
    w.tcp = away  # the move "ended" 5 cm short
    w.run(exe, 1)
    assert exe.phase == S.ABORTED and "from home" in exe.detail


def test_async_motion_is_done_only_after_it_was_seen_started() -> None:
    from gentlegrasp.arm.rtde_client import AsyncMotion

    m = AsyncMotion(op_before=4, running_before=False)
    m.update(4, False)  # right after the call: the register still shows the last operation
    assert not m.started and not m.done
    m.update(5, True)
    assert m.started and not m.done
    m.update(5, True)
    m.update(5, False)
    assert m.done
    quick = AsyncMotion(op_before=4, running_before=False)
    quick.update(5, False)  # started and ended between two looks: the operation id tells
    assert quick.started and quick.done
    after_restart = AsyncMotion(op_before=1, running_before=False)  # a new program counts from 0 again
    after_restart.update(1, True)
    assert after_restart.started
    over = AsyncMotion(op_before=7, running_before=True)  # called while the last move still ran
    over.update(7, True)
    assert not over.started
    over.update(7, False)  # the old one killed ('finished'), the new one not yet running
    assert not over.started and not over.done
    over.update(8, True)
    assert over.started


def test_grasp_timeout_releases_and_says_how_long_the_controller_held_on_stale_data() -> None:
    w, exe = World(), Executive()
    w.run(exe, 60)
    w.contact = True
    w.run(exe, 1)
    assert exe.phase == S.GRASP
    w.run(exe, 300, grasp_held=True)  # 3 s held on stale frames (a busy machine): the status says so
    assert exe.phase == S.GRASP and "held 3.0 s on stale frames" in exe.detail
    acts = w.run(exe, 510)  # the timeout (8 s) counts every second of the phase
    assert exe.phase == S.RELEASE and any(isinstance(a, Grasp) and a.mode == R.RELEASE for a in acts)
    assert exe.outcome == S.OUTCOME_FAILURE
    assert exe.detail == "grasp did not stabilise (3.0 s of it held on stale frames: machine busy)"
    w2, exe2 = World(), Executive()  # a grasp that never held: the plain reason
    w2.run(exe2, 60)
    w2.contact = True
    w2.run(exe2, 812)
    assert exe2.phase == S.RELEASE and exe2.detail == "grasp did not stabilise"


def test_the_node_reads_a_hold_for_want_of_data_from_grasp_state() -> None:
    """executive_node.take_grasp_state: the controller's safety codes that hold for want of fresh data
    (stale tactile, a missing sensor, a stale hand state) set grasp_held; the others do not."""
    from gentlegrasp.grasp import control as gc
    from gentlegrasp.handover.executive_node import take_grasp_state

    held = {gc.SAFE_STALE_TACTILE, gc.SAFE_MISSING_SENSOR, gc.SAFE_STALE_HAND}
    for code in gc.SAFETY_NAMES:
        gs = msgs.grasp_state_t()
        gs.epsilon, gs.stable, gs.settle_time_s, gs.mode, gs.safety = 1, True, 1.25, R.GRASP, code
        x = Inputs(now=5_000_000)
        take_grasp_state(x, gs, 4_990_000)
        assert x.grasp_held == (code in held), gc.SAFETY_NAMES[code]
        assert (x.contact, x.stable, x.settle_time_s, x.grasp_mode, x.grasp_utime) == (True, True, 1.25, R.GRASP,
                                                                                         4_990_000)
