"""Replay regression of the slip-aware controller: the committed recording (tests/fixtures/
grasp_slip_offline.mcap) re-run through a fresh SlipController gives the same commands and the same
slip-layer outputs on every cycle, and it is a recording where that layer decides the commands."""

from __future__ import annotations

from pathlib import Path

from gentlegrasp.comms import channels
from gentlegrasp.grasp.control import ControllerConfig
from gentlegrasp.grasp.replaycheck import replay, replay_slip
from gentlegrasp.grasp.slip import GUARD_STALE_SHEAR, SlipConfig
from gentlegrasp.logs import iter_messages
from tools import make_fixtures, replay_check

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "grasp_slip_offline.mcap"


def recorded():
    states, slips = [], []
    for m in iter_messages(FIXTURE, channels=[channels.GRASP_STATE, channels.GRASP_SLIP_STATE]):
        (states if m.channel == channels.GRASP_STATE else slips).append(m.msg)
    return states, slips


def test_slip_fixture_replays_every_cycle_exactly():
    states, slips = recorded()
    assert len(states) == len(slips) > 3000
    res = replay_slip(states, slips, ControllerConfig(), SlipConfig())
    assert res.ok and res.divergence is None and res.compared == len(states), res.summary()
    tool = replay_check.check_files([str(FIXTURE)])  # the tool finds GRASP_SLIP_STATE and the settings itself
    assert tool.ok and tool.compared == len(states) and "slip-aware" in tool.summary(), tool.summary()


def test_the_slip_layer_decides_the_recorded_commands():
    """Floor, ratchet and the stale guard all occur, and the paper's controller alone would not have given
    these commands: replaying the GRASP_STATE stream without the slip layer diverges."""
    states, slips = recorded()
    assert any(s.floor > 0 and s.load_ticks > 300 for s in slips) and any(s.slip_ticks > 0 for s in slips)
    assert {s.guard for s in slips} >= {0, GUARD_STALE_SHEAR}
    # under a floor the grip never opens below it (it closes towards it at the controller's rate)
    held = [(a.command, b.command, sl.floor) for a, b, sl in zip(states, states[1:], slips[1:], strict=False)
            if sl.floor > 0 and b.safety == 0]
    assert len(held) > 100 and all(new >= min(old, floor) - 1e-9 for old, new, floor in held)
    paper_only = replay(states, ControllerConfig())
    assert paper_only.divergence is not None
    assert slips[paper_only.divergence.index].floor > 0  # it parts from the paper's where the floor acts


def test_the_committed_fixture_is_what_the_generator_makes_now():
    """Regenerating gives the committed messages bit for bit (the scenario and the plant are unchanged)."""
    states, slips = make_fixtures.simulate_offline_slip(ControllerConfig(), SlipConfig())
    rec_states, rec_slips = recorded()
    assert [m.encode() for m in states] == [m.encode() for m in rec_states]
    assert [m.encode() for m in slips] == [m.encode() for m in rec_slips]
