"""Process replay: the recorded inputs of grasp_node.mcap drive the whole controller node, whose input rules
must rebuild every cycle: its GRASP_STATE and HAND_COMMAND equal the recording, and breaking any one rule
shows as a divergence."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from gentlegrasp.comms import channels
from gentlegrasp.grasp.inputs import InputCache
from gentlegrasp.grasp.node_replay import INPUT_CHANNELS, replay_controller_node
from gentlegrasp.logs import iter_messages

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "grasp_node.mcap"


@pytest.fixture(scope="module")
def recorded() -> list[tuple[str, bytes, int]]:
    chans = [*INPUT_CHANNELS, channels.GRASP_STATE, channels.HAND_COMMAND]
    return [(m.channel, m.data, m.log_time_ns // 1000) for m in iter_messages(FIXTURE, channels=chans, decode=False)]


def test_the_node_reproduces_the_recorded_cycles_and_commands(recorded) -> None:
    res = replay_controller_node(recorded)
    assert res.ok, res.summary()
    n_states = sum(ch == channels.GRASP_STATE for ch, _, _ in recorded)
    n_commands = sum(ch == channels.HAND_COMMAND for ch, _, _ in recorded)
    assert res.compared == res.cycles == n_states and res.commands == n_commands > 500
    # the scenario reached the rules: two messages from the future, a frame claiming another finger, a NaN,
    # an unknown mode and an out-of-range setpoint rejected; one finger re-referenced during the grasp
    assert res.counters["rejected"] == 6 and res.counters["rereferenced_in_grasp"] == 1


def _no_future_rejection(monkeypatch) -> None:
    monkeypatch.setattr(InputCache, "_from_future", lambda self, utime, recv: False)


def _no_lockout(monkeypatch) -> None:
    on_tactile = InputCache.on_tactile

    def patched(self, msg, ch, recv):
        start, self.episode_start = self.episode_start, 0
        try:
            on_tactile(self, msg, ch, recv)
        finally:
            self.episode_start = start

    monkeypatch.setattr(InputCache, "on_tactile", patched)


def _older_frames_taken(monkeypatch) -> None:
    on_tactile = InputCache.on_tactile

    def patched(self, msg, ch, recv):
        i = channels.TACTILE_CHANNELS.index(ch)
        kept, self.tactile_utimes[i] = self.tactile_utimes[i], 0
        on_tactile(self, msg, ch, recv)
        if self.tactile_utimes[i] == 0:
            self.tactile_utimes[i] = kept

    monkeypatch.setattr(InputCache, "on_tactile", patched)


def _any_finger_taken(monkeypatch) -> None:
    on_tactile = InputCache.on_tactile

    def patched(self, msg, ch, recv):
        msg.finger = channels.TACTILE_CHANNELS.index(ch)
        on_tactile(self, msg, ch, recv)

    monkeypatch.setattr(InputCache, "on_tactile", patched)


def _nan_taken_as_a_value(monkeypatch) -> None:
    on_tactile = InputCache.on_tactile

    def patched(self, msg, ch, recv):
        if not math.isfinite(msg.deformation):
            msg.deformation = 0.5
        on_tactile(self, msg, ch, recv)

    monkeypatch.setattr(InputCache, "on_tactile", patched)


def _setpoint_clipped_not_refused(monkeypatch) -> None:
    on_request = InputCache.on_request

    def patched(self, msg, ch, recv):
        if msg.has_setpoint:
            msg.setpoint = min(msg.setpoint, 0.9)
        on_request(self, msg, ch, recv)

    monkeypatch.setattr(InputCache, "on_request", patched)


def _estop_ignored(monkeypatch) -> None:
    monkeypatch.setattr(InputCache, "on_estop", lambda self, msg, ch, recv: None)


@pytest.mark.parametrize("broken", [_no_future_rejection, _no_lockout, _older_frames_taken, _any_finger_taken,
                                    _nan_taken_as_a_value, _setpoint_clipped_not_refused, _estop_ignored],
                         ids=lambda f: f.__name__.strip("_"))
def test_a_broken_input_rule_diverges(recorded, monkeypatch, broken) -> None:
    broken(monkeypatch)
    res = replay_controller_node(recorded)
    assert res.divergence is not None, res.summary()


def test_an_input_the_logger_lost_ends_the_replay_there_without_a_divergence(recorded) -> None:
    frames = [k for k, (ch, _, _) in enumerate(recorded) if ch == channels.TACTILE_CHANNELS[0]]
    cut = recorded[: frames[20]] + recorded[frames[20] + 1:]
    res = replay_controller_node(cut)
    assert res.divergence is None and 0 < res.compared < res.cycles
    assert any("the log does not have" in n for n in res.notes), res.summary()


def test_the_tool_replays_the_node(tmp_path) -> None:
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "replay_check.py"), "--node", str(FIXTURE)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "OK: every GRASP_STATE and HAND_COMMAND" in r.stdout, r.stdout + r.stderr
