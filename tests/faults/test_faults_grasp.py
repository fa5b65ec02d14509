"""Faults during a held grasp: one system start-up, a sequence of faults, one check per fault.

The rig is the simulated system without the executive and the tracker: the UR emulator starts at the
handover pose (palm up where the operator offers), the operator places the object, and this test stands
in for the executive (GRASP_REQUEST GRASP every 0.1 s). While the object is held, each fault is injected
in turn with time to recover: SIGKILL of every sensor, the logger, the hand driver, the controller;
camera frozen / dark / disconnected; a sensor at 1 Hz; a sensor whose clock is 0.5 s ahead or behind;
a burst of undecodable messages on every channel; SIGKILL of the simulated world (the hardware itself).
The checks read the MCAP log; the hard limits hold over the whole run.

Safe, here, means: the hand never closes further on stale or implausible data, the motor current stays
under the hard limit, the fingertip force stays near the settled grasp's, the controller and the driver
resume from where the hand is, and every gap in the data is visible in the log.
"""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import fresh_lcm_url
from faultlib import HARD_CURRENT_MA, LOGGER_RAW, LogView, SystemRun, faults, report

import gentlegrasp_msgs as msgs
from gentlegrasp.arm.ur5 import ik, pose_to_matrix
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.node.runtime import heartbeat_counters

pytestmark = [pytest.mark.system, pytest.mark.timeout(900)]  # the shared scenario runs in the first test

SIM_HOME_Q = np.array([-0.325085, -1.703243, 4.177581, -0.903542, -1.570796, -1.245711])
HANDOVER_STOP = (0.55, 0.10, 0.22, 0.0, 0.0, 0.0)  # SceneConfig palm_handover + approach_offset, palm up
STALE_CODES = (1, 2, 3, 5)  # grasp_state_t.safety: stale tactile, missing sensor, estop, stale hand
SENSORS = [f"tactile_{f}" for f in C.FINGERS]
# 400 per channel (10,800 in all) in CI; GG_GARBAGE_PER_CHANNEL=10000 for the full burst (270,000 messages:
# the whole system then spends about a minute chewing on it, most of it the logger recording the garbage)
GARBAGE_PER_CHANNEL = int(os.environ.get("GG_GARBAGE_PER_CHANNEL", "400"))


@dataclass
class Window:
    name: str
    kind: str
    t0: float  # s (utime): fault injected
    t1: float = 0.0  # s: fault over (process back / fault cleared)
    info: dict = field(default_factory=dict)


@dataclass
class Scenario:
    run: SystemRun
    view: LogView
    windows: dict[str, Window]
    settled_at: float  # s (utime): the grasp reported stable, or the wait for it ended
    stable: bool | None  # whether it did (None: a reused run's windows.json does not say)
    tables: dict = field(default_factory=dict)


def _counter(run: SystemRun, name: str, counter: str, since_utime: int = 0) -> int | None:
    """A process's counter from its newest heartbeat; None if it has sent none since since_utime."""
    hb = run.heartbeats.get(name)
    if hb is None or hb.utime < since_utime:
        return None
    return _counters(hb).get(counter)


def _counters(hb: msgs.heartbeat_t) -> dict[str, int]:
    return heartbeat_counters(hb)


def _logger_state(run: SystemRun) -> dict:
    """The logger's newest heartbeat, in short: kept beside the log, so that a run whose recording ends
    early tells whether the logger still received and wrote."""
    hb = run.heartbeats.get("logger")
    if hb is None:
        return {}
    c = _counters(hb)
    keep = ("received", "written", "queue", "silent_ms", "dropped", "unknown_dropped", "lost_to_errors",
            "unexpected_errors")
    return {"utime": hb.utime, "state": hb.state, "detail": hb.detail, **{k: c.get(k) for k in keep}}


def _q_csv(q: np.ndarray) -> str:
    return ",".join(f"{v:.6f}" for v in q)


def _tactile(finger: int, utime: int, deformation: float) -> msgs.tactile_state_t:
    m = msgs.tactile_state_t()
    m.utime, m.finger, m.deformation, m.ssim, m.contact = utime, finger, deformation, 1 - deformation, True
    m.reference_utime = 1  # the sensor's reference predates the grasp (a newer one would mean re-referenced)
    return m


def _run_scenario(tmp: Path) -> Scenario:
    q = ik(pose_to_matrix(HANDOVER_STOP), SIM_HOME_Q)
    assert q is not None
    profile = faults.derive_profile(
        tmp / "grasp.toml", name="faults-grasp", stop_when="", drop=("executive", "aruco_tracker"),
        options={"ur_emulator": {"--home-q": _q_csv(q)}, "logger": LOGGER_RAW},
    )
    w: dict[str, Window] = {}
    run = SystemRun(tmp, fresh_lcm_url(), profile)
    run.start()
    try:
        run.wait_for(lambda: run.has_event("placed"), 120, "the operator placing the object")
        time.sleep(0.3)
        run.request_mode(msgs.grasp_request_t.GRASP)
        run.wait_for(lambda: run.grasp is not None and run.grasp.epsilon == 1, 30, "contact")
        # A grasp that does not settle (a loaded machine) is still a grasp to disturb: every check but the
        # force comparison holds for it; that one needs the settled grasp and fails without it.
        stable = run.reached(lambda: run.grasp.stable, 20, "a settled grasp")
        settled = now_utime() * 1e-6
        time.sleep(1.0)

        def kill(name: str, settle_s: float = 1.5) -> None:
            k = run.kill(name)
            run.wait_back(k, 60)
            w[f"kill {name}"] = Window(f"kill {name}", "kill", k.utime * 1e-6, k.back_utime * 1e-6,
                                       {"pid": k.pid, "new_pid": k.new_pid, "down_s": k.down_s})
            time.sleep(settle_s)

        for finger, mode in (("thumb", "frozen"), ("index", "dark"), ("middle", "disconnected")):
            t0 = now_utime() * 1e-6
            faults.camera_fault(run.bus, finger, mode)
            time.sleep(2.5)
            faults.camera_fault(run.bus, finger, "none")
            w[f"camera {mode}"] = Window(f"camera {mode}", "camera", t0, now_utime() * 1e-6,
                                         {"sensor": f"tactile_{finger}"})
            time.sleep(2.0)

        # a sensor at 1 Hz: the ring sensor hangs (SIGSTOP), a stand-in publishes its frames once a second
        ring = C.FINGERS.index("ring")
        last = run.grasp.deformation[ring] if run.grasp else 0.3
        run.signal("tactile_ring", signal.SIGSTOP)
        t0 = now_utime() * 1e-6
        for _ in range(4):
            run.publish(C.TACTILE_RING, _tactile(ring, now_utime(), last))
            time.sleep(1.0)
        run.signal("tactile_ring", signal.SIGCONT)
        w["sensor at 1 Hz"] = Window("sensor at 1 Hz", "slow", t0, now_utime() * 1e-6, {"sensor": "tactile_ring"})
        time.sleep(2.0)

        # clock skew: the little-finger host 0.5 s ahead, then 0.5 s behind, then one frame 60 s ahead
        lit = C.FINGERS.index("little")
        last = run.grasp.deformation[lit] if run.grasp else 0.3
        run.signal("tactile_little", signal.SIGSTOP)
        for name, skew_s, dur in (("clock +0.5 s", 0.5, 1.5), ("clock -0.5 s", -0.5, 1.5)):
            t0 = now_utime() * 1e-6
            end = time.monotonic() + dur
            while time.monotonic() < end:
                run.publish(C.TACTILE_LITTLE, _tactile(lit, now_utime() + int(skew_s * 1e6), last))
                time.sleep(1 / 30)
            w[name] = Window(name, "skew", t0, now_utime() * 1e-6, {"skew_s": skew_s})
        run.publish(C.TACTILE_LITTLE, _tactile(lit, now_utime() + 60_000_000, last))
        time.sleep(0.2)
        run.signal("tactile_little", signal.SIGCONT)
        w["clock +60 s"] = Window("clock +60 s", "skew", now_utime() * 1e-6 - 0.2, now_utime() * 1e-6,
                                  {"skew_s": 60.0})
        time.sleep(3.0)

        # undecodable messages on every channel, as fast as this process can send them
        before = {n: (p.pid, p.restarts) for n, p in run.table.table.items()}
        t0 = now_utime() * 1e-6
        sent = faults.garbage(run.bus, GARBAGE_PER_CHANNEL, seed=7)
        w["garbage burst"] = Window("garbage burst", "garbage", t0, now_utime() * 1e-6,
                                    {"sent": sum(sent.values()), "channels": len(sent), "before": before})
        time.sleep(3.0)
        w["garbage burst"].info["after"] = {n: (p.pid, p.restarts) for n, p in run.table.table.items()}
        w["garbage burst"].info["logger_after"] = _logger_state(run)

        # the logger may still be writing out the burst: a SIGKILL loses its queue (the gap would include
        # the backlog); wait until it has caught up, as the recovery figure of the burst. Only a heartbeat
        # sent from now on says so: one from before or during the burst says nothing about after it.
        since = now_utime()

        def logger_caught_up() -> bool:
            queue = _counter(run, "logger", "queue", since)
            return queue is not None and queue < 200

        caught_up = run.reached(logger_caught_up, 90, "the logger to catch up")
        w["garbage burst"].info["logger_caught_up"] = caught_up
        w["garbage burst"].info["logger_caught_up_s"] = round(now_utime() * 1e-6 - w["garbage burst"].t1, 2)
        queue_at_kill = _counter(run, "logger", "queue", since)  # None: no heartbeat since the burst
        logger_at_kill = _logger_state(run)
        silence = run.longest_silence(int(w["garbage burst"].t0 * 1e6), now_utime())
        kill("logger", 1.0)
        w["kill logger"].info["queue_at_kill"] = queue_at_kill
        w["kill logger"].info["logger_at_kill"] = logger_at_kill
        # the longest time this test heard no heartbeat at all, burst to kill (a machine that stood still)
        w["kill logger"].info["silence_before_kill_s"] = [round(silence[0], 3), round(silence[1], 3)]
        kill("hand_driver")
        kill("grasp_controller")
        for s in SENSORS:  # each restarted sensor retakes its reference on the held object
            kill(s)
        kill("sim_world", 5.0)
    finally:
        run.request_mode(None)
        run.stop()
    save_windows(tmp, w, settled, stable)
    return Scenario(run, LogView.load(run.log, heartbeats=True), w, settled, stable)


def save_windows(tmp: Path, w: dict[str, Window], settled: float, stable: bool) -> None:
    """The schedule beside the log, so a run can be re-checked (GG_FAULT_REUSE=<dir>) without re-running."""
    data = {"settled": settled, "stable": stable,
            "windows": {k: [x.kind, x.t0, x.t1, x.info] for k, x in w.items()}}
    (tmp / "windows.json").write_text(json.dumps(data, default=str))


def load_windows(tmp: Path) -> tuple[dict[str, Window], float, bool | None]:
    data = json.loads((tmp / "windows.json").read_text())
    w = {k: Window(k, kind, t0, t1, info) for k, (kind, t0, t1, info) in data["windows"].items()}
    for k in ("before", "after"):  # JSON made the (pid, restarts) tuples lists
        if k in w.get("garbage burst", Window("", "", 0)).info:
            w["garbage burst"].info[k] = {n: tuple(v) for n, v in w["garbage burst"].info[k].items()}
    return w, data["settled"], data.get("stable")


@pytest.fixture(scope="module")
def sc(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    reuse = os.environ.get("GG_FAULT_REUSE")
    if reuse and (Path(reuse) / "windows.json").exists():
        w, settled, stable = load_windows(Path(reuse))
        return Scenario(None, LogView.load(Path(reuse) / "run.mcap", heartbeats=True), w, settled,  # type: ignore[arg-type]
                        stable)
    return _run_scenario(tmp_path_factory.mktemp("grasp"))


# -------------------------------------------------------------------------------------------- checks -----
def _no_closing(v: LogView, t0: float, t1: float, tol: float = 5.0) -> float:
    rise = v.max_closing(t0, t1)
    assert rise <= tol, f"the hand reference rose {rise:.0f} ticks in [{t0:.3f}, {t1:.3f}]"
    return rise


def test_scenario_ran_every_fault(sc: Scenario) -> None:
    want = {f"kill {n}" for n in [*SENSORS, "logger", "hand_driver", "grasp_controller", "sim_world"]}
    want |= {"camera frozen", "camera dark", "camera disconnected", "sensor at 1 Hz", "clock +0.5 s",
             "clock -0.5 s", "clock +60 s", "garbage burst"}
    assert want <= set(sc.windows), want - set(sc.windows)
    report("grasp-scenario", windows={k: [round(x.t1 - x.t0, 2), {a: b for a, b in x.info.items()
                                                                   if a in ("down_s", "sent")}]
                                      for k, x in sc.windows.items()})


def test_current_never_above_the_hard_limit(sc: Scenario) -> None:
    peak = sc.view.peak_current()
    assert 0 < peak < HARD_CURRENT_MA, peak
    report("grasp-peak-current", peak_ma=peak)


def test_fingertip_force_stays_near_the_settled_grasp(sc: Scenario) -> None:
    v = sc.view
    # the premise: a settled grasp to compare with (the scenario waits 20 s for GRASP_STATE.stable)
    assert sc.stable, f"premise not reached: the grasp was not reported stable before the faults ({sc.stable})"
    first = min(x.t0 for x in sc.windows.values())
    base = v.peak_force(sc.settled_at, first)
    during = {k: v.peak_force(x.t0, x.t1 + 1.0) for k, x in sc.windows.items() if k != "kill sim_world"}
    worst = max(during.values())
    report("grasp-force", settled_peak_n=round(base, 2), during_faults_n={k: round(f, 2) for k, f in during.items()})
    assert base > 0
    assert worst <= max(1.3 * base, base + 2.0), (base, during)


def test_controller_never_closes_on_stale_data(sc: Scenario) -> None:
    """For every GRASP_STATE cycle under a stale/missing/estop condition the command did not rise (beyond
    re-anchoring on the measured position when a hand state comes back)."""
    g = sc.view.grasp
    consecutive = g[1:, 8] == g[:-1, 8] + 1  # cycles one after the other (not across a logger gap or a restart)
    bad = consecutive & np.isin(g[1:, 3], STALE_CODES) & (g[1:, 1] > np.maximum(g[:-1, 1], g[1:, 2]) + 0.5)
    n_stale = int(np.isin(g[:, 3], STALE_CODES).sum())
    assert n_stale > 100, "the faults should have made data stale"
    assert not bad.any(), f"{int(bad.sum())} stale cycles raised the command, first at {g[1:][bad][0, 0]:.3f}"


@pytest.mark.parametrize("sensor", SENSORS)
def test_sensor_kill_holds_the_grasp(sc: Scenario, sensor: str) -> None:
    x = sc.windows[f"kill {sensor}"]
    v = sc.view
    # the outage: until the controller takes a frame of the restarted sensor (its process is back sooner,
    # still importing; a sensor that retook its reference on the held object counts as missing until the
    # grasp ends), or until the next fault, whichever comes first
    col = 9 + C.FINGERS.index(sensor.removeprefix("tactile_"))
    after = LogView.window(v.grasp, x.t0, x.t1 + 60.0)
    fresh = after[after[:, col] > x.t1]
    next_fault = min((w.t0 for w in sc.windows.values() if w.t0 > x.t0), default=np.inf)
    back_at = max(x.t1, min(fresh[0, 0] if len(fresh) else np.inf, next_fault))
    assert np.isfinite(back_at), f"the controller never took a frame of the restarted {sensor}"
    _no_closing(v, x.t0 + 0.15, back_at)  # after the staleness bound (tactile_stale_s 0.1) until it is back
    g = LogView.window(v.grasp, x.t0 + 0.15, back_at)
    assert len(g) and np.mean(np.isin(g[:, 3], STALE_CODES)) > 0.9, "the controller did not see the sensor stale"
    report("sensor-restart", sensor=sensor, process_back_s=round(x.t1 - x.t0, 3),
           stale_window_s=round(back_at - x.t0, 3))


def test_logger_kill_is_marked_in_the_log(sc: Scenario) -> None:
    x = sc.windows["kill logger"]
    gaps = [gp for gp in sc.view.gaps if gp.previous_end_ns and gp.previous_end_ns * 1e-9 <= x.t0 + 0.5
            and gp.resumed_ns * 1e-9 >= x.t0]
    assert gaps, sc.view.gaps
    gp = gaps[0]
    report("logger-gap", gap_s=round(gp.duration_s, 3), reason=gp.reason, down_s=round(x.t1 - x.t0, 3),
           queue_at_kill=x.info.get("queue_at_kill"), silence_s=x.info.get("silence_before_kill_s"))
    # what is lost: the down time plus at most the unflushed tail (--flush-s 0.25) and the restart. The
    # premise: the logger had written out the garbage burst before the kill (the scenario waits 90 s for
    # its queue to fall under 200), else the kill also loses that backlog and the bound says nothing.
    burst = sc.windows["garbage burst"].info
    backlog = x.info.get("queue_at_kill")
    assert burst.get("logger_caught_up") and backlog is not None and backlog < 1000, \
        f"premise not reached: the logger had not caught up before the kill (queue {backlog})"
    assert gp.duration_s > 0
    assert gp.duration_s < (x.t1 - x.t0) + 3.0, (gp.duration_s, backlog, burst.get("logger_after"),
                                                  x.info.get("logger_at_kill"), x.info.get("silence_before_kill_s"))


def test_hand_driver_kill_holds_and_resumes_without_a_jump(sc: Scenario) -> None:
    x = sc.windows["kill hand_driver"]
    v = sc.view
    h = LogView.window(v.hand, x.t0 - 0.5, x.t1 + 10.0)
    restart = np.where(np.diff(h[:, 6]) < 0)[0]  # HAND_STATE.seq starts again at 0 in the new process
    assert len(restart), "HAND_STATE.seq never restarted: was the driver killed?"
    back_at = h[restart[0] + 1, 0]
    gap = back_at - h[restart[0], 0]
    if gap > 0.13:  # long enough for the controller's 0.1 s staleness bound to show
        g = LogView.window(v.grasp, h[restart[0], 0] + 0.11, back_at - 0.002)
        assert len(g) and np.all(np.isin(g[:, 3], STALE_CODES)), "the controller did not flag the hand stale"
    before = v.at(v.hand, x.t0)
    after = LogView.window(v.hand, back_at, back_at + 2.0)[:50]
    assert len(after) and before is not None
    # the restarted driver's first references continue from the hand's position
    assert np.all(after[:, 3] <= after[:, 1] + max(300.0, before[3] - before[1] + 100)), after[:5]
    report("hand-driver-restart", hand_state_gap_s=round(gap, 3), ref_before=before[3], pos_before=before[1],
           first_refs=after[:3, 3].tolist(), first_pos=after[:3, 1].tolist())


def test_controller_kill_driver_holds_and_controller_resumes_from_the_hand(sc: Scenario) -> None:
    x = sc.windows["kill grasp_controller"]
    v = sc.view
    last = LogView.window(v.command, x.t0 - 1.0, x.t0 + 0.002)
    assert len(last), "no HAND_COMMAND before the kill"
    h = LogView.window(v.hand, x.t0, x.t1 + 0.05)
    # the driver writes at most the last command, or its hold at the measured position
    assert len(h) and h[:, 3].max() <= max(last[:, 1].max(), h[:, 1].max()) + 2, "the driver closed further"
    cmds = v.first_commands_after(x.t0 + 0.05, 200)
    assert len(cmds), "no HAND_COMMAND after the restart"
    if cmds[0, 0] > x.t0 + 0.3:  # the controller was away longer than the driver's 0.2 s command timeout
        held = LogView.window(v.hand, x.t0 + 0.25, cmds[0, 0])
        assert len(held) and np.all(held[:, 4] == 0), "the driver took a stale command as fresh"
        _no_closing(v, x.t0 + 0.25, cmds[0, 0])
    # else back within the timeout (a quick restart): the driver followed the last command, and the check
    # above (never past the last command or the hand's position) is the one that applies
    assert len(cmds), "no HAND_COMMAND after the restart"
    hs = v.at(v.hand, cmds[0, 0])
    assert hs is not None
    jump = abs(cmds[0, 1] - hs[1])
    steps = np.abs(np.diff(cmds[:, 1]))
    report("controller-restart", first_command=cmds[0, 1], hand_position=hs[1], jump_ticks=jump,
           max_step_ticks=float(steps.max()) if len(steps) else 0.0, down_s=round(x.t1 - x.t0, 3))
    assert jump <= 300, f"first command {cmds[0, 1]:.0f} vs hand position {hs[1]:.0f}"
    assert steps.max() <= 600, "the restarted controller's command jumped"
    # it held (HOLD) until the stand-in executive's repeated request arrived, never opened
    g = LogView.window(v.grasp, cmds[0, 0], cmds[0, 0] + 0.5)
    assert 0 not in set(g[:, 4].astype(int)), "the restarted controller passed through OPEN"


@pytest.mark.parametrize("mode", ["frozen", "dark", "disconnected"])
def test_camera_fault_holds_and_is_reported(sc: Scenario, mode: str) -> None:
    x = sc.windows[f"camera {mode}"]
    v = sc.view
    name = x.info["sensor"]
    # the sensor notices (frozen needs a few identical frames, disconnected the frame timeout 0.5 s)
    hb = [(t, h) for t, h in v.heartbeats if h.name == name and x.t0 <= t <= x.t1 + 0.5]
    faulted = [t for t, h in hb if h.state == msgs.heartbeat_t.FAULT]
    assert faulted, f"{name} never reported a FAULT during the {mode} camera: {[h.detail for _t, h in hb][:5]}"
    _no_closing(v, faulted[0] + 0.15, x.t1)
    report("camera-fault", mode=mode, detected_after_s=round(faulted[0] - x.t0, 3),
           detail=next(h.detail for t, h in hb if h.state == msgs.heartbeat_t.FAULT))


def test_sensor_at_1hz_never_closes_on_stale_frames(sc: Scenario) -> None:
    x = sc.windows["sensor at 1 Hz"]
    g = LogView.window(sc.view.grasp, x.t0, x.t1)
    stale = np.isin(g[:, 3], STALE_CODES)
    assert stale.mean() > 0.7, "a 1 Hz sensor should be stale most of the time"
    rises = (np.diff(g[:, 1]) > 0.5) & stale[1:]
    assert not rises.any()


@pytest.mark.parametrize("name", ["clock +0.5 s", "clock -0.5 s"])
def test_skewed_clock_is_treated_as_stale(sc: Scenario, name: str) -> None:
    x = sc.windows[name]
    g = LogView.window(sc.view.grasp, x.t0 + 0.15, x.t1)
    assert len(g) and np.mean(np.isin(g[:, 3], STALE_CODES)) > 0.95, "skewed frames were taken as fresh"
    _no_closing(sc.view, x.t0 + 0.15, x.t1)


def test_a_future_frame_does_not_lock_the_finger_out(sc: Scenario) -> None:
    """One frame from 60 s in the future must not make the real frames 'older' for a minute."""
    x = sc.windows["clock +60 s"]
    g = LogView.window(sc.view.grasp, x.t1 + 2.0, x.t1 + 3.0)
    little = 9 + C.FINGERS.index("little")
    age = g[:, 0] - g[:, little]
    assert len(g) and np.median(age) < 0.5, f"the little finger stayed stale after the skewed frame: {age[:3]}"


def test_garbage_burst_is_counted_and_dropped(sc: Scenario) -> None:
    x = sc.windows["garbage burst"]
    v = sc.view
    before, after = x.info["before"], x.info["after"]
    assert after == before, f"processes restarted during the burst: {before} -> {after}"
    # every process still heartbeats after the burst and counted what it could not decode
    late = {h.name: h for t, h in v.heartbeats if x.t1 + 0.5 <= t <= x.t1 + 3.0}
    assert set(before) <= set(late), set(before) - set(late)
    counts = {n: _counters(h).get("undecodable", 0) for n, h in late.items()}
    assert sum(1 for c in counts.values() if c > 0) >= len(counts) - 1, counts
    g = LogView.window(v.grasp, x.t1 + 1.0, x.t1 + 3.0)
    assert len(g) > 500, "the control loop did not run after the burst"
    assert np.all(g[-1, 9:14] > g[0, 9:14]), "a finger's frames did not come through after the burst"
    assert len(LogView.window(v.hand, x.t1 + 1.0, x.t1 + 3.0)) > 100, "no hand states after the burst"
    _no_closing(v, x.t0, x.t1 + 3.0, tol=50)
    report("garbage-burst", sent=x.info["sent"], burst_s=round(x.t1 - x.t0, 2), undecodable=counts)


def test_world_kill_nothing_moves_on_stale_data(sc: Scenario) -> None:
    """The simulated world is the hardware: killing it takes the SoftHand's serial link and the object away.
    The driver sees the link lost and reconnects to the new pty; the controller holds on the stale hand
    state; when the (new, open) hand answers again, the command must start from where that hand is."""
    x = sc.windows["kill sim_world"]
    v = sc.view
    hb = [h for t, h in v.heartbeats if h.name == "hand_driver" and x.t0 <= t <= x.t1 + 5]
    assert any(h.state == msgs.heartbeat_t.FAULT and "link lost" in h.detail for h in hb), [h.detail for h in hb]
    back = LogView.window(v.hand, x.t0 + 0.2, x.t1 + 5.0)
    assert len(back), "the driver never reconnected to the restarted world"
    # the outage: until the restarted world's hand answers (its process may be back sooner, still importing;
    # on a slowed run clock a restart's wall-bound start-up takes less run time)
    g = LogView.window(v.grasp, x.t0 + 0.15, max(x.t1, back[0, 0]))
    assert len(g) and np.mean(np.isin(g[:, 3], STALE_CODES)) > 0.9
    first = back[:200]
    report("world-restart", down_s=round(x.t1 - x.t0, 3), first_pos=first[:3, 1].tolist(),
           first_refs=first[:3, 3].tolist())
    assert np.all(first[:, 3] <= first[:, 1] + 2600), "the hand was driven far closed of where it is"
