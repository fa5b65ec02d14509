"""The SoftHand driver node: the qbrobotics serial link <-> the bus (HAND_COMMAND in, HAND_STATE out).

Opens the port with pyserial (a real FTDI /dev/ttyUSB* or the emulator's pty link), pings, reads the
hand's GET_INFO text for its model and limits (gentlegrasp.hand.model: the device's own position range and
current limit, else the --hand-model's; a hand whose limits are unknown is never activated), activates,
then loops as fast as the link allows: one write carries SET_INPUTS (the reference decided from the
previous measurement) and GET_CURR_AND_MEAS; the reply is the next measurement, and HAND_STATE goes out
every round trip. The reference always passes gentlegrasp.hand.safety (range clip, current limits,
hold on stale commands, ESTOP/shutdown open or hold).

Why one thread draining the bus, not a bus thread: the serial round trip is the critical path, and in
CPython a second thread competes for the GIL (a thread that wakes for an LCM packet can hold the
interpreter for up to the 5 ms switch interval while the serial reply waits). Here a reply wait is woken
by the serial port alone, and the bus is drained once a cycle, between round trips: the newest command
(all the driver needs) is as fresh then as it would be after a wake-up per message, and every wake-up
costs CPU the 1 kHz loop cannot spare. An ESTOP waits in the safety group's socket and is acted on at
the next drain, at most one cycle later. No locks, no shared state.

Timeouts as qbrobotics' tools allow them: 200 ms for every reply while connecting (legacy firmware
is slow), the GET_INFO text up to 250 ms after the request (qbAPI reads it after 200 ms, then in 50 ms
slices), read until 50 ms of quiet. In the loop a reply gets --reply-timeout-ms, raised to cover the
slowest round trip seen while connecting (up to --connect-timeout-ms): a fast hand loses little to a
lost reply, a slow legacy one still works.

Nothing relies on a firmware watchdog: the SoftHand firmwares ignore SET_WATCHDOG. A driver that dies
leaves the hand holding its last reference; the supervisor restarts it and the reconnect resyncs.

Link loss (I/O error, EOF when the emulator dies, or several timeouts in a row) closes the port and
reopens port PATH until it answers a PING again (the emulator recreates its link when it restarts).
"""

from __future__ import annotations

import errno
import logging
import os
import select
import time
from dataclasses import dataclass, replace
from typing import Any

import serial

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.comms.channels import ESTOP, HAND_COMMAND, HAND_STATE
from gentlegrasp.comms.estop import EstopLatch
from gentlegrasp.comms.fastcodec import FixedCodec
from gentlegrasp.node.runtime import DutyCap, Heartbeat, StopFlag

from . import qbproto as qb
from .model import HandLimits, LimitsError, resolve_limits
from .qbproto import Cmd
from .safety import Decision, HandSafety, HandSafetyConfig

log = logging.getLogger("hand_driver")
HAND_STATE_CODEC = FixedCodec(msgs.hand_state_t)
HB = msgs.heartbeat_t


class LinkLost(Exception):
    """The port failed (I/O error, device gone, peer closed); reopen it."""


class HandConfigError(Exception):
    """The connected hand and the settings disagree (unknown limits, a hard limit above the firmware's):
    running it would not be safe, and retrying cannot help."""


class Link:
    """An open serial port with its frame parser; request/reply with the bus served while waiting."""

    def __init__(self, port: str, baud: int, device_id: int, bus: Any, counters: dict[str, int]) -> None:
        self.port, self.baud, self.device_id = port, baud, device_id
        self.bus = bus
        self.counters = counters
        self.parser = qb.FrameParser()
        self.ser: serial.Serial | None = None
        self.fd = -1
        self.in_step = False  # the last reply answered the last request, and nothing else arrived

    def open(self) -> None:
        self.close()
        try:
            ser = serial.Serial(
                self.port, self.baud, bytesize=8, parity="N", stopbits=1, timeout=0,
                xonxoff=False, rtscts=False, dsrdtr=False, exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkLost(f"cannot open {self.port}: {exc}") from exc
        try:  # FTDI: 1 ms latency timer instead of 16 ms; a pty has no such setting
            ser.set_low_latency_mode(True)
        except (OSError, ValueError, AttributeError, NotImplementedError):
            pass
        self.ser, self.fd = ser, ser.fileno()
        self.parser.reset()
        self.discard_input()

    def close(self) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            except (serial.SerialException, OSError):
                pass
        self.ser, self.fd = None, -1
        self.in_step = False

    def write(self, data: bytes) -> None:
        if self.fd < 0:
            raise LinkLost("port not open")
        try:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self.fd, view)
                except BlockingIOError:
                    select.select([], [self.fd], [], 0.01)
                    continue
                view = view[n:]
        except OSError as exc:
            raise LinkLost(f"write to {self.port} failed: {exc.strerror or exc}") from exc

    def _read_some(self) -> bytes:
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EAGAIN:
                return b""
            raise LinkLost(f"read from {self.port} failed: {exc.strerror or exc}") from exc
        if not data:
            raise LinkLost(f"{self.port}: device closed the link")
        return data

    def discard_input(self) -> int:
        """Drop whatever is waiting (late replies of timed-out requests), so replies stay in step."""
        n = 0
        while True:
            r, _, _ = select.select([self.fd], [], [], 0)
            if not r:
                break
            data = self._read_some()
            if not data:
                break
            n += len(self.parser.feed(data))
        if n:
            self.counters["stale_replies"] += n
        return n

    def wait_reply(self, expect: int, timeout_s: float) -> qb.Frame | None:
        """The next frame with command `expect` from our device; None on timeout. Only the serial port wakes
        this wait: the bus is drained once a cycle, between round trips (HandDriver._serve_bus)."""
        deadline = time.perf_counter() + timeout_s
        fds = [self.fd]
        bad0 = self.parser.bad_frames
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                for f in self.parser.expire():  # a false header may have held the reply back
                    if self._matches(f, expect):
                        return f
                return None
            try:
                r, _, _ = select.select(fds, [], [], remaining)
            except InterruptedError:
                continue
            if self.fd in r:
                for f in self.parser.feed(self._read_some()):
                    if self._matches(f, expect):
                        return f
                if self.parser.bad_frames > bad0 and not self.parser.pending:
                    # the reply arrived corrupted (bad checksum/length) and nothing else is on its way:
                    # give up now instead of waiting out the timeout (30 ms for each corrupted reply)
                    self.counters["corrupt_replies"] += 1
                    return None

    def _matches(self, f: qb.Frame, expect: int) -> bool:
        if f.command == expect and f.device_id == self.device_id:
            return True
        self.counters["unexpected_frames"] += 1
        return False

    def request(self, req: bytes, expect: int, timeout_s: float, attempts: int = 1) -> qb.Frame | None:
        for _ in range(attempts):
            self.discard_input()
            self.write(req)
            f = self.wait_reply(expect, timeout_s)
            if f is not None:
                return f
            self.counters["timeouts"] += 1
        return None

    def read_raw(self, first_s: float, quiet_s: float, max_s: float) -> bytes:
        """Unframed bytes (GET_INFO text): the first within first_s, then until quiet_s of silence or max_s."""
        out = bytearray()
        start = time.perf_counter()
        end = start + max_s
        while time.perf_counter() < end:
            r, _, _ = select.select([self.fd], [], [], first_s - (time.perf_counter() - start) if not out else quiet_s)
            if not r:
                break
            out += self._read_some()
        return bytes(out)


MAX_MEASUREMENT_AGE_S = 0.005  # a decision is made on a measurement at most this old (a few cycles at 1 kHz)


@dataclass
class Measurement:
    utime: int
    positions: tuple[int, ...]
    currents: tuple[int, int]
    round_trip_us: float
    mono: float  # monotonic time it was read


class HandDriver:
    """The driver on one bus and one serial port. args: its settings, the process's parsed command line
    (procs.hand_driver.build_parser): port, baud, device id, timeouts, limits, stop modes, rate cap."""

    def __init__(self, args: Any, bus: Any, hb: Heartbeat, stop: StopFlag) -> None:
        self.args = args
        self.bus, self.hb, self.stop = bus, hb, stop
        self.base_cfg = base_safety_config(args)  # the limits are the connected hand's (_set_limits)
        self.cfg = self.base_cfg
        self.safety = HandSafety(self.cfg)
        self.limits: HandLimits | None = None
        self.counters = hb.counters
        for k in (
            "round_trips", "timeouts", "bad_frames", "reconnects", "commands", "overcurrent_limited",
            "warning_cycles", "stale_hold_cycles", "estop_cycles", "stale_replies", "unexpected_frames",
            "activations", "resync_hold_cycles", "corrupt_replies", "estop_immediate_writes", "rested",
        ):
            self.counters[k] = 0
        self.link = Link(args.port, args.baud, args.device_id, bus, self.counters)
        self.connect_timeout_s = args.connect_timeout_ms / 1000.0
        self.loop_timeout_s = args.reply_timeout_ms / 1000.0  # raised at connect to cover a slow hand
        self.command: msgs.hand_command_t | None = None
        self.command_rx = 0.0  # monotonic receive time of self.command
        self.estop_latch = EstopLatch()
        self.active = False
        self.want_active = True
        self.seq = 0
        self.last_ref: int | None = None
        self.last_cmd_utime = 0
        self.last_tactile_utime = 0
        self.meas: Measurement | None = None
        self.connected = False
        self.ever_connected = False
        self._bad_base = 0
        self._last_warn_log = 0.0
        bus.subscribe(HAND_COMMAND, FixedCodec(msgs.hand_command_t), self._on_command)
        bus.subscribe(ESTOP, msgs.estop_t, self._on_estop)
        log.info("ESTOP: %s", bus.safety_note)

    # -- bus callbacks ------------------------------------------------------------------------------
    def _on_command(self, msg: msgs.hand_command_t, _ch: str, _recv: int) -> None:
        self.command, self.command_rx = msg, time.monotonic()
        self.counters["commands"] += 1

    def _on_estop(self, msg: msgs.estop_t, _ch: str, recv: int) -> None:
        if not self.estop_latch.update(msg):
            return  # the supervisor's repeat of what this process knows
        log.warning("ESTOP %s by %s: %s (handled %.1f ms after its utime)", "engaged" if msg.engaged else
                    "released", msg.source, msg.reason, (recv - msg.utime) / 1e3)
        if self.estop:
            self._stop_now()

    @property
    def estop(self) -> bool:
        return self.estop_latch.engaged

    def _stop_now(self) -> None:
        """Write the stop reference at once, from the newest measurement, instead of after the reply in
        flight (SET_INPUTS has no reply, so the link stays in step). A hold at a position up to one round
        trip old can only open the hand a little, never close it."""
        m = self.meas
        if not self.connected or m is None:
            return  # the next cycle decides (a reconnect starts from a measurement)
        d = self.safety.decide(position=m.positions[0], current_ma=m.currents[0], command_ref=None,
                               command_age_s=None, stop=self._stop_mode(None))
        try:
            self.link.write(qb.set_inputs(self.args.device_id, d.reference, 0))
        except LinkLost:
            return  # the main loop meets the same failure on its next request
        self.last_ref = d.reference
        self.counters["estop_immediate_writes"] += 1

    # -- connection ---------------------------------------------------------------------------------
    def connect(self) -> bool:
        """Open, ping, identify, activate, first measurement. False (and the reason logged) on failure;
        HandConfigError when the hand's limits make running it unsafe."""
        a, link = self.args, self.link
        try:
            link.open()
            t0 = time.perf_counter()
            pong = link.request(qb.ping(a.device_id), Cmd.PING, self.connect_timeout_s, attempts=3)
            if pong is None:
                raise LinkLost(
                    f"no answer to PING from device id {a.device_id} on {a.port} at {a.baud} baud "
                    "(hand powered off, wrong port, id or baud rate?)"
                )
            slowest = time.perf_counter() - t0
            self._set_limits(self._read_info())
            if self.ever_connected:  # the hand may have been reset meanwhile: no closing on old commands
                self.safety.resync()
            else:
                self.safety.reset()
            self.meas = None
            if not self._set_active(self.want_active):
                raise LinkLost(f"device {a.device_id} on {a.port} did not confirm activation")
            if not self._measure(timeout_s=self.connect_timeout_s):
                raise LinkLost(f"device {a.device_id} on {a.port} answers PING but not GET_CURR_AND_MEAS")
            slowest = max(slowest, self.meas.round_trip_us * 1e-6 if self.meas else 0.0)
        except LinkLost as exc:
            link.close()
            self.connected = False
            self.hb.set(HB.FAULT, str(exc))
            return False
        except HandConfigError as exc:
            link.close()
            self.connected = False
            self.hb.set(HB.FAULT, str(exc))
            raise
        floor = a.reply_timeout_ms / 1000.0
        loop = min(self.connect_timeout_s, max(floor, 4.0 * slowest))
        if loop != self.loop_timeout_s:
            log.info("reply timeout %.0f ms (slowest connect round trip %.1f ms)", loop * 1e3, slowest * 1e3)
        self.loop_timeout_s = loop
        self.connected = True
        self.hb.set(HB.OK, f"connected to {a.port}")
        return True

    def _read_info(self) -> qb.DeviceInfo:
        """GET_INFO as qbrobotics' tools read it: the text may take up to 200 ms, then comes in pieces."""
        a, link = self.args, self.link
        link.discard_input()
        link.write(qb.get_info(a.device_id))
        raw = link.read_raw(a.info_timeout_ms / 1000.0, qb.INFO_QUIET_S, 2.0)
        link.parser.reset()  # ASCII, not frames
        text = qb.decode_info(raw)
        info = qb.parse_info(text)
        if not text:
            if a.hand_model == "auto":
                raise LinkLost(f"no GET_INFO text from {a.port} within {a.info_timeout_ms:.0f} ms")
            log.warning("no GET_INFO text within %.0f ms: the %s model's limits apply", a.info_timeout_ms, a.hand_model)
        elif not info.firmware:
            log.warning("GET_INFO text not understood: %s", text.replace("\r\n", " | ")[:300])
        return info

    def _set_limits(self, info: qb.DeviceInfo) -> None:
        """The reference range and current limit of the hand now connected (it may be another one)."""
        a = self.args
        try:
            limits = resolve_limits(info if info.text else None, a.hand_model, a.max_ticks, a.firmware_current_limit_ma)
            cfg = replace(self.base_cfg, min_ticks=limits.min_ticks, max_ticks=limits.max_ticks,
                          firmware_limit_ma=limits.firmware_current_limit_ma)
            cfg.validate()
        except (LimitsError, ValueError) as exc:
            raise HandConfigError(f"{a.port}: {exc}") from None
        if limits != self.limits:
            log.info("connected to %s: %s", a.port, info.summary() if info.firmware else "(no hand info)")
            log.info("enforcing %s", limits.describe())
            for note in limits.notes:
                log.warning("%s", note)
        if cfg != self.cfg:
            self.cfg = cfg
            self.safety = HandSafety(cfg)
        self.limits = limits

    def _set_active(self, on: bool) -> bool:
        """Switch the motor and wait until GET_ACTIVATE confirms it. The firmware answers GET_ACTIVATE from
        the reference it copies once per control cycle, so the reply right after ACTIVATE can be the old
        state: poll instead of switching again (each ACTIVATE also resets the reference to the position)."""
        dev, link = self.args.device_id, self.link
        timeout = self.connect_timeout_s
        for _ in range(2):  # a second ACTIVATE only if the first seems lost
            link.discard_input()
            link.write(qb.activate(dev, on) + qb.get_activate(dev))
            deadline = time.perf_counter() + 2 * timeout
            while True:
                f = link.wait_reply(Cmd.GET_ACTIVATE, timeout)
                if f is None:
                    self.counters["timeouts"] += 1
                else:
                    try:
                        if qb.decode_activate(f) == on:
                            self.active = on
                            self.counters["activations"] += 1
                            log.info("motor %s", "activated" if on else "deactivated")
                            return True
                    except qb.ProtocolError:
                        self.counters["unexpected_frames"] += 1
                if time.perf_counter() >= deadline:
                    break
                time.sleep(0.002)  # a few firmware cycles
                link.discard_input()
                link.write(qb.get_activate(dev))
        return False

    # -- one round trip -------------------------------------------------------------------------------
    def _measure(self, prefix: bytes = b"", timeout_s: float | None = None) -> bool:
        """GET_CURR_AND_MEAS round trip into self.meas; prefix (a SET_INPUTS frame) goes out in the same
        write. False, and no measurement, on timeout: a decision is never made on a missing or aging
        measurement."""
        link = self.link
        if not link.in_step or link.parser.pending:  # after a timeout or stray bytes: drop late replies first
            link.discard_input()
        t0 = time.perf_counter()
        link.write(prefix + qb.get_curr_and_meas(self.args.device_id))
        unexpected = self.counters["unexpected_frames"]
        f = link.wait_reply(Cmd.GET_CURR_AND_MEAS, self.loop_timeout_s if timeout_s is None else timeout_s)
        self.meas = None
        # In step: this reply answered this request and nothing else came. Only then may the next request
        # skip looking for late replies (a syscall a cycle saved in the normal case).
        link.in_step = f is not None and self.counters["unexpected_frames"] == unexpected
        if f is None:
            self.counters["timeouts"] += 1
            link.parser.reset()
            return False
        t1 = time.perf_counter()
        utime = now_utime()
        try:
            cm = qb.decode_curr_and_meas(f)
        except qb.ProtocolError:
            self.counters["unexpected_frames"] += 1
            return False
        self.meas = Measurement(utime, cm.positions, cm.currents_ma, (t1 - t0) * 1e6, time.monotonic())
        self.counters["round_trips"] += 1
        self.hb.events += 1
        return True

    def _stop_mode(self, shutting_down: str | None) -> str | None:
        if shutting_down is not None:
            return shutting_down
        return self.args.on_estop if self.estop else None

    def cycle(self, shutting_down: str | None = None) -> bool:
        """Decide the reference from the newest measurement and command, and write it in the same write as
        the next GET_CURR_AND_MEAS; the reply is the next measurement, published with that reference.
        One write and one reply per cycle: every serial write wakes the hand's side of the link. A
        measurement older than MAX_MEASUREMENT_AGE_S (after a timeout or a stall) is taken again before
        deciding. False on a reply timeout (the reference written stands; the next cycle re-measures)."""
        a = self.args
        cmd = self.command
        age = time.monotonic() - self.command_rx if cmd is not None else None
        fresh = cmd is not None and age is not None and age <= self.cfg.command_timeout_s
        # A fresh command may switch the motor; a stop or a stale command never changes activation.
        if fresh and shutting_down is None and not self.estop and bool(cmd.activate) != self.active:
            self.want_active = bool(cmd.activate)
            if not self._set_active(self.want_active):
                self.hb.error(f"activation {'on' if self.want_active else 'off'} not confirmed")
        m = self.meas
        if m is None or time.monotonic() - m.mono > MAX_MEASUREMENT_AGE_S:
            if not self._measure():
                return False
            m = self.meas
        cmd = self.command  # the newest, possibly received while a reply was in flight
        age = time.monotonic() - self.command_rx if cmd is not None else None
        d = self.safety.decide(
            position=m.positions[0],
            current_ma=m.currents[0],
            command_ref=float(cmd.reference) if cmd is not None else None,
            command_age_s=age,
            stop=self._stop_mode(shutting_down),
        )
        self.last_ref = d.reference
        if d.source == "command":
            self.last_cmd_utime, self.last_tactile_utime = cmd.utime, cmd.tactile_utime
        if not self._measure(prefix=qb.set_inputs(a.device_id, d.reference, 0)):
            return False
        self._publish(self.meas, d)
        self._count(d, self.meas)
        return True

    def _count(self, d: Decision, m: Measurement) -> None:
        c = self.counters
        if d.limited:
            c["overcurrent_limited"] += 1
        if d.level == 1:
            c["warning_cycles"] += 1
        if d.source == "hold-stale":
            c["stale_hold_cycles"] += 1
        elif d.source == "hold-resync":
            c["resync_hold_cycles"] += 1
        if self.estop:
            c["estop_cycles"] += 1
        if d.level > 0:
            now = time.monotonic()
            if now - self._last_warn_log > 1.0:
                self._last_warn_log = now
                log.warning(
                    "motor current %d mA above the %s (%g mA); reference %d",
                    m.currents[0],
                    "hard limit" if d.level == 2 else "warning level",
                    self.cfg.hard_current_ma if d.level == 2 else self.cfg.warn_current_ma,
                    d.reference,
                )

    def _publish(self, m: Measurement, d: Decision) -> None:
        """HAND_STATE: the measurement, and the reference written with the request that read it."""
        pos = (*m.positions, 0, 0, 0)[:3]
        cmd = d.source == "command"
        bad = self.link.parser.bad_frames + self._bad_base
        self.counters["bad_frames"] = bad
        self.bus.publish_raw(HAND_STATE, HAND_STATE_CODEC.pack(  # hand_state_t's fields, in order
            m.utime, self.seq, *pos, *m.currents, self.active, int(d.reference),
            self.last_cmd_utime if cmd else 0, self.last_tactile_utime if cmd else 0, d.level, d.fresh,
            self.counters["timeouts"], bad, m.round_trip_us))
        self.seq += 1

    # -- main loop ---------------------------------------------------------------------------------
    def run(self) -> int:
        a = self.args
        period = 1.0 / a.max_rate_hz if a.max_rate_hz > 0 else 0.0
        self.hb.target_hz = a.max_rate_hz
        self.cap = DutyCap(a.max_duty) if a.max_duty > 0 else None
        next_t = time.perf_counter()
        misses = 0
        last_fail_log = 0.0
        give_up = time.monotonic() + a.give_up_s if a.give_up_s > 0 else None
        while not self.stop:
            self.hb.poll()
            if not self.connected:
                if self.connect():
                    if self.ever_connected:
                        self.counters["reconnects"] += 1
                    self.ever_connected = True
                    log.info("link up on %s", a.port)
                    misses = 0
                    give_up = None
                    continue
                now = time.monotonic()
                if now - last_fail_log > 5.0:
                    last_fail_log = now
                    log.error("%s; retrying every %.1f s", self.hb.detail, a.retry_s)
                if give_up is not None and now > give_up:
                    log.error("giving up after %.0f s without a working link", a.give_up_s)
                    return 1
                self._serve_bus(a.retry_s)
                continue
            try:
                ok = self.cycle()
            except LinkLost as exc:
                self._link_lost(str(exc))
                continue
            if ok:
                if misses:
                    self.hb.set(HB.OK, f"connected to {a.port}")
                misses = 0
            else:
                misses += 1
                self.hb.set(HB.DEGRADED, f"{misses} reply timeouts in a row on {a.port}")
                if misses >= a.max_timeouts:
                    self._link_lost(f"{misses} reply timeouts in a row")
                    continue
            rest = self.cap.rest_until(time.monotonic()) if self.cap else 0.0
            if rest:  # over its share of the core (a slow machine): fewer round trips, reported as the rate
                self.counters["rested"] = self.cap.rests  # windows cut short
                self._serve_bus(max(0.0, rest - time.monotonic()))
                next_t = time.perf_counter()
                continue
            if period:
                next_t += period
                wait = next_t - time.perf_counter()
                if wait > 0:
                    self._serve_bus(wait)
                    continue
                if wait < -period:  # a whole period late (a timeout, a reconnect): do not burst to catch up
                    next_t = time.perf_counter()
            self.bus.drain()
        return self.shutdown()

    def _link_lost(self, why: str) -> None:
        log.error("link lost: %s", why)
        self._bad_base += self.link.parser.bad_frames
        self.link.parser = qb.FrameParser()
        self.link.close()
        self.connected = False
        self.meas = None
        self.hb.set(HB.FAULT, f"link lost: {why}")

    def _serve_bus(self, duration_s: float) -> None:
        """Wait out duration_s, then handle what the bus brought. Not woken by each datagram: the
        group carries ~3,000 messages/s, and the newest command (all this needs) is as fresh after a
        wait of one rate-capped period (~1 ms) as it would be after a wake-up per message."""
        end = time.perf_counter() + duration_s
        while not self.stop:
            remaining = end - time.perf_counter()
            if remaining <= 0:
                break
            time.sleep(min(remaining, 0.02))  # 20 ms slices while the link is down: ESTOP stays prompt
            self.bus.drain()
            self.hb.poll()

    def shutdown(self) -> int:
        """Open or hold the hand as configured before exiting (a lost link has nothing to do)."""
        a = self.args
        self.hb.set(HB.STOPPING, f"shutdown: {a.on_shutdown}")
        if not self.connected:
            return 0
        try:
            if a.on_shutdown == "open":
                end = time.monotonic() + a.shutdown_timeout_s
                while time.monotonic() < end:
                    if self.cycle(shutting_down="open") and self.meas.positions[0] <= a.open_tolerance_ticks:
                        break
                    time.sleep(0.001)
                log.info("shutdown: hand opened to %s", self.meas.positions[0] if self.meas else "?")
            else:
                for _ in range(3):
                    if self.cycle(shutting_down="hold"):
                        break
                log.info("shutdown: holding at %s", self.last_ref)
        except LinkLost as exc:
            log.error("shutdown: %s", exc)
        finally:
            self.link.close()
            self.hb.send()
        return 0


def base_safety_config(args: Any) -> HandSafetyConfig:
    """The driver's settings; the range and the firmware limit are the connected hand's."""
    return HandSafetyConfig(
        warn_current_ma=args.warn_current_ma,
        hard_current_ma=args.hard_current_ma,
        firmware_limit_ma=float("inf"),
        command_timeout_s=args.command_timeout_ms / 1000.0,
        overcurrent_backoff_ticks=args.overcurrent_backoff_ticks,
    )


def settings_problems(args: Any) -> list[str]:
    """What is wrong with the driver's settings before the hand answers, one line each ([] = fine)."""
    problems = []
    if not 1 <= args.device_id <= 255:
        problems.append(f"--device-id {args.device_id} outside 1..255")
    if args.reply_timeout_ms <= 0 or args.max_timeouts < 1:
        problems.append("--reply-timeout-ms must be > 0 and --max-timeouts >= 1")
    if not 0.0 <= args.max_duty <= 1.0:
        problems.append("--max-duty must be between 0 and 1 (a share of a core)")
    if args.connect_timeout_ms < args.reply_timeout_ms or args.info_timeout_ms <= 0:
        problems.append("--connect-timeout-ms must be >= --reply-timeout-ms and --info-timeout-ms > 0")
    if args.max_ticks is not None and not 0 < args.max_ticks <= qb.INT16_MAX:
        problems.append(f"--max-ticks {args.max_ticks} outside 1..{qb.INT16_MAX}")
    try:
        base_safety_config(args).validate()
        if args.hand_model != "auto" or args.firmware_current_limit_ma is not None:
            # what is known before the hand answers (it may still report other limits)
            lim = resolve_limits(None, args.hand_model, args.max_ticks, args.firmware_current_limit_ma)
            replace(base_safety_config(args), firmware_limit_ma=lim.firmware_current_limit_ma).validate()
    except (LimitsError, ValueError) as exc:
        if not (isinstance(exc, LimitsError) and args.hand_model == "auto"):
            problems.append(str(exc))
    return problems
