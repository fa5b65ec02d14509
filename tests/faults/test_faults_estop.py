"""E-stop through the whole simulated system: every actuator path stops, and how fast (measured).

One launch. The UR emulator runs with --ignore-estop, as a real UR controller (which hears no LCM): the
arm stops only through the executive's ur_rtde stopL, the path being measured. SIM_ARM is published at
every controller cycle (125 Hz in the sim profile, as a CB-series UR5), so the first decelerating sample
is the cycle that acted on the stop. The first ESTOP comes while the arm carries (or returns) at speed
with the hand closed; ESTOP pulses while the hand holds then give the controller's and the hand
driver's latency distributions; then the ESTOP is released and engaged again in each of the next
handovers while the arm moves, for the arm's distribution. The 10 ms target is a measurement reported
(docs/reliability.md); on a loaded 2-core machine the test asserts generous bounds only.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from faultlib import LOGGER_RAW, LogView, S, SystemRun, faults, realtime, report

from gentlegrasp.comms import channels as C

PULSES = 12
ARM_STOPS = 4  # more ESTOPs while the arm moves, one per handover


def estop(run: SystemRun, engaged: bool, reason: str) -> None:
    """Stamp and send the ESTOP at once, as an E-stop button's node would: from a real-time thread, so
    that the test process's own scheduling delay is not counted as the actuators' latency."""
    with realtime(60):
        faults.publish_estop(run.bus, engaged, reason)


@pytest.mark.system
@pytest.mark.timeout(900)
def test_estop_stops_every_actuator(tmp_path: Path, lcm_url: str) -> None:
    profile = faults.derive_profile(
        tmp_path / "estop.toml", name="faults-estop", stop_when="",
        options={"ur_emulator": {"--ignore-estop": "", "--sim-rate": "500"},
                 "executive": {"--trials": str(2 + 2 * ARM_STOPS)}, "logger": LOGGER_RAW},
    )
    with SystemRun(tmp_path, lcm_url, profile) as run:
        # a carry (or, if the grasp did not settle, a return): the arm at speed with the hand closed. On a
        # loaded machine a handover may abort first (no valid target in time): the next one is taken then
        run.wait_for(lambda: run.phase in (S.CARRY, S.RETURN) and run.arm_speed > 0.05, 600, "the arm carrying")
        trial = run.trial
        estop(run, True, "fault test: first ESTOP")
        end = run.wait_phase(S.ABORTED, 10, trial=trial)
        assert "ESTOP" in end.msg.detail, end.msg.detail
        time.sleep(1.0)
        for _ in range(PULSES):  # the hand holds the object (or what is left of the grasp): pulse
            estop(run, False, "fault test: release")
            time.sleep(0.25)
            estop(run, True, "fault test: pulse")
            time.sleep(0.25)
        assert run.trial <= trial + 1, "the executive ran trials while the ESTOP was engaged"
        arm_stops = 0
        deadline = time.monotonic() + 240
        while arm_stops < ARM_STOPS and time.monotonic() < deadline:
            estop(run, False, "fault test: release for the next handover")
            last = run.trial
            # the next handover starts 3 s after the release (--estop-rearm-s); take the arm at speed
            if not run.reached(lambda last=last: run.trial > last and run.arm_speed > 0.05
                               and run.phase not in (S.DONE, S.ABORTED), 60, "the arm moving in the next handover"):
                # out of trials (handovers that aborted before the arm moved): the count below says whether
                # enough stops were made; anything else is a failure here
                assert run.trial >= 2 + 2 * ARM_STOPS, f"timed out waiting for the arm to move\n{run.tail()}"
                break
            moving = run.trial
            estop(run, True, "fault test: stop the moving arm")
            arm_stops += 1
            end = run.wait_phase(S.ABORTED, 10, trial=moving)
            assert "ESTOP" in end.msg.detail, end.msg.detail
            time.sleep(1.0)  # the arm comes to rest (< 1.5 s, asserted from the log)
        run.stop()
    v = LogView.load(run.log)
    lat = v.estop_latencies()
    assert len(lat) == PULSES + 1 + arm_stops, [round(r["utime"], 3) for r in lat]
    assert arm_stops >= ARM_STOPS // 2, f"only {arm_stops} of {ARM_STOPS} more ESTOPs found the arm moving"
    first = lat[0]
    arm = [lat[0]] + [r for r in lat[PULSES + 1:] if np.isfinite(r.get("arm_decel", np.nan))]
    assert len(arm) >= 1 + ARM_STOPS // 2, lat[PULSES + 1:]
    for r in arm:  # every stop of a moving arm: braking begins and the arm comes to rest
        assert r["arm_decel"] < 0.5 and r["arm_stopped"] < 1.5, r
    timed = [r for r in arm if not r["arm_was_slowing"]]  # braking on its own already: not a latency
    # the arm was moving and stopped through ur_rtde; the executive aborted
    assert first["arm_speed"] > 0.05
    assert first["arm_decel"] < 0.5 and first["arm_stopped"] < 1.5, first
    after = LogView.window(v.sim_arm, first["utime"] + first["arm_stopped"], first["utime"] + 3.0)
    assert len(after) and after[:, 1].max() < 1e-3, "the arm moved again during the ESTOP"
    ctl = np.array([r["controller"] for r in lat])
    drv = np.array([r["hand_driver"] for r in lat if not np.isnan(r["hand_driver"])])
    assert np.all(ctl < 0.5) and np.median(ctl) < 0.1, ctl
    assert len(drv) >= PULSES // 2 and np.all(drv < 0.5) and np.median(drv) < 0.1, drv
    assert max(r["closing_ticks"] for r in lat) <= 5, "the hand closed further during an ESTOP"
    # GRASP_STATE shows safety=3 (estop) while engaged
    g = LogView.window(v.grasp, first["utime"] + first["controller"], first["utime"] + 1.0)
    assert len(g) and np.all(g[:, 3] == 3)
    assert v.peak_current() < 500
    report("estop", controller_ms=(ctl * 1e3).round(2).tolist(), hand_driver_ms=(drv * 1e3).round(2).tolist(),
           arm_decel_ms=[round(r["arm_decel"] * 1e3, 2) for r in timed],
           arm_stopped_ms=[round(r["arm_stopped"] * 1e3, 2) for r in timed],
           arm_speed=[round(r["arm_speed"], 3) for r in timed], arm_already_slowing=len(arm) - len(timed),
           executive_ms=logged_estop_ms(run.output, "executive", "arm stop sent"),
           hand_driver_rx_ms=logged_estop_ms(run.output, "hand_driver", "handled"),
           samples=len(lat), channels=sorted(k for k in v.counts if k == C.ESTOP))


def logged_estop_ms(launch_output: str, process: str, words: str) -> list[float]:
    """A process's own account of each ESTOP it acted on, from its log line: ms from the ESTOP's utime
    until (executive) its stopL was sent, the part of the arm's latency before the UR controller's cycle;
    (hand driver) its handler ran, the part before the next serial round trip."""
    out = []
    for line in launch_output.splitlines():
        if f"[{process}]" in line and words in line and "ESTOP" in line and "released" not in line:
            try:
                out.append(float(line.split(words, 1)[1].split("ms", 1)[0]))
            except ValueError:
                pass
    return out
