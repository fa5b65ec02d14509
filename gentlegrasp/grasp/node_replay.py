"""Process replay of the grasp controller node: a recorded log drives ControllerNode through a ReplayBus.

replaycheck re-runs the pure controller on the inputs each GRASP_STATE recorded. This goes one step
further out, as openpilot's process_replay does: the recorded input messages (TACTILE_*, HAND_STATE,
GRASP_REQUEST, ESTOP) are fed to a whole ControllerNode, whose input rules (newest wins, future-utime
rejection, the re-reference lockout, request and ESTOP handling) rebuild each cycle's inputs; the node's
GRASP_STATE and HAND_COMMAND must then equal the recorded ones, byte for byte (the loop period, a
measurement, is passed through).

When a message reached the controller is not in the log, only when the logger received it (the
controller's drain came at or before that). So each message is delivered at the latest at the first
cycle at or after its log time, and earlier when the recorded inputs show the controller had it: for
each input stream the fewest further messages, in the stream's order, that make that stream's recorded
inputs match. A message is never held back past its log time, so a broken rule shows: a frame from the
future, an old frame arriving late, a re-referenced frame, a bad request are all delivered, and storing
what the rules refuse changes the inputs. The request wait's deadline (a clock event) is taken from the
recording: the first cycle that leaves the wait without a request. Pure: no I/O.
"""

from __future__ import annotations

import bisect
import copy
import dataclasses
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.channels import SERVE_ORDER, group_of
from gentlegrasp.comms.replaybus import ReplayBus
from gentlegrasp.node.runtime import Heartbeat

from .control import HOLD, ControlInputs, ControllerConfig
from .controller_node import ControllerNode
from .inputs import InputCache

INPUT_CHANNELS = (*channels.TACTILE_CHANNELS, channels.HAND_STATE, channels.GRASP_REQUEST, channels.ESTOP)
MAX_EARLY_US = 10_000_000  # a message is looked for at most this long before its log time (the logger can lag)
BEFORE_START_US = 200_000  # messages this long before the node's first cycle are candidates for it
DRAIN_US = 1_000  # a drain ends this long before its cycle's utime, at most: later arrivals wait a cycle
_DECODE = {**{c: msgs.tactile_state_t for c in channels.TACTILE_CHANNELS}, channels.HAND_STATE: msgs.hand_state_t,
           channels.GRASP_REQUEST: msgs.grasp_request_t, channels.ESTOP: msgs.estop_t}


@dataclass
class _Input:
    index: int  # position in the log
    channel: str
    data: bytes
    log_utime: int
    msg: Any
    rank: int  # the order a drain serves its group in
    before_start: bool = False  # received before the node's first cycle

    @property
    def utime(self) -> int:
        return int(self.msg.utime)


@dataclass
class NodeReplayResult:
    cycles: int = 0  # recorded GRASP_STATE cycles
    compared: int = 0  # cycles the node re-ran and compared
    commands: int = 0  # HAND_COMMANDs compared
    delivered: int = 0  # input messages fed to the node
    counters: dict[str, int] = field(default_factory=dict)  # the input cache's, summed over the segments
    divergence: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.divergence is None and self.compared > 0

    def summary(self) -> str:
        c = self.counters
        lines = [f"node replay: {self.cycles} GRASP_STATE cycles, {self.compared} compared, {self.commands} "
                 f"HAND_COMMANDs; {self.delivered} input messages (rejected {c.get('rejected', 0)}, "
                 f"re-referenced in a grasp {c.get('rereferenced_in_grasp', 0)})"]
        lines += self.notes
        if self.divergence:
            lines.append(f"FIRST DIVERGENCE: {self.divergence}")
        elif self.compared:
            lines.append("OK: every GRASP_STATE and HAND_COMMAND of the node equals the recording")
        else:
            lines.append("NOTHING COMPARED: no controller start (seq 0) in the recording")
        return "\n".join(lines)


class _Clock:
    def __init__(self) -> None:
        self.utime = 0

    def __call__(self) -> int:
        return self.utime

    def mono(self) -> float:
        return self.utime * 1e-6


_NEWEST_WINS = (*channels.TACTILE_CHANNELS, channels.HAND_STATE)  # their last field is the utime in use


def _stream_fields(ch: str, x: ControlInputs) -> tuple:
    if ch in channels.TACTILE_CHANNELS:
        i = channels.TACTILE_CHANNELS.index(ch)
        return (x.deformation[i], x.tactile_utimes[i])
    if ch == channels.HAND_STATE:
        return (x.position, x.current_ma, x.hand_utime)
    if ch == channels.GRASP_REQUEST:
        return (x.mode,)
    return (x.estop,)


def _recorded_inputs(s: Any) -> ControlInputs:
    return ControlInputs(now_utime=int(s.utime), deformation=tuple(float(d) for d in s.deformation),
                         tactile_utimes=tuple(int(t) for t in s.tactile_utimes), position=float(s.position),
                         hand_utime=int(s.hand_utime), current_ma=int(s.current_ma), mode=int(s.mode),
                         estop=bool(s.estop))


def _deliver(cache: InputCache, e: _Input, recv: int) -> None:
    if e.channel in channels.TACTILE_CHANNELS:
        cache.on_tactile(e.msg, e.channel, recv)
    elif e.channel == channels.HAND_STATE:
        cache.on_hand(e.msg, e.channel, recv)
    elif e.channel == channels.GRASP_REQUEST:
        cache.on_request(e.msg, e.channel, recv)
    else:
        cache.on_estop(e.msg, e.channel, recv)


def _first_difference(rec: Any, got: Any) -> tuple[str, Any, Any] | None:
    for name in rec.__slots__:
        a, b = getattr(rec, name), getattr(got, name)
        if name == "loop_period_us":  # passed through as a float of seconds: equal to rounding
            if not math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-6):
                return name, a, b
        elif isinstance(a, list):
            if list(a) != list(b):
                return name, list(a), list(b)
        elif a != b and not (isinstance(a, float) and math.isnan(a) and math.isnan(b)):
            return name, a, b
    return None


def replay_controller_node(messages: Iterable[tuple[str, bytes, int]], cfg: ControllerConfig | None = None,
                           request_wait_s: float = 0.5, stop_at_first: bool = True) -> NodeReplayResult:
    """Drive a ControllerNode with a recording's inputs and compare its outputs with the recorded ones.

    messages: (channel, LCM bytes, receive utime) in log order, of one recording. Every controller start
    in it (GRASP_STATE seq 0) is replayed with a fresh node, up to the next start or a lost cycle."""
    quiet = logging.getLogger("grasp_controller")  # the node's rejections are counted in the result
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        return _replay(messages, cfg or ControllerConfig(), request_wait_s, stop_at_first)
    finally:
        quiet.setLevel(level)


def _replay(messages: Iterable[tuple[str, bytes, int]], cfg: ControllerConfig, request_wait_s: float,
            stop_at_first: bool) -> NodeReplayResult:
    res = NodeReplayResult()
    inputs: list[_Input] = []
    states: list[tuple[Any, bytes]] = []
    commands: dict[int, list[bytes]] = {}
    for i, (ch, data, log_utime) in enumerate(messages):
        if ch == channels.GRASP_STATE:
            states.append((msgs.grasp_state_t.decode(data), bytes(data)))
        elif ch == channels.HAND_COMMAND:
            commands.setdefault(int(msgs.hand_command_t.decode(data).utime), []).append(bytes(data))
        elif ch in _DECODE:
            try:
                m = _DECODE[ch].decode(data)
            except Exception:  # undecodable: the node's bus drops it too
                continue
            inputs.append(_Input(i, ch, bytes(data), int(log_utime), m, SERVE_ORDER.index(group_of(ch))))
    res.cycles = len(states)
    starts = [k for k, (s, _) in enumerate(states) if s.seq == 0]
    if states and (not starts or starts[0] > 0):
        res.notes.append(f"recording starts at seq {states[0][0].seq}: cycles before the first controller start "
                         "are not replayed")
    for n, a in enumerate(starts):
        b = starts[n + 1] if n + 1 < len(starts) else len(states)
        for k in range(a + 1, b):
            if states[k][0].seq != states[k - 1][0].seq + 1:
                res.notes.append(f"seq {states[k - 1][0].seq} -> {states[k][0].seq}: lost cycles; this start is "
                                 "replayed up to them")
                b = k
                break
        _replay_segment(states[a:b], inputs, commands, cfg, request_wait_s, res, stop_at_first)
        if res.divergence and stop_at_first:
            break
    return res


def _replay_segment(states: list[tuple[Any, bytes]], inputs: list[_Input], commands: dict[int, list[bytes]],
                    cfg: ControllerConfig, request_wait_s: float, res: NodeReplayResult, stop_at_first: bool) -> None:
    times = [int(s.utime) for s, _ in states]
    t0 = times[0]
    clock = _Clock()
    clock.utime = t0
    bus = ReplayBus("grasp_controller")
    node = ControllerNode(bus, cfg, Heartbeat(bus, "grasp_controller"), request_wait_s, clock=clock,
                          mono=clock.mono)
    node.default_at = math.inf  # the wait's deadline: from the recording (the first cycle past it)
    # Per stream, in order: the messages the node may still get. Before its first cycle only the newest of
    # each stream can have arrived after the node subscribed.
    streams: dict[str, list[_Input]] = {}
    for e in inputs:
        if e.log_utime > times[-1]:
            break
        q = streams.setdefault(e.channel, [])
        if e.log_utime < t0:  # it may have come before the node subscribed: never forced, only found
            e = dataclasses.replace(e, before_start=True)
            while q and q[0].log_utime < min(e.log_utime, t0 - BEFORE_START_US):
                q.pop(0)  # only the newest of an older past is kept
        q.append(e)
    logged = {ch: {e.utime for e in inputs if e.channel == ch} for ch in _NEWEST_WINS}
    due = {ch: [len(times) if e.before_start else bisect.bisect_left(times, e.log_utime + DRAIN_US) for e in q]
           for ch, q in streams.items()}
    nxt = dict.fromkeys(streams, 0)
    for k, (rec, _data) in enumerate(states):
        clock.utime = times[k]
        want = _recorded_inputs(rec)
        trial = copy.deepcopy(node.cache)
        chosen: list[_Input] = []
        for ch, q in streams.items():  # what must have arrived by now
            j = nxt[ch]
            while j < len(q) and due[ch][j] <= k:
                chosen.append(q[j])
                j += 1
            nxt[ch] = j
        for e in sorted(chosen, key=lambda e: (e.rank, e.index)):
            _deliver(trial, e, times[k])
        if math.isinf(node.default_at) and not trial.requested and want.mode != HOLD and want.mode == trial.mode:
            node.default_at = clock.mono()  # the recording left the request wait here, without a request
        for ch, q in streams.items():  # and what the recording shows it had already
            if _stream_fields(ch, _effective(trial, node, clock)) == _stream_fields(ch, want):
                continue
            probe = copy.deepcopy(trial)
            j = nxt[ch]
            extra: list[_Input] = []
            newest = _stream_fields(ch, want)[-1] if ch in _NEWEST_WINS else None
            while j < len(q) and q[j].log_utime <= times[k] + MAX_EARLY_US:
                if newest is not None and q[j].utime > newest > 0:
                    break  # a newer frame than the recorded one: further ones cannot match
                _deliver(probe, q[j], times[k])
                extra.append(q[j])
                j += 1
                if _stream_fields(ch, _effective(probe, node, clock)) == _stream_fields(ch, want):
                    trial = probe
                    chosen += extra
                    nxt[ch] = j
                    break
        have = trial.inputs(clock.utime)
        lost = [(ch, u) for ch in _NEWEST_WINS
                if (u := _stream_fields(ch, want)[-1]) not in (0, _stream_fields(ch, have)[-1]) and u not in logged[ch]]
        if lost:
            res.notes.append(f"cycle {k} (seq {rec.seq}) used the {lost[0][0]} message of utime {lost[0][1]}, which "
                             "the log does not have (the logger lost it): this start is replayed up to there")
            break
        if k == 0:  # what came before the start and was not needed at the first cycle: never seen
            for ch, q in streams.items():
                while nxt[ch] < len(q) and q[nxt[ch]].before_start:
                    nxt[ch] += 1
        for e in sorted(chosen, key=lambda e: (e.rank, e.index)):
            bus.feed(e.channel, e.data, times[k])
        res.delivered += len(chosen)
        node.step(rec.loop_period_us * 1e-6, k + 1, 0)
        out = bus.take()
        got_state = [d for ch, d in out if ch == channels.GRASP_STATE]
        got_cmds = [d for ch, d in out if ch == channels.HAND_COMMAND]
        res.compared += 1
        why = None
        diff = _first_difference(rec, msgs.grasp_state_t.decode(got_state[0]))
        if diff is not None:
            why = f"GRASP_STATE {diff[0]} recorded {diff[1]!r}, replayed {diff[2]!r}"
        elif got_cmds:
            rec_cmds = commands.get(times[k], [])
            if not rec_cmds:
                why = "the node sent a HAND_COMMAND the recording does not have"
            elif got_cmds[0] != rec_cmds[0]:
                r, g = msgs.hand_command_t.decode(rec_cmds[0]), msgs.hand_command_t.decode(got_cmds[0])
                why = (f"HAND_COMMAND recorded (reference {r.reference}, activate {r.activate}, tactile_utime "
                       f"{r.tactile_utime}), replayed ({g.reference}, {g.activate}, {g.tactile_utime})")
            else:
                res.commands += 1
        elif commands.get(times[k]):
            why = "the recording has a HAND_COMMAND the node did not send"
        if why is not None and res.divergence is None:
            res.divergence = f"cycle {k} (seq {rec.seq}, utime {rec.utime}): {why}"
            if stop_at_first:
                break
    for name, v in node.cache.counters.items():
        res.counters[name] = res.counters.get(name, 0) + v


def _effective(cache: InputCache, node: ControllerNode, clock: _Clock) -> ControlInputs:
    """The inputs the node would step on now: the cache's, with the request wait's HOLD."""
    x = cache.inputs(clock.utime)
    if not cache.requested and clock.mono() < node.default_at:
        x = dataclasses.replace(x, mode=HOLD)
    return x
