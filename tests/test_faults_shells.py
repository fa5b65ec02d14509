"""Regression tests for the process-shell bugs the fault suite found (each fix has its test here).

Small: one or two real processes on a private bus, no full system.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp import channels as C
from gentlegrasp.bus import Bus, now_utime

S = msgs.handover_status_t


def _status(phase: int, trial: int = 1) -> msgs.handover_status_t:
    m = msgs.handover_status_t()
    m.utime, m.trial, m.phase, m.phase_name = now_utime(), trial, phase, "x"
    return m


@pytest.mark.timeout(90)
def test_sim_world_keeps_publishing_truth_after_offering_the_next_object(tmp_path: Path, lcm_url: str, procs) -> None:
    """A new trial's world starts at time 0: the SIM_* publishing ticks must start again with it (they
    kept the old world's schedule, so markers, contacts and object truth stopped for as long as the
    previous trial had run; the tracker then saw no frames and the next approach waited for a target)."""
    bus = Bus(lcm_url)
    arrivals: dict[str, list[float]] = {C.SIM_MARKERS: [], C.SIM_CONTACT: [], C.SIM_OBJECT: []}
    for ch, t in ((C.SIM_MARKERS, msgs.sim_markers_t), (C.SIM_CONTACT, msgs.sim_contact_t),
                  (C.SIM_OBJECT, msgs.sim_object_t)):
        bus.subscribe(ch, t, lambda m, c, r: arrivals[c].append(time.monotonic()), queue=1000)
    p = procs.start("procs/sim_world.py", "--pty-link", str(tmp_path / "softhand"), "--next-trial-s", "0.2")
    end = time.monotonic() + 60
    while len(arrivals[C.SIM_MARKERS]) < 200 and time.monotonic() < end:  # >= 3.3 s of world time at 60 Hz
        bus.handle(0.05)
        assert p.poll() is None, p.stdout.read().decode()
    assert len(arrivals[C.SIM_MARKERS]) >= 200
    done_at = time.monotonic()
    bus.publish(C.HANDOVER_STATUS, _status(S.DONE))
    while time.monotonic() < done_at + 3.0:
        bus.handle(0.05)
    for ch, ts in arrivals.items():
        after = [t for t in ts if t >= done_at - 0.5]
        gaps = [b - a for a, b in zip(after, after[1:], strict=False)] + [done_at + 3.0 - after[-1]]
        assert max(gaps) < 1.5, f"{ch}: silent for {max(gaps):.2f} s after the next object was offered"
