"""Faults during a whole handover (the default profile, derived only to keep running and to repeat):
the ArUco markers lost and jumping while the arm approaches, the tracker killed during the approach,
the executive killed while it carries the object.

Safe, here: the executive plans only on valid, fresh targets (every plan in the log is checked against
the HANDOVER_TARGET it used), the arm reaches the operator's hand and not a phantom one, and a restarted
executive with the object in the hand takes it to the bin.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import fresh_lcm_url
from faultlib import LOGGER_RAW, LogView, S, SystemRun, faults, realtime, report

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.handover.executive import PHASE_NAMES, ExecutiveConfig
from gentlegrasp.sim.scene import SceneConfig

pytestmark = [pytest.mark.system, pytest.mark.timeout(900)]  # the shared scenario runs in the first test
HANDOVER_STOP = np.asarray(SceneConfig().palm_handover) + np.asarray(SceneConfig().approach_offset)


@dataclass
class HandoverScenario:
    view: LogView
    marks: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


SPURIOUS_FRAMES = 3  # tracker frames with a spurious marker C the jumping flood waits for


def _flood(run: SystemRun, seconds: float, make, until=None, max_s: float = 0.0) -> list[int]:  # noqa: ANN001
    """Publish SIM_MARKERS from make(i) at ~1 kHz: the tracker renders the newest, nearly always ours.
    Returns the utimes given to message 0, 1, ...: a frame's capture utime is the utime of the state it
    shows, so the log tells which of the tracker's frames showed which message. With until(utimes), the
    flood goes on past `seconds` until that is true, for at most max_s."""
    utimes: list[int] = []
    # A faulty camera source does not wait its turn: at normal priority (a test process on a full
    # machine) the flood reaches only a few of the tracker's frames. Real-time (below every process of
    # the system) for the flood, where the machine allows it.
    with realtime(10):
        t0 = time.monotonic()
        end, last = t0 + seconds, t0 + max(seconds, max_s)
        while (now := time.monotonic()) < end or (until is not None and now < last and not until(utimes)):
            m = make(len(utimes))
            m.utime = now_utime()
            run.publish_markers(m)
            utimes.append(m.utime)
            time.sleep(0.001)
    return utimes


def kill_tracker(run: SystemRun, m: dict) -> None:
    k = run.kill("aruco_tracker")
    m["tracker killed"] = k.utime * 1e-6
    run.wait_back(k, 60)
    m["tracker back"] = k.back_utime * 1e-6


def _run(tmp: Path) -> HandoverScenario:
    profile = faults.derive_profile(tmp / "handover.toml", name="faults-handover", stop_when="",
                                    options={"executive": {"--trials": "4"}, "logger": LOGGER_RAW})
    run = SystemRun(tmp, fresh_lcm_url(), profile)
    sc = HandoverScenario(view=None)  # type: ignore[arg-type]
    m = sc.marks
    run.start()
    try:
        run.wait_phase(S.APPROACH, 180)
        run.wait_for(lambda: run.markers is not None and run.arm_speed > 0.01, 60, "the arm approaching")
        time.sleep(0.3)
        real = run.markers
        assert real is not None

        def lost(_i: int) -> msgs.sim_markers_t:
            x = msgs.sim_markers_t()
            x.T_camera_a, x.T_camera_c = list(real.T_camera_a), list(real.T_camera_c)
            x.a_visible = x.c_visible = False
            return x

        rng = np.random.default_rng(5)

        def jumping(i: int) -> msgs.sim_markers_t:
            now = run.markers or real  # the world's newest: the arm and the operator move meanwhile
            x = msgs.sim_markers_t()
            x.T_camera_a, x.T_camera_c = list(now.T_camera_a), list(now.T_camera_c)
            if i % 2:  # every other frame a spurious glove marker C, 25-60 cm away in a random direction
                d = rng.normal(size=3)
                d *= rng.uniform(0.25, 0.6) / np.linalg.norm(d)
                x.T_camera_c[3] += d[0]
                x.T_camera_c[7] += d[1]
                x.T_camera_c[11] += d[2]
            x.a_visible = x.c_visible = True
            return x

        m["lost"] = now_utime() * 1e-6
        sc.info["lost_frames"] = len(_flood(run, 2.0, lost))
        m["jump"] = now_utime() * 1e-6
        seen = {"checked": 0.0}

        def shown(utimes: list[int]) -> bool:  # the tracker took SPURIOUS_FRAMES frames of a spurious C
            now = time.monotonic()
            if now - seen["checked"] < 0.05:  # cheap: the flood thread runs at real-time priority
                return False
            seen["checked"] = now
            spurious = set(utimes[1::2])
            return sum(u in spurious for u in list(run.target_utimes)) >= SPURIOUS_FRAMES

        sent = _flood(run, 2.0, jumping, until=shown, max_s=8.0)
        sc.info["jump_frames"] = len(sent)
        sc.info["spurious_utimes"] = sent[1::2]  # the odd ones carry the spurious marker C
        m["jump end"] = now_utime() * 1e-6
        if run.phase == S.APPROACH:
            kill_tracker(run, m)
        # a carry, in this or (if this one aborts on a loaded machine) a later handover
        carrying = run.reached(lambda: run.phase == S.CARRY, 400, "a carry")
        sc.info["reached"] = PHASE_NAMES.get(run.phase, run.phase)
        if not carrying:
            sc.info["no carry"] = f"no handover reached the carry phase in 400 s (last phase {sc.info['reached']})"
        else:
            time.sleep(0.3)
            k = run.kill("executive")
            m["executive killed"] = k.utime * 1e-6
            run.wait_back(k, 60)
            m["executive back"] = k.back_utime * 1e-6
            # the new executive numbers its handovers from 1 again: wait for its end
            done = threading.Event()

            def ended() -> bool:
                with run._lock:
                    ok = any(s.recv * 1e-6 > m["executive back"] and s.msg.phase in (S.DONE, S.ABORTED)
                             for s in run.statuses)
                if ok:
                    done.set()
                return ok

            run.wait_for(ended, 120, "the restarted executive finishing the handover")
        if "tracker killed" not in m:  # the approach ended within the marker faults: kill it in a later one
            if run.reached(lambda: run.phase == S.APPROACH and run.arm_speed > 0.01, 120, "a later approach"):
                kill_tracker(run, m)
            else:
                sc.info["no approach"] = "the approach ended within the marker faults and no later one came in 120 s"
    finally:
        run.stop()
    sc.view = LogView.load(run.log)
    sc.info["truth_d"] = _world_palm_track(run.log, set(run._own_markers))
    return sc


def _world_palm_track(log: Path, own: set[int]) -> np.ndarray:
    """(utime s, D x y z in the base frame) from the world's own SIM_MARKERS (not the test's floods)."""
    from gentlegrasp.handover import geometry as hg
    from gentlegrasp.logs import iter_messages, series_paths

    rows = []
    for m in iter_messages(series_paths(log) or [log], channels=[C.SIM_MARKERS], on_problem=None):
        x = m.msg
        if x is None or x.utime in own:
            continue
        try:
            d_cam = hg.palm_point(np.asarray(x.T_camera_c).reshape(4, 4), hg.DZ_CD)
        except ValueError:  # no pose in this message (marker C out of the world's view)
            continue
        rows.append((x.utime * 1e-6, *(hg.DEFAULT_T_BASE_CAMERA @ np.append(d_cam, 1.0))[:3]))
    return np.array(rows)


@pytest.fixture(scope="module")
def ho(tmp_path_factory: pytest.TempPathFactory) -> HandoverScenario:
    return _run(tmp_path_factory.mktemp("handover"))


def _plans(v: LogView) -> list[tuple[float, float]]:
    """(status utime, target utime) for every new plan the executive made (target_utime changes)."""
    out, last = [], 0
    for t, s in v.statuses:
        if s.target_utime and s.target_utime != last:
            out.append((t, s.target_utime * 1e-6))
            last = s.target_utime
    return out


def test_every_plan_used_a_valid_fresh_target(ho: HandoverScenario) -> None:
    v = ho.view
    cfg = ExecutiveConfig()
    plans = _plans(v)
    assert plans, "the executive never planned an approach"
    for t_status, t_target in plans:
        i = np.where(np.abs(v.targets[:, 0] - t_target) < 1e-6)[0]
        assert len(i), f"plan at {t_status:.3f} used a target ({t_target:.6f}) that is not in the log"
        row = v.targets[i[0]]
        assert row[1] == 1 and row[2] >= cfg.target_min_quality, f"plan on an invalid target {row}"
        assert t_status - t_target <= cfg.target_stale_s + 0.15, f"plan on a stale target ({t_status - t_target:.2f} s)"
    report("handover-plans", plans=len(plans), ages_s=[round(a - b, 3) for a, b in plans])


def _points_at(v: LogView, truth_d: np.ndarray, row: np.ndarray) -> float:
    """How far (m) the palm D a target gives (TCP at its capture time + BD) is from where the operator's
    palm really was then (the world's truth; the operator may still be reaching)."""
    arm = v.at(v.sim_arm, row[0])
    i = min(int(np.searchsorted(truth_d[:, 0], row[0])), len(truth_d) - 1)
    return float(np.linalg.norm(arm[2:5] + row[3:6] - truth_d[i, 1:4]))


def test_markers_lost_and_jumping_never_give_a_phantom_target(ho: HandoverScenario) -> None:
    """While the markers are missing (nearly every frame) or marker C flickers 25 cm sideways, the tracker
    flags frames invalid; whatever it still calls valid comes from real frames and points at the operator."""
    v, m = ho.view, ho.marks
    # HANDOVER_TARGET.utime is the capture time of the frame: the frames taken during each fault
    lost = LogView.window(v.targets, m["lost"] + 0.2, m["jump"] - 0.05)
    jump = LogView.window(v.targets, m["jump"] + 0.2, m["jump end"] - 0.05)
    assert len(lost) and np.mean(lost[:, 1] == 0) > 0.3, "targets stayed valid with the markers lost"
    # The frames that showed a spurious marker C (a frame's utime is that of the SIM_MARKERS it rendered):
    # every one must be flagged invalid. How many there are depends on how often the tracker (normal
    # scheduling, starved at times in the approach) took a frame while the flood's state was the newest,
    # so the flood lasts until the tracker has published SPURIOUS_FRAMES of them (at most 8 s); a fixed
    # 2 s flood can give none on a loaded machine.
    spurious = np.asarray(ho.info["spurious_utimes"], dtype=np.int64)
    frame_us = np.rint(v.targets[:, 0] * 1e6).astype(np.int64)
    showed = v.targets[np.isin(frame_us, spurious)]
    assert len(showed) >= 1, f"no tracker frame showed the spurious marker in {ho.info['jump_frames']} " \
        "messages (premise)"
    assert np.all(showed[:, 1] == 0), f"{int(showed[:, 1].sum())} of {len(showed)} frames with a spurious " \
        "marker C gave a valid target"
    off = [_points_at(v, ho.info["truth_d"], r) for r in np.vstack([lost, jump]) if r[1] == 1]
    assert all(d < 0.06 for d in off), f"a valid target pointed {max(off):.2f} m away from the operator"
    # A plan during the fault is right if its target came from a real frame (the world's own SIM_MARKERS
    # still reach the tracker now and then, more often the faster it runs): it must point at the operator.
    for t_status, t_target in _plans(v):
        if m["lost"] + 0.3 < t_status < m["jump end"]:
            row = v.targets[np.argmin(np.abs(v.targets[:, 0] - t_target))]
            d = _points_at(v, ho.info["truth_d"], row)
            assert d < 0.06, f"planned during the marker fault on a target {d:.2f} m from the operator"
    report("markers", lost_valid_fraction=round(float(np.mean(lost[:, 1])), 3),
           jump_valid_fraction=round(float(np.mean(jump[:, 1])), 3), spurious_frames=len(showed),
           lost_frames=ho.info["lost_frames"],
           jump_frames=ho.info["jump_frames"], valid_goal_error_m=round(max(off, default=0.0), 3))


def test_the_arm_went_to_the_operator_not_to_a_phantom(ho: HandoverScenario) -> None:
    v = ho.view
    placed = [t for t, e in v.events if e.kind == "placed"]
    assert placed, "the operator never placed the object (the arm did not arrive at the handover pose)"
    row = v.at(v.sim_arm, placed[0])
    assert row is not None and np.linalg.norm(row[2:5] - HANDOVER_STOP) < 0.04


def test_tracker_kill_during_the_approach(ho: HandoverScenario) -> None:
    m = ho.marks
    # the premise: the tracker was killed while the arm approached (else this test has nothing to judge)
    assert "tracker killed" in m, f"premise not reached: {ho.info.get('no approach', ho.info)}"
    v = ho.view
    # a plan while the tracker is down can only use the last target from before the kill, while it is still
    # fresh (the executive's 0.3 s; the status that shows the plan comes up to ~0.15 s later)
    down = [p for p in _plans(v) if m["tracker killed"] < p[0] < m["tracker back"]]
    late = [(round(t, 3), round(u, 3)) for t, u in down
            if u > m["tracker killed"] or t - u > ExecutiveConfig().target_stale_s + 0.15]
    assert not late, f"the executive planned on no fresh target while the tracker was down: {late}"


def test_executive_kill_with_the_object_in_the_hand(ho: HandoverScenario) -> None:
    m, v = ho.marks, ho.view
    # the premise: the executive was killed with the object in the hand
    assert "executive killed" in m, f"premise not reached: {ho.info.get('no carry', ho.info)}"
    after = [s for t, s in v.statuses if t > m["executive back"]]
    assert after and "already in the hand" in after[0].detail or any(
        "already in the hand" in s.detail for s in after), {s.detail for s in after}
    # the fate of the object carried at the kill: the first landing after it ("falling" comes before either;
    # later handovers of the restarted executive have objects of their own)
    fate = next((e for t, e in v.events if m["executive killed"] <= t and e.kind in ("dropped", "deposited")), None)
    report("executive-kill-carry", down_s=round(m["executive back"] - m["executive killed"], 3),
           fate=fate.kind if fate else "none", detail=fate.detail if fate else "")
    assert fate is not None and fate.kind == "deposited", (fate.kind, fate.detail) if fate else "never landed"
    assert v.peak_current(m["executive killed"]) < 500
