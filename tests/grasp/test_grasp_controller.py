"""The grasp controller node and process (procs/grasp_controller.py): its input cache, config flags, start in
OPEN, mode requests, stale-data hold, e-stop, heartbeat counters, clean exit."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fakes import ControllerRig, tactile

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.grasp.control import GRASP, HOLD, OPEN, SAFE_ESTOP, SAFE_OK, SAFE_STALE_TACTILE
from gentlegrasp.grasp.inputs import InputCache
from gentlegrasp.node.runtime import heartbeat_counters

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ("-m", "procs.grasp_controller")


# -- the input cache (no bus) -----------------------------------------------------------------------
def test_cache_keeps_newest_and_rejects_bad_frames():
    c = InputCache()
    ch = channels.TACTILE_CHANNELS
    c.on_tactile(tactile(2, 2000, 0.3), ch[2], 0)
    c.on_tactile(tactile(2, 1000, 0.9), ch[2], 0)  # older, arriving late: ignored
    assert c.deformation[2] == 0.3 and c.tactile_utimes[2] == 2000
    c.on_tactile(tactile(1, 3000, 0.5), ch[2], 0)  # finger does not match its channel
    c.on_tactile(tactile(2, 3000, float("nan")), ch[2], 0)
    assert c.deformation[2] == 0.3 and c.counters["rejected"] == 2
    r = msgs.grasp_request_t()
    r.mode, r.has_setpoint, r.setpoint = 9, False, 0.0
    c.on_request(r, channels.GRASP_REQUEST, 0)
    r.mode, r.has_setpoint, r.setpoint = GRASP, True, 1.7
    c.on_request(r, channels.GRASP_REQUEST, 0)
    assert c.mode == OPEN and c.counters["rejected"] == 4
    r.setpoint = 0.4
    c.on_request(r, channels.GRASP_REQUEST, 0)
    assert c.mode == GRASP and c.setpoint == 0.4
    r.mode, r.has_setpoint = HOLD, False
    c.on_request(r, channels.GRASP_REQUEST, 0)
    assert c.mode == HOLD and c.setpoint is None
    x = c.inputs(5000)
    assert x.tactile_utimes == (0, 0, 2000, 0, 0) and x.mode == HOLD


def test_every_config_field_is_a_flag():
    import argparse

    from gentlegrasp.grasp.control import add_config_flags, config_from_args

    ap = argparse.ArgumentParser()
    add_config_flags(ap)
    cfg = config_from_args(ap.parse_args(["--kp-mu", "1234", "--estop-action", "open"]))
    assert cfg.kp_mu == 1234.0 and cfg.estop_action == "open"


def test_bad_config_is_a_clear_error(lcm_url):
    r = subprocess.run([sys.executable, *SCRIPT, "--tactile-stale-s", "-1"], cwd=ROOT, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2
    assert "tactile_stale_s must be a positive number" in r.stderr and "Traceback" not in r.stderr


# -- the running process -------------------------------------------------------------------------------
@pytest.mark.parametrize("controller", ["slip", "paper"])  # the default, and the paper's alone
def test_process_runs_modes_safety_and_heartbeat(procs, lcm_url, controller):
    rig = ControllerRig(lcm_url)
    p = procs.start(*SCRIPT, "--rate", "500", "--tactile-stale-s", "0.1", "--controller", controller,
                    "--log-level", "WARNING")
    # starts in OPEN: opens from where the hand is
    s = rig.wait_for(lambda s: s.safety == SAFE_OK and s.command == 0.0, timeout=10.0)
    assert s.mode == OPEN and rig.commands and rig.commands[0].reference <= 3000
    n0 = len(rig.states)
    rig.pump(0.5)
    assert 150 <= len(rig.states) - n0 <= 300  # ~500 Hz (loosely: a loaded 2-core machine)
    seqs = [m.seq for m in rig.states[n0:]]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    # GRASP: approach closes; the command carries the newest tactile capture utime
    rig.request(GRASP)
    s = rig.wait_for(lambda s: s.mode == GRASP and s.command > 500)
    assert s.epsilon == 0 and s.safety == SAFE_OK
    cmd = rig.commands[-1]
    assert 0 < cmd.tactile_utime <= cmd.utime and cmd.tactile_utime >= rig.last_tactile_utime - 40_000
    # tactile stops: stale, no further closing
    rig.tactile_on = False
    s = rig.wait_for(lambda s: s.safety == SAFE_STALE_TACTILE)
    rig.pump(0.2)
    held = [m.command for m in rig.states if m.utime > s.utime]
    assert held and max(held) <= s.command and rig.states[-1].safety == SAFE_STALE_TACTILE
    rig.tactile_on = True
    rig.wait_for(lambda s: s.safety == SAFE_OK)
    # e-stop holds
    rig.estop(True)
    s = rig.wait_for(lambda s: s.safety == SAFE_ESTOP and s.estop)
    rig.pump(0.1)
    assert {m.command for m in rig.states if m.utime >= s.utime} == {s.command}
    rig.estop(False)
    rig.wait_for(lambda s: s.safety == SAFE_OK)
    hb = [h for h in rig.heartbeats if h.name == "grasp_controller"]
    assert hb
    counters = heartbeat_counters(hb[-1])
    assert counters["cycles"] > 500 and counters["stale_tactile_events"] >= 1 and counters["estop_events"] == 1
    assert counters["requests"] == 1
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=5)
    assert p.returncode == 0, out
    assert b"Traceback" not in out


def test_real_time_loop_over_its_duty_cap_rests_and_says_so(procs, lcm_url):
    """Under --priority the loop keeps to --max-duty of a core: over it, it rests out the window and its
    heartbeat counts the rests as `rested` (without SCHED_FIFO rights the cap applies all the same)."""
    rig = ControllerRig(lcm_url)
    procs.start(*SCRIPT, "--rate", "1000", "--priority", "1", "--max-duty", "0.01", "--log-level", "WARNING")
    rig.wait_first_state(20.0)

    def rested() -> int:
        hb = [h for h in rig.heartbeats if h.name == "grasp_controller"]
        return heartbeat_counters(hb[-1])["rested"] if hb else 0

    end = time.monotonic() + 10.0
    while rested() == 0:
        assert time.monotonic() < end, "no heartbeat counted a rest under a 1 % duty cap"
        rig.pump(0.05)
    n0 = len(rig.states)
    rig.pump(0.3)
    assert len(rig.states) > n0  # resting, not stopped


@pytest.mark.parametrize("sig", [signal.SIGINT])
def test_clean_exit_on_signal_without_inputs(procs, sig):
    p = procs.start(*SCRIPT, "--log-level", "INFO")
    time.sleep(1.5)
    p.send_signal(sig)
    out, _ = p.communicate(timeout=5)
    assert p.returncode == 0 and b"stopped after" in out


def test_slip_controller_process_records_its_own_state_and_replays(procs, lcm_url):
    """--controller slip: GRASP_SLIP_STATE beside every GRASP_STATE (same seq and utime), the shear
    readings it used among its inputs, and the recording re-runs exactly (gentlegrasp.grasp.replaycheck)."""
    from gentlegrasp.grasp.replaycheck import replay_slip

    rig = ControllerRig(lcm_url)
    slips: list = []
    rig.bus.subscribe(channels.GRASP_SLIP_STATE, msgs.grasp_slip_state_t, lambda m, c, r: slips.append(m),
                      queue=5000)
    pub = rig.pump

    def pump(seconds: float) -> None:  # the five sensors' shear readings beside their Delta
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            before = rig._next_tactile
            pub(0.005)
            if rig._next_tactile != before:
                for i, ch in enumerate(channels.SHEAR_CHANNELS):
                    m = msgs.tactile_shear_t()
                    m.utime, m.finger, m.pressed = rig.last_tactile_utime, i, 100 if rig.defs[i] > 0.05 else 0
                    m.shear_x = 0.02
                    rig.bus.publish(ch, m)

    rig.pump = pump
    p = procs.start(*SCRIPT, "--rate", "500", "--controller", "slip", "--log-level", "WARNING")
    rig.wait_for(lambda s: s.safety == SAFE_OK, timeout=10.0)
    rig.request(GRASP)
    rig.defs = [0.5] * 5
    rig.wait_for(lambda s: s.mode == GRASP and s.epsilon == 1)
    rig.pump(0.5)
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=5)
    assert p.returncode == 0
    by_seq = {m.seq: m for m in slips}
    pairs = [(s, by_seq[s.seq]) for s in rig.states if s.seq in by_seq]
    assert len(pairs) > 0.9 * len(rig.states) > 100
    assert all(sm.utime == s.utime for s, sm in pairs)
    assert any(sm.shear_utimes[0] > 0 and sm.pressed[0] == 100 for _s, sm in pairs)
    res = replay_slip(rig.states, slips)
    assert res.divergence is None and res.compared > 100, res.summary()
