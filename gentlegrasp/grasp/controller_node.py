"""The grasp controller node: the input cache, the controller and its outputs, one cycle at a time.

Each cycle: drain the bus (never block), take the newest sample of every input (five tactile fingers,
hand state, grasp request, e-stop), step GraspController, publish HAND_COMMAND (once the first hand
state has set the command) and GRASP_STATE (the cycle's complete inputs and outputs, for replay).

Until the first GRASP_REQUEST it holds where the hand is, for at most request_wait_s; then, with no
request, OPEN is in force: the hand opens (from wherever it is, at the open rate) until a GRASP_REQUEST
says otherwise. The wait is what lets a controller restarted mid-grasp (by the supervisor) resume: the
executive repeats its request every 0.1 s, and opening at once would drop the object before it arrives.

The node takes its bus, its heartbeat and its clocks, so a recorded log can drive it (process replay,
gentlegrasp.grasp.node_replay) as the live bus does.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.comms.clocksync import ClockConfig
from gentlegrasp.comms.fastcodec import FixedCodec
from gentlegrasp.node.runtime import DutyCap, Heartbeat, RateKeeper, StopFlag

from .control import (
    HOLD,
    MODE_NAMES,
    SAFE_ESTOP,
    SAFE_MISSING_SENSOR,
    SAFE_OK,
    SAFE_OVER_CURRENT,
    SAFE_STALE_HAND,
    SAFE_STALE_TACTILE,
    SAFETY_NAMES,
    ControlInputs,
    ControllerConfig,
    ControlOutput,
    GraspController,
    command_message,
    state_bytes,
)
from .inputs import InputCache
from .slip import SlipConfig, SlipController, slip_state_bytes

log = logging.getLogger("grasp_controller")

SAFETY_COUNTERS = {
    SAFE_STALE_TACTILE: "stale_tactile_events",
    SAFE_MISSING_SENSOR: "missing_sensor_events",
    SAFE_ESTOP: "estop_events",
    SAFE_OVER_CURRENT: "over_current_events",
    SAFE_STALE_HAND: "stale_hand_events",
}


class ControllerNode:
    """One grasp controller on one bus: subscribes its inputs, steps once per call of step()."""

    def __init__(self, bus: Any, cfg: ControllerConfig, hb: Heartbeat, request_wait_s: float = 0.5,
                 clock: Callable[[], int] = now_utime, mono: Callable[[], float] = time.monotonic,
                 clock_cfg: ClockConfig | None = None, slip_cfg: SlipConfig | None = None) -> None:
        """slip_cfg: run the slip-aware controller around the paper's (None: the paper's alone)."""
        self.bus, self.hb, self.clock = bus, hb, clock
        self.request_wait_s = request_wait_s
        self.cache = InputCache(cfg.clock_tolerance_s, clock=clock, clock_cfg=clock_cfg)
        for ch in channels.TACTILE_CHANNELS:
            bus.subscribe(ch, msgs.tactile_state_t, self.cache.on_tactile)
        bus.subscribe(channels.HAND_STATE, FixedCodec(msgs.hand_state_t), self.cache.on_hand, queue=100)
        bus.subscribe(channels.GRASP_REQUEST, msgs.grasp_request_t, self.cache.on_request)
        bus.subscribe(channels.ESTOP, msgs.estop_t, self.cache.on_estop)
        self.slip = slip_cfg is not None
        if self.slip:
            for ch in channels.SHEAR_CHANNELS:
                bus.subscribe(ch, msgs.tactile_shear_t, self.cache.on_shear)
        self.ctl: GraspController | SlipController = SlipController(cfg, slip_cfg) if slip_cfg else GraspController(cfg)
        self.counters = hb.counters
        self.counters.update(cycles=0, lagging=0, rested=0, commands=0, **{v: 0 for v in SAFETY_COUNTERS.values()})
        self.seq = 0
        self.cap: DutyCap | None = None  # the rate keeper's duty cap, once run() has one (heartbeat: rested)
        self._prev_flags: frozenset[int] = frozenset()
        self._prev_status: tuple[int, int, int, str] | None = None
        self._clock_note = ""  # what the fingertip hosts' clocks look like ("": all agree)
        self._mono = mono
        self.default_at = mono() + max(0.0, request_wait_s)  # no request by then: OPEN
        self._default_logged = False
        hb.set(msgs.heartbeat_t.STARTING, "waiting for the first HAND_STATE")

    def step(self, period_s: float, cycles: int = 0, lagging: int = 0) -> tuple[ControlInputs, ControlOutput]:
        """One control cycle: period_s is the measured period of the cycle that ended (GRASP_STATE), cycles and
        lagging the rate keeper's counts (heartbeat)."""
        bus, cache, counters, hb = self.bus, self.cache, self.counters, self.hb
        bus.drain()
        waiting = not cache.requested and self._mono() < self.default_at
        if not waiting and not cache.requested and not self._default_logged:
            self._default_logged = True
            log.info("no grasp request within %g s: mode open", self.request_wait_s)
        now = self.clock()
        x = cache.inputs(now)
        if waiting:  # a restarted controller holds until the executive's repeated request arrives
            x = dataclasses.replace(x, mode=HOLD)
        if self.slip:
            shear = tuple(cache.shear)
            y = self.ctl.step(x, shear)
        else:
            y = self.ctl.step(x)
        if y.initialized:
            bus.publish(channels.HAND_COMMAND, command_message(y, now))
            counters["commands"] += 1
        bus.publish_raw(channels.GRASP_STATE, state_bytes(x, y, self.seq, period_s * 1e6))
        if self.slip:
            bus.publish_raw(channels.GRASP_SLIP_STATE, slip_state_bytes(x, shear, self.ctl.last, self.seq))
        self.seq += 1
        for code in y.safety_flags - self._prev_flags:  # count each condition's onsets
            counters[SAFETY_COUNTERS[code]] += 1
        self._prev_flags = y.safety_flags
        hb.events = cycles
        if now >= hb.due_utime:
            self._clock_note = cache.clock_check(self._mono())
        status = (int(y.initialized), x.mode, y.safety, self._clock_note)
        if status != self._prev_status or now >= hb.due_utime:  # the counters go out with each heartbeat
            counters["cycles"] = cycles
            counters["lagging"] = lagging
            if self.cap is not None:
                counters["rested"] = self.cap.rests  # duty-cap windows cut short
            counters.update(cache.counters)
        if status != self._prev_status:  # ready once the first plausible hand state has set the command
            self._prev_status = status
            if not y.initialized:
                state, detail = msgs.heartbeat_t.STARTING, "waiting for the first HAND_STATE"
            elif y.safety == SAFE_OK:
                state, detail = msgs.heartbeat_t.OK, f"mode {MODE_NAMES[x.mode]}"
            else:
                state = msgs.heartbeat_t.DEGRADED
                detail = f"mode {MODE_NAMES[x.mode]}: {SAFETY_NAMES[y.safety]}"
            hb.set(state, f"{detail}; {self._clock_note}" if self._clock_note else detail)
        if now >= hb.due_utime:
            hb.send(now)
        return x, y

    def run(self, stop: StopFlag, rk: RateKeeper, max_cycles: int = 0) -> None:
        """Cycle at the rate keeper's rate until stopped (or after max_cycles, 0 = no limit)."""
        self.default_at = self._mono() + max(0.0, self.request_wait_s)  # the wait starts with the loop
        self.cap = rk.cap
        try:
            while not stop:
                period_s = rk.wait()
                self.step(period_s, rk.cycles, rk.lagging)
                if max_cycles and self.seq >= max_cycles:
                    break
        finally:
            self.hb.set(msgs.heartbeat_t.STOPPING, "stopping")
            log.info("stopped after %d cycles (%d lagging)", rk.cycles, rk.lagging)
            self.bus.close()
