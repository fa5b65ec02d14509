"""Regression by replay: re-run the grasp controller on recorded GRASP_STATE inputs and compare.

Every grasp_state_t carries its cycle's complete inputs (gentlegrasp.grasp.control.inputs_from_state), and
the controller is deterministic, so a fresh GraspController fed the recorded inputs must reproduce
the recorded outputs exactly. The first difference (cycle, field, recorded, recomputed) is a
regression in the controller, or a recording made with other settings.

A recording may not start at the controller's first cycle (the logger started later) or may have lost
messages (seq gaps). The controller's state is then unknown until a cycle that fixes it completely
(OPEN or RELEASE with a fresh hand: GraspController.can_resume_from); cycles before it are counted as
skipped, never compared. Pure: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

from gentlegrasp.grasp.control import ControllerConfig, ControlOutput, GraspController, inputs_from_state
from gentlegrasp.grasp.slip import SlipConfig, SlipController, shear_inputs_from_state

# recorded grasp_state_t field -> ControlOutput attribute
COMPARED_FIELDS: tuple[tuple[str, str], ...] = (
    ("command", "command"),
    ("integral", "integral"),
    ("epsilon", "epsilon"),
    ("mu", "mu"),
    ("error", "error"),
    ("setpoint", "setpoint"),
    ("stable", "stable"),
    ("settle_time_s", "settle_time_s"),
    ("safety", "safety"),
    ("tactile_utime", "tactile_utime"),
)


@dataclass(frozen=True)
class Divergence:
    index: int  # position in the recorded sequence (0-based)
    seq: int  # the recorded cycle's seq
    utime: int
    field: str
    recorded: Any
    recomputed: Any

    def __str__(self) -> str:
        return (f"cycle {self.index} (seq {self.seq}, utime {self.utime}): {self.field} recorded "
                f"{self.recorded!r}, recomputed {self.recomputed!r}")


@dataclass
class ReplayResult:
    messages: int = 0  # recorded cycles seen
    compared: int = 0  # cycles re-run and compared
    skipped: int = 0  # cycles before a resumable point (unknown controller state)
    gaps: list[tuple[int, int]] = field(default_factory=list)  # (seq after which, messages missing)
    divergence: Divergence | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.divergence is None and self.compared > 0

    def summary(self) -> str:
        lines = [f"{self.messages} GRASP_STATE cycles: {self.compared} compared, {self.skipped} skipped, "
                 f"{len(self.gaps)} gap(s) ({sum(n for _, n in self.gaps)} missing)"]
        lines += self.notes
        if self.divergence:
            lines.append(f"FIRST DIVERGENCE: {self.divergence}")
        elif self.compared:
            lines.append("OK: every compared output equals the recording")
        else:
            lines.append("NOTHING COMPARED: no cycle to start the replay from")
        return "\n".join(lines)


def _equal(a: Any, b: Any, tol: float) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        a, b = float(a), float(b)
        if math.isnan(a) and math.isnan(b):
            return True
        return a == b if tol == 0.0 else abs(a - b) <= tol
    return a == b


def compare(msg: Any, out: ControlOutput, tol: float = 0.0) -> tuple[str, Any, Any] | None:
    """The first output field where the recording and the re-run differ, or None."""
    return compare_fields(msg, out, COMPARED_FIELDS, tol)


def compare_fields(msg: Any, out: Any, names: tuple[tuple[str, str], ...], tol: float = 0.0
                   ) -> tuple[str, Any, Any] | None:
    for rec_name, out_name in names:
        rec, new = getattr(msg, rec_name), getattr(out, out_name)
        if isinstance(rec, bool) or isinstance(new, bool):
            rec, new = bool(rec), bool(new)
        if not _equal(rec, new, tol):
            return rec_name, rec, new
    return None


# recorded grasp_slip_state_t field -> SlipOutput attribute
SLIP_COMPARED_FIELDS: tuple[tuple[str, str], ...] = (
    ("base_setpoint", "base_setpoint"),
    ("floor", "floor"),
    ("load_ticks", "load_ticks"),
    ("slip_ticks", "slip_ticks"),
    ("load", "load"),
    ("slip_flag", "slip"),
    ("no_close", "no_close"),
    ("guard", "guard"),
)


def replay(states: Iterable[Any], cfg: ControllerConfig | None = None, tol: float = 0.0,
           stop_at_first: bool = True) -> ReplayResult:
    """Re-run a fresh controller on recorded grasp_state_t messages (in recording order) and compare.

    tol = 0 asks for bit-exact equality (the controller is deterministic); a small tol tolerates a
    re-run on another platform's floating point. With stop_at_first=False the replay goes on past a
    divergence (resynchronising at the next resumable cycle) so every message is accounted for.
    """
    ctl = GraspController(cfg)
    return _replay(states, ctl, lambda msg: (ctl.step(inputs_from_state(msg)), None), tol, stop_at_first)


def replay_slip(states: Iterable[Any], slip_states: Iterable[Any], cfg: ControllerConfig | None = None,
                slip_cfg: SlipConfig | None = None, tol: float = 0.0, stop_at_first: bool = True) -> ReplayResult:
    """The same for the slip-aware controller: each grasp_state_t with the grasp_slip_state_t of its cycle
    (same seq and utime), which carries the shear inputs and the supervisor's outputs; both are compared.
    A cycle without its slip state cannot be re-run: it counts as a gap."""
    ctl = SlipController(cfg, slip_cfg)
    by_seq: dict[tuple[int, int], Any] = {(int(m.seq), int(m.utime)): m for m in slip_states}

    def step(msg: Any):
        sm = by_seq.get((int(msg.seq), int(msg.utime)))
        if sm is None:
            raise KeyError
        x = replace(inputs_from_state(msg), setpoint=float(sm.base_setpoint))
        y = ctl.step(x, shear_inputs_from_state(sm))
        return y, (sm, ctl.last)

    return _replay(states, ctl, step, tol, stop_at_first)


def _replay(states: Iterable[Any], ctl: Any, step: Any, tol: float, stop_at_first: bool) -> ReplayResult:
    res = ReplayResult()
    synced = False
    last_seq: int | None = None
    for i, msg in enumerate(states):
        res.messages += 1
        seq = int(msg.seq)
        if last_seq is None or seq == 0:
            if seq == 0:  # the controller's very first cycle: a fresh controller is its state
                if last_seq is not None:
                    res.notes.append(f"seq restarted at 0 after {last_seq} (controller restarted)")
                ctl.reset()
                synced = True
            else:
                res.notes.append(f"recording starts at seq {seq}: waiting for a resumable cycle")
        elif seq > last_seq + 1:
            res.gaps.append((last_seq, seq - last_seq - 1))
            synced = False
        elif seq <= last_seq:
            res.notes.append(f"seq went back from {last_seq} to {seq}: resynchronising")
            synced = False
        last_seq = seq
        if not synced:
            res.skipped += 1
            if ctl.can_resume_from(msg):
                ctl.resume_from(msg)
                synced = True
            continue
        try:
            out, extra = step(msg)
        except KeyError:  # the cycle's slip state is missing: its inputs are unknown
            res.gaps.append((seq - 1, 1))
            synced = False
            continue
        res.compared += 1
        diff = compare(msg, out, tol)
        if diff is None and extra is not None:
            diff = compare_fields(extra[0], extra[1], SLIP_COMPARED_FIELDS, tol)
        if diff is not None:
            if res.divergence is None:
                res.divergence = Divergence(i, seq, int(msg.utime), *diff)
                if res.compared == 1:
                    res.notes.append("diverged on the first compared cycle: recorded with other controller "
                                     "settings? (pass the same flags as the recording process)")
            if stop_at_first:
                break
            synced = False  # the controller's state is now wrong: resume at the next clean cycle
    return res
