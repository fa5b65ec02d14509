"""The grasp controller's inputs as the bus delivers them: the newest sample of each, by its rules."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.comms.channels import FINGERS, N_FINGERS
from gentlegrasp.comms.clocksync import ClockConfig, ClockWatch
from gentlegrasp.comms.estop import EstopLatch

from .control import GRASP, HOLD, MODE_NAMES, OPEN, RELEASE, ControlInputs
from .slip import NO_SHEAR_INPUTS, shear_input

log = logging.getLogger("grasp_controller")


class InputCache:
    """The newest sample of each input, filled by bus callbacks (the main loop drains the bus).

    The controller's input rules: newest wins, a utime from the future (clock skew) is never stored, a
    frame whose finger does not match its channel or whose deformation is not finite is rejected, a
    finger re-referenced during a grasp counts as missing until the grasp ends, and a grasp request
    with an unknown mode or an implausible setpoint is rejected."""

    def __init__(self, clock_tolerance_s: float = 0.02, clock: Callable[[], int] = now_utime,
                 clock_cfg: ClockConfig | None = None) -> None:
        self.future_us = int(clock_tolerance_s * 1e6)  # a utime further ahead of its arrival is implausible
        self.clock = clock  # utime now (a replay gives the log's)
        self.clocks = ClockWatch(FINGERS, clock_cfg)  # each fingertip's host clock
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
        clock = self.clocks[i]
        if recv > 0 and not clock.observe(int(msg.utime) + max(0, int(msg.processing_us)), recv):
            return self._reject(f"{channel} frame {(msg.utime - recv) * 1e-3:.0f} ms in the future (its host's clock "
                                f"is further ahead than --clock-max-lead-s {clock.cfg.max_lead_s:g})")
        utime = clock.correct(int(msg.utime))  # on this host's clock
        if self._from_future(utime, recv):
            return self._reject(f"{channel} frame {(utime - recv) * 1e-3:.0f} ms in the future (clock skew?)")
        if utime < self.tactile_utimes[i]:
            return  # an older frame arriving late: keep the newest
        if self.episode_start and clock.correct(int(msg.reference_utime)) > self.episode_start:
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
        self.tactile_utimes[i] = utime
        self.counters["tactile_frames"] += 1

    def clock_check(self, mono_now: float | None = None) -> str:
        """Each fingertip host's clock into the counters and the log; the heartbeat's note ("": all agree).
        mono_now: time.monotonic() unless given (a replay gives its own)."""
        counters, lines, note = self.clocks.report(time.monotonic() if mono_now is None else mono_now,
                                                   "TACTILE_{NAME}")
        self.counters.update(counters)
        for line in lines:
            log.warning("%s", line)
        return note

    def on_shear(self, msg, channel: str, recv: int) -> None:
        i = channels.SHEAR_CHANNELS.index(channel)
        if msg.finger != i or not (math.isfinite(msg.shear_x) and math.isfinite(msg.shear_y)):
            return self._reject(f"{channel} reading for finger {msg.finger} or not finite")
        msg.utime = self.clocks[i].correct(int(msg.utime))  # the finger's host clock, as for its frames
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
            self.episode_start = self.clock()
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
