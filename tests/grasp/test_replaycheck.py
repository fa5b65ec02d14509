"""Regression by replay: the committed MCAP fixtures re-run through a fresh controller reproduce the
recording exactly; tampering, gaps, late starts and wrong settings are reported as they should be."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.grasp.control import GRASP, OPEN, ControllerConfig
from gentlegrasp.grasp.replaycheck import replay
from gentlegrasp.logs import LogWriter, iter_messages
from tools import make_fixtures, replay_check

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = sorted((ROOT / "tests" / "fixtures").glob("*.mcap"))


def states_of(path: Path) -> list:
    return [m.msg for m in iter_messages(path, channels=[channels.GRASP_STATE])]


@pytest.fixture(scope="module")
def offline_states():
    return make_fixtures.simulate_offline(ControllerConfig(), seconds=2.5)


def copy(m):
    return msgs.grasp_state_t.decode(m.encode())


# -- the committed fixtures --------------------------------------------------------------------------
def test_there_are_small_fixtures():
    assert {p.name for p in FIXTURES} >= {"grasp_offline.mcap", "grasp_process.mcap"}
    assert all(p.stat().st_size < 1_000_000 for p in FIXTURES)


@pytest.mark.parametrize("path", FIXTURES, ids=lambda p: p.name)
def test_fixture_replays_exactly(path):
    states = states_of(path)
    res = replay_check.check_files([str(path)])
    assert res.divergence is None, res.summary()
    assert res.ok and res.compared >= len(states) // 2
    # the fixture exercises the controller: a grasp with contact, and the PI in force
    assert any(s.mode == GRASP and s.epsilon == 1 for s in states)
    if path.name in ("grasp_offline.mcap", "grasp_process.mcap"):  # the scripted scenario, settled too
        assert any(s.stable for s in states) and max(s.settle_time_s for s in states) > 0
        assert res.compared == len(states) and {s.safety for s in states} >= {0, 1, 3}


def test_fixture_hand_commands_match_grasp_state():
    path = ROOT / "tests" / "fixtures" / "grasp_process.mcap"
    by_utime = {}
    cmds = []
    for m in iter_messages(path, channels=[channels.GRASP_STATE, channels.HAND_COMMAND]):
        if m.channel == channels.GRASP_STATE:
            by_utime[m.msg.utime] = m.msg
        else:
            cmds.append(m.msg)
    matched = [(c, by_utime[c.utime]) for c in cmds if c.utime in by_utime]
    assert len(matched) > 1000
    for c, s in matched:
        assert c.reference == round(s.command) and c.tactile_utime == s.tactile_utime


def test_offline_fixture_generation_is_deterministic(offline_states):
    """The offline generator is a pure function of the controller and plant code (the committed file
    itself changes whenever the plant model does; replaying it checks the controller alone)."""
    again = make_fixtures.simulate_offline(ControllerConfig(), seconds=2.5)
    assert [m.encode() for m in again] == [m.encode() for m in offline_states]


# -- the pure checker --------------------------------------------------------------------------------
def test_replay_detects_a_changed_output(offline_states):
    states = [copy(m) for m in offline_states]
    states[1500].command += 0.5
    res = replay(states)
    d = res.divergence
    assert d is not None and (d.index, d.seq, d.field) == (1500, 1500, "command")
    assert d.recorded == offline_states[1500].command + 0.5 and d.recomputed == offline_states[1500].command


def test_replay_detects_a_changed_input_effect(offline_states):
    states = [copy(m) for m in offline_states]
    i = next(k for k, m in enumerate(states) if m.epsilon == 1)
    states[i].deformation = [0.0] * 5  # the recorded input no longer explains the recorded output
    res = replay(states)
    assert res.divergence is not None and res.divergence.index == i
    assert res.divergence.field in ("command", "epsilon")


def test_replay_with_other_settings_diverges_at_once(offline_states):
    res = replay(offline_states, ControllerConfig(kp_mu=1000.0))
    assert res.divergence is not None and res.compared == 1 and "other controller settings" in res.summary()


def test_replay_tolerance(offline_states):
    states = [copy(m) for m in offline_states]
    states[900].integral += 1e-9
    assert not replay(states).ok
    assert replay(states, tol=1e-6).ok


def test_late_start_and_gaps_resync_at_a_clean_cycle(offline_states):
    late = offline_states[100:]  # the logger started after the controller (mode OPEN there)
    assert late[0].mode == OPEN
    res = replay(late)
    assert res.ok and res.skipped == 1 and res.compared == len(late) - 1
    # a gap inside a grasp: nothing compared until the next OPEN/RELEASE cycle (none here)
    grasp_gap = offline_states[:1000] + offline_states[1010:]
    res = replay(grasp_gap)
    assert res.divergence is None and res.gaps == [(999, 10)]
    assert res.compared == 1000 and res.skipped == len(grasp_gap) - 1000
    # a gap while open: resumes right after it
    open_gap = offline_states[:150] + offline_states[160:]
    res = replay(open_gap)
    assert res.ok and res.gaps == [(149, 10)] and res.skipped == 1


def test_nothing_to_compare_is_not_ok(offline_states):
    mid_grasp = [m for m in offline_states if m.mode == GRASP][100:300]
    res = replay(mid_grasp)
    assert not res.ok and res.compared == 0 and "NOTHING COMPARED" in res.summary()


# -- the command-line tool -----------------------------------------------------------------------------
def test_tool_exit_codes(tmp_path, offline_states):
    good = tmp_path / "good.mcap"
    make_fixtures.write_states(good, offline_states, ControllerConfig())
    tool = [sys.executable, str(ROOT / "tools" / "replay_check.py")]
    r = subprocess.run([*tool, str(good)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr
    bad = tmp_path / "bad.mcap"
    states = [copy(m) for m in offline_states]
    states[1200].stable = not states[1200].stable
    with LogWriter(bad) as w:
        for m in states:
            w.write(channels.GRASP_STATE, m.encode(), m.utime * 1000)
    r = subprocess.run([*tool, str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "cycle 1200" in r.stdout and "stable" in r.stdout, r.stdout
    r = subprocess.run([*tool, str(good), "--kp-mu", "999"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1  # flags override the recorded settings
    r = subprocess.run([*tool, str(tmp_path / "missing.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such file" in r.stderr
