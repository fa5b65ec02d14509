"""Grasp controller process: the switching tactile controller at a fixed rate (default 1 kHz).

Each cycle: drain the bus (never block), take the newest sample of every input (five tactile
fingers, hand state, grasp request, e-stop), step gentlegrasp.control.GraspController, publish
HAND_COMMAND (once the first hand state has set the command) and GRASP_STATE (the cycle's complete
inputs and outputs, for replay). The loop rate is independent of the 30 Hz tactile frames.

Until the first GRASP_REQUEST it holds where the hand is, for at most --request-wait-s; then, with no
request, OPEN is in force: the hand opens (from wherever it is, at the open rate) until a GRASP_REQUEST
says otherwise. The wait is what lets a controller restarted mid-grasp (by the supervisor) resume: the
executive repeats its request every 0.1 s, and opening at once would drop the object before it arrives.
Every ControllerConfig field is a flag, e.g. --kp-mu 1500 --tactile-stale-s 0.1.

--controller slip runs the slip-aware controller (gentlegrasp.slipcontrol) around the same PI: it also
subscribes TACTILE_SHEAR_<FINGER> and publishes GRASP_SLIP_STATE beside GRASP_STATE (its flags: --slip-*).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import gentlegrasp_msgs as msgs
from gentlegrasp import channels
from gentlegrasp.bus import SAFETY_RX_PRIORITY, Bus, BusError, now_utime
from gentlegrasp.control import (
    GRASP,
    HOLD,
    MODE_NAMES,
    N_FINGERS,
    OPEN,
    RELEASE,
    SAFE_ESTOP,
    SAFE_MISSING_SENSOR,
    SAFE_OK,
    SAFE_OVER_CURRENT,
    SAFE_STALE_HAND,
    SAFE_STALE_TACTILE,
    SAFETY_NAMES,
    ConfigError,
    ControlInputs,
    GraspController,
    add_config_flags,
    command_message,
    config_from_args,
    state_message,
)
from gentlegrasp.estop import EstopLatch
from gentlegrasp.runtime import Heartbeat, RateKeeper, StopFlag, base_parser, realtime_setup, setup_logging
from gentlegrasp.slipcontrol import (
    NO_SHEAR_INPUTS,
    SlipController,
    add_slip_flags,
    shear_input,
    slip_config_from_args,
    slip_state_message,
)

log = logging.getLogger("grasp_controller")

SAFETY_COUNTERS = {
    SAFE_STALE_TACTILE: "stale_tactile_events",
    SAFE_MISSING_SENSOR: "missing_sensor_events",
    SAFE_ESTOP: "estop_events",
    SAFE_OVER_CURRENT: "over_current_events",
    SAFE_STALE_HAND: "stale_hand_events",
}


class InputCache:
    """The newest sample of each input, filled by bus callbacks (the main loop drains the bus)."""

    def __init__(self, clock_tolerance_s: float = 0.02) -> None:
        self.future_us = int(clock_tolerance_s * 1e6)  # a utime further ahead of its arrival is implausible
        self.deformation = [0.0] * N_FINGERS
        self.tactile_utimes = [0] * N_FINGERS
        self.position = 0.0
        self.hand_utime = 0
        self.current_ma = 0
        self.mode = OPEN  # the default once --request-wait-s has passed without a request
        self.requested = False  # a valid GRASP_REQUEST has arrived
        self.setpoint: float | None = None
        self.estop_latch = EstopLatch()
        self.counters = {"tactile_frames": 0, "hand_states": 0, "requests": 0, "rejected": 0}
        self._last_reject_log = -1e9
        self.episode_start = 0  # utime the current GRASP/HOLD episode began (0: none)
        self.rereferenced: set[int] = set()  # fingers whose reference was retaken during this episode
        self.counters["rereferenced_in_grasp"] = 0
        self.shear = list(NO_SHEAR_INPUTS)  # newest TACTILE_SHEAR_<FINGER> per finger (slip-aware controller)
        self.counters["shear_readings"] = 0

    def _reject(self, what: str) -> None:
        self.counters["rejected"] += 1
        now = time.monotonic()
        if now - self._last_reject_log >= 1.0:  # bounded: a skewed 30 Hz sender must not flood the log
            self._last_reject_log = now
            log.warning("rejected %s (%d so far)", what, self.counters["rejected"])

    def _from_future(self, utime: int, recv: int) -> bool:
        """A utime ahead of its own arrival (a host clock ahead): never stored, because the newest-wins rule
        would then ignore every real frame until the clock caught up (one frame 60 s ahead = 60 s blind)."""
        return recv > 0 and utime > recv + self.future_us

    def on_tactile(self, msg, channel: str, recv: int) -> None:
        i = channels.TACTILE_CHANNELS.index(channel)
        if msg.finger != i:
            return self._reject(f"{channel} frame claiming finger {msg.finger}")
        if not math.isfinite(msg.deformation):
            return self._reject(f"{channel} frame with deformation {msg.deformation}")
        if self._from_future(msg.utime, recv):
            return self._reject(f"{channel} frame {(msg.utime - recv) * 1e-3:.0f} ms in the future (clock skew?)")
        if msg.utime < self.tactile_utimes[i]:
            return  # an older frame arriving late: keep the newest
        if self.episode_start and msg.reference_utime > self.episode_start:
            # The reference was retaken while the hand held the object (a restarted sensor, a
            # re-reference request): this finger's Delta now reads against a deformed reference, low, and
            # the PI would squeeze the object harder to make up for it. The finger counts as missing
            # (no closing) until the grasp ends.
            if i not in self.rereferenced:
                self.rereferenced.add(i)
                self.counters["rereferenced_in_grasp"] += 1
                log.warning("%s re-referenced during the grasp: its deformation is not comparable; holding "
                            "(no closing) until the grasp ends", channel)
            return
        self.deformation[i] = float(msg.deformation)
        self.tactile_utimes[i] = int(msg.utime)
        self.counters["tactile_frames"] += 1

    def on_shear(self, msg, channel: str, recv: int) -> None:
        i = channels.SHEAR_CHANNELS.index(channel)
        if msg.finger != i or not (math.isfinite(msg.shear_x) and math.isfinite(msg.shear_y)):
            return self._reject(f"{channel} reading for finger {msg.finger} or not finite")
        if self._from_future(msg.utime, recv):
            return self._reject(f"{channel} reading {(msg.utime - recv) * 1e-3:.0f} ms in the future (clock skew?)")
        if msg.utime < self.shear[i].utime:
            return
        self.shear[i] = shear_input(msg)
        self.counters["shear_readings"] += 1

    def on_hand(self, msg, _channel: str, recv: int) -> None:
        if self._from_future(msg.utime, recv):
            return self._reject(f"hand state {(msg.utime - recv) * 1e-3:.0f} ms in the future (clock skew?)")
        if msg.utime < self.hand_utime:
            return
        self.position = float(msg.position[0])
        self.current_ma = int(msg.current_ma[0])
        self.hand_utime = int(msg.utime)
        self.counters["hand_states"] += 1

    def on_request(self, msg, _channel: str, _recv: int) -> None:
        if msg.mode not in MODE_NAMES:
            return self._reject(f"grasp request with unknown mode {msg.mode} from {msg.source!r}")
        if msg.has_setpoint and not (math.isfinite(msg.setpoint) and 0.0 < msg.setpoint < 1.0):
            return self._reject(f"grasp request with setpoint {msg.setpoint} from {msg.source!r}")
        mode, setpoint = int(msg.mode), (float(msg.setpoint) if msg.has_setpoint else None)
        if mode in (GRASP, HOLD) and not self.episode_start:
            self.episode_start = now_utime()
        elif mode in (OPEN, RELEASE):
            self.episode_start, self.rereferenced = 0, set()
        changed = (mode, setpoint) != (self.mode, self.setpoint)
        self.mode, self.setpoint = mode, setpoint
        self.requested = True
        self.counters["requests"] += 1
        if changed:  # requests are repeated (stateless senders): log only what changes
            log.info("mode %s%s (from %r)", MODE_NAMES[self.mode],
                     f", setpoint {self.setpoint:g}" if self.setpoint is not None else "", msg.source)

    def on_estop(self, msg, _channel: str, _recv: int) -> None:
        if self.estop_latch.update(msg):  # news, not the supervisor's repeat of what it knows
            what = "engaged" if msg.engaged else "released"
            log.warning("ESTOP %s by %r: %s", what, msg.source, msg.reason)

    @property
    def estop(self) -> bool:
        return self.estop_latch.engaged

    def inputs(self, now: int) -> ControlInputs:
        utimes = tuple(0 if i in self.rereferenced else u for i, u in enumerate(self.tactile_utimes))
        return ControlInputs(
            now_utime=now, deformation=tuple(self.deformation), tactile_utimes=utimes,
            position=self.position, hand_utime=self.hand_utime, current_ma=self.current_ma,
            mode=self.mode, setpoint=self.setpoint, estop=self.estop,
        )


def main(argv: list[str] | None = None) -> int:
    ap = base_parser(__doc__.splitlines()[0], "grasp_controller")
    ap.add_argument("--rate", type=float, default=1000.0, help="control loop rate, Hz")
    ap.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority (0 = normal scheduling)")
    ap.add_argument("--spin-us", type=float, default=-1,
                    help="busy-wait before each cycle, us (default 50 under SCHED_FIFO, else 300)")
    ap.add_argument("--nice", type=int, default=0, help="niceness to ask for (negative needs privilege)")
    ap.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    ap.add_argument("--request-wait-s", type=float, default=0.5,
                    help="hold where the hand is until the first GRASP_REQUEST, at most this long; then OPEN")
    ap.add_argument("--max-cycles", type=int, default=0,
                    help="stop after this many cycles (0 = run until signal)")
    ap.add_argument("--controller", choices=("paper", "slip"), default="paper",
                    help="the paper's controller, or the slip-aware one around it (docs/controller.md)")
    add_config_flags(ap)
    add_slip_flags(ap)
    args = ap.parse_args(argv)
    setup_logging(args.log_level, args.name)
    if not (math.isfinite(args.rate) and 1.0 <= args.rate <= 10000.0):
        log.error("--rate must be between 1 and 10000 Hz, got %s", args.rate)
        return 2
    try:
        cfg = config_from_args(args)
        slip_cfg = slip_config_from_args(args)
    except ConfigError as exc:
        log.error("bad controller setting: %s", exc)
        return 2
    try:
        bus = Bus(args.lcm_url, name=args.name, safety_priority=SAFETY_RX_PRIORITY)
    except BusError as exc:
        log.error("%s", exc)
        return 1

    stop = StopFlag().install()
    cache = InputCache(cfg.clock_tolerance_s)
    for ch in channels.TACTILE_CHANNELS:
        bus.subscribe(ch, msgs.tactile_state_t, cache.on_tactile)
    bus.subscribe(channels.HAND_STATE, msgs.hand_state_t, cache.on_hand, queue=100)
    bus.subscribe(channels.GRASP_REQUEST, msgs.grasp_request_t, cache.on_request)
    bus.subscribe(channels.ESTOP, msgs.estop_t, cache.on_estop)
    slip = args.controller == "slip"
    if slip:
        for ch in channels.SHEAR_CHANNELS:
            bus.subscribe(ch, msgs.tactile_shear_t, cache.on_shear)

    ctl = SlipController(cfg, slip_cfg) if slip else GraspController(cfg)
    hb = Heartbeat(bus, args.name)
    notes = f"{realtime_setup(args.priority, args.cpu)}, {bus.safety_note}"
    if args.nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)
            notes += f", nice {args.nice}"
        except OSError as exc:
            notes += f", no nice {args.nice} ({exc.strerror})"
    log.info("%s controller at %g Hz (%s); holding for a GRASP_REQUEST (%g s), then open until one",
             args.controller, args.rate, notes, args.request_wait_s)
    counters = hb.counters
    counters.update(cycles=0, lagging=0, commands=0, **{v: 0 for v in SAFETY_COUNTERS.values()})
    # Under SCHED_FIFO a sleep wakes within tens of microseconds, so the busy-wait tail can be short.
    spin_us = args.spin_us if args.spin_us >= 0 else (50 if args.priority > 0 else 300)
    rk = RateKeeper(args.rate, spin_s=spin_us * 1e-6)
    seq = 0
    prev_flags: frozenset[int] = frozenset()
    hb.set(msgs.heartbeat_t.OK, "waiting for a grasp request")
    default_at = time.monotonic() + max(0.0, args.request_wait_s)
    default_logged = False
    try:
        while not stop:
            period_s = rk.wait()
            bus.drain()
            waiting = not cache.requested and time.monotonic() < default_at
            if not waiting and not cache.requested and not default_logged:
                default_logged = True
                log.info("no grasp request within %g s: mode open", args.request_wait_s)
            now = now_utime()
            x = cache.inputs(now)
            if waiting:  # a restarted controller holds until the executive's repeated request arrives
                x = dataclasses.replace(x, mode=HOLD)
            if slip:
                shear = tuple(cache.shear)
                y = ctl.step(x, shear)
            else:
                y = ctl.step(x)
            if y.initialized:
                bus.publish(channels.HAND_COMMAND, command_message(y, now))
                counters["commands"] += 1
            bus.publish(channels.GRASP_STATE, state_message(x, y, seq, period_s * 1e6))
            if slip:
                bus.publish(channels.GRASP_SLIP_STATE, slip_state_message(x, shear, ctl.last, seq))
            seq += 1
            for code in y.safety_flags - prev_flags:  # count each condition's onsets
                counters[SAFETY_COUNTERS[code]] += 1
            prev_flags = y.safety_flags
            counters["cycles"] = rk.cycles
            counters["lagging"] = rk.lagging
            counters.update(cache.counters)
            if y.safety == SAFE_OK:
                state, detail = msgs.heartbeat_t.OK, f"mode {MODE_NAMES[x.mode]}"
            else:
                state = msgs.heartbeat_t.DEGRADED
                detail = f"mode {MODE_NAMES[x.mode]}: {SAFETY_NAMES[y.safety]}"
            if state != hb.state or detail != hb.detail:
                hb.set(state, detail)
            hb.poll(now)
            if args.max_cycles and seq >= args.max_cycles:
                break
    finally:
        hb.set(msgs.heartbeat_t.STOPPING, "stopping")
        log.info("stopped after %d cycles (%d lagging)", rk.cycles, rk.lagging)
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
