"""SoftHand firmware emulator: the qbrobotics serial protocol in front of the SoftHand plant, on a pty.

Two layers, so the simulated world can embed it in its own loop:
- `Firmware(plant, device_id, model, clock)`: pure. Its control cycle is the plant's step; its reply
  delays run on `clock` (default: the plant's simulated time, deterministic for tests; the processes
  give it the wall clock, as a real firmware's delays are, also when the simulated world runs slower
  than real time). `feed(request bytes)` returns the reply bytes due now, `poll()` after each plant
  step processes what waited, and `take_output()` returns the replies that have come due since. It behaves as NMMI's
  SoftHandPRO-and-Generic-FW-PSoC5 firmware does (command_processing.c, interruptions.c), awkward parts
  included:
  * the receive state machine of ``interrupt_manager``: ``::`` found in a 3-byte window, then the id
    byte and LEN are taken whatever they are; LEN outside 2..128 drops back to waiting; a packet for
    another id is skipped by its LEN; a bad checksum drops the packet silently. So a garbage ``:``
    right before a frame, or a corrupted LEN, swallows the frame: only a retry gets an answer.
  * own id or broadcast 0 accepted, replies carry the device's own id; ``?\\r\\n`` asks for the info text.
  * commands the firmware's switch does not list fall to its default and are ignored: SET_WATCHDOG
    (143) and SET_INPUTS_ACK (147) among them. Nothing stops the motor when the host goes silent.
  * SET_INPUTS is clamped by the firmware to its position limit (SoftHand PRO 0..16000, generic
    0..19000, gentlegrasp.hand.model); the current limit (1500 mA by default) is the plant's.
  * ACTIVATE switches the motor at once (reference := position, no jump) but GET_ACTIVATE answers from
    ``g_ref``, which the control loop copies from ``g_refNew`` once per cycle: a GET_ACTIVATE in the same
    cycle as the ACTIVATE (one USB write) reports the old state. GET_INPUTS answers ``g_refOld``.
  * GET_INFO: the firmware builds the text and writes it before it does anything else; the text comes
    `info_delay_s` after the request and requests that arrive meanwhile wait. `reply_delay_s` delays
    every framed reply (a legacy firmware; qbrobotics' tools allow 200 ms).
- `PtyServer(firmware, link_path)`: a pseudo-terminal in raw mode symlinked at link_path, with
  `fileno()`, `service(timeout_s)` and `poll()` for a select-based single-threaded loop. The server keeps
  its own slave descriptor open, so a driver closing and reopening the port never makes the master read EIO.

Standalone (`python -m gentlegrasp.sim.softhand_emulator --pty-link PATH [--firmware softhand-pro]`) it
steps the plant at 1 kHz in real time and services the pty between steps.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import select
import sys
import termios
import time
import tty
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, replace

from gentlegrasp.hand import qbproto as qb
from gentlegrasp.hand.model import DEFAULT_MODEL, MODELS, HandModel
from gentlegrasp.hand.qbproto import Cmd
from gentlegrasp.sim.plant import NoObject, ScriptedObject, SoftHandPlant

log = logging.getLogger("gentlegrasp.softhand_emulator")

FIRMWARE_VERSION = "v. 2.0.1"  # FIRMWARE_CONFIGURATION.h of the firmware this emulator follows
# [assumed] time from the GET_INFO request to its text: building ~1-2 kB with sprintf on the PSoC5 and
# sending it at 2 Mbaud; not published. qbAPI reads the text 200 ms after the request.
INFO_DELAY_S = 0.1
# Commands the NMMI SoftHand firmwares' command switch handles (the rest fall to its default).
HANDLED = frozenset({Cmd.PING, Cmd.GET_INFO, Cmd.ACTIVATE, Cmd.GET_ACTIVATE, Cmd.SET_INPUTS, Cmd.GET_INPUTS,
                     Cmd.GET_MEASUREMENTS, Cmd.GET_CURRENTS, Cmd.GET_CURR_AND_MEAS})


@dataclass
class SetInputsRecord:
    """One SET_INPUTS as the firmware saw it, with the last measurement it had sent before (for tests)."""

    sim_time_s: float
    reference: int  # as requested (before clipping)
    last_sent_position: int | None
    last_sent_current_ma: int | None


class FirmwareRx:
    """The firmware's receive state machine (``interrupt_manager``): bytes in, packets out, one at a time.

    A packet is (device id, body) with body = command, payload, checksum (LEN bytes); the checksum is
    the command processor's to check, as in the firmware. ``"?\\r\\n"`` outside a packet gives
    (-1, b"") (the info request of qbAPI's RS485GetInfo).
    """

    WAIT_START, WAIT_ID, WAIT_LENGTH, RECEIVE, UNLOAD = range(5)

    def __init__(self, device_id: int) -> None:
        self.device_id = device_id
        self._buf = bytearray()
        self._state = self.WAIT_START
        self._queue = [0, 0, 0]
        self._id = 0
        self._len = 0
        self._body = bytearray()
        self.other_id = 0  # packets for another device, skipped
        self.bad_length = 0  # LEN outside 2..128

    def push(self, data: bytes) -> None:
        self._buf += data

    @property
    def pending(self) -> int:
        return len(self._buf)

    def next_packet(self) -> tuple[int, bytes] | None:
        """Consume bytes until one packet completes (returned) or the input runs out (None)."""
        buf = self._buf
        # A whole packet for this device at the head of the input, between packets (the driver's every
        # request): sliced at once, with the state the byte loop below would leave. The byte before it must
        # not be ':' (the byte loop would then start the packet one byte early).
        if self._state == self.WAIT_START and self._queue[2] != 0x3A and len(buf) >= 4 and buf[0] == 0x3A \
                and buf[1] == 0x3A and 1 < buf[3] <= qb.MAX_LEN and len(buf) >= 4 + buf[3] \
                and buf[2] in (self.device_id, qb.BROADCAST_ID):
            self._id, self._len = buf[2], buf[3]
            end = 4 + self._len
            self._body = bytearray(buf[4:end])
            self._queue[:] = (0, 0, 0)
            del buf[:end]
            return self._id, bytes(self._body)
        return self._next_bytewise()

    def _next_bytewise(self) -> tuple[int, bytes] | None:
        """The firmware's receive interrupt, one byte at a time (``interrupt_manager``)."""
        buf = self._buf
        i = 0
        try:
            while i < len(buf):
                b = buf[i]
                i += 1
                st = self._state
                if st == self.WAIT_START:
                    q = self._queue
                    q[0], q[1], q[2] = q[1], q[2], b
                    if q[1] == 0x3A and q[2] == 0x3A:
                        q[0] = q[1] = q[2] = 0
                        self._state = self.WAIT_ID
                    elif q == [0x3F, 0x0D, 0x0A]:
                        q[0] = q[1] = q[2] = 0
                        return -1, b""
                elif st == self.WAIT_ID:
                    self._id = b
                    self._state = self.WAIT_LENGTH
                elif st == self.WAIT_LENGTH:
                    if b <= 1 or b > qb.MAX_LEN:
                        self.bad_length += 1
                        self._state = self.WAIT_START
                    else:
                        self._len = b
                        self._body = bytearray()
                        mine = self._id in (self.device_id, qb.BROADCAST_ID)
                        self._state = self.RECEIVE if mine else self.UNLOAD
                        if not mine:
                            self.other_id += 1
                elif st == self.RECEIVE:
                    self._body.append(b)
                    if len(self._body) >= self._len:
                        self._state = self.WAIT_START
                        return self._id, bytes(self._body)
                else:  # UNLOAD: skip LEN bytes of another device's packet
                    self._len -= 1
                    if self._len <= 0:
                        self._state = self.WAIT_START
            return None
        finally:
            del buf[:i]


class Firmware:
    """The device side of the protocol over a SoftHandPlant. Pure: bytes in, bytes out, plant time."""

    def __init__(
        self,
        plant: SoftHandPlant,
        device_id: int = qb.DEFAULT_ID,
        record: Callable[[SetInputsRecord], None] | None = None,
        model: str | HandModel = DEFAULT_MODEL,
        info_delay_s: float = INFO_DELAY_S,
        reply_delay_s: float = 0.0,
        current_limit_ma: float | None = None,
        max_ticks: int | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        if not 1 <= device_id <= 255:
            raise ValueError(f"device id {device_id} outside 1..255")
        if isinstance(model, str):
            if model not in MODELS:
                raise ValueError(f"unknown firmware model {model!r}; expected one of {', '.join(MODELS)}")
            model = MODELS[model]
        if info_delay_s < 0 or reply_delay_s < 0:
            raise ValueError("reply delays must be >= 0")
        self.model = model
        self.plant = plant
        self.device_id = device_id
        self.rx = FirmwareRx(device_id)
        self.record = record
        self.max_ticks = int(max_ticks if max_ticks is not None else model.max_ticks)  # pos_lim_sup
        self.current_limit_ma = float(current_limit_ma if current_limit_ma is not None else model.current_limit_ma)
        if self.current_limit_ma <= 0:
            raise ValueError("the emulated current limit must be positive")
        # the firmware's current loop is what limits the motor current: the plant's limit is the firmware's
        plant.params = replace(plant.params, current_limit_ma=self.current_limit_ma)
        self._clock = clock or (lambda: self.plant.time_s)
        self.info_delay_s = info_delay_s
        self.reply_delay_s = reply_delay_s
        self.frames = 0  # packets with a good checksum for this device
        self.bad_checksum = 0
        self.unknown = 0  # commands the firmware does not handle (ignored, like its switch's default)
        self.malformed = 0  # right command, payload too short to read
        self.commands: Counter[int] = Counter()  # per command code, every good packet
        self._last_pos: int | None = None
        self._last_cur: int | None = None
        self._out: deque[tuple[float, bytes]] = deque()  # (due plant time, bytes), in order
        self._busy_until = -1.0
        # g_ref / g_refOld: the references the control loop copies once per cycle (active, position)
        self._cycle_t = plant.time_s
        self._ref = (plant.active, plant.reference)
        self._ref_old = self._ref

    @property
    def other_id(self) -> int:
        return self.rx.other_id

    @property
    def bad_length(self) -> int:
        return self.rx.bad_length

    def info_text(self) -> str:
        """The GET_INFO text, in the firmware's prepare_generic_info layout (motor 1)."""
        p, m = self.plant, self.model
        enc = p.encoders()
        ref = int(round(self._ref_old[1]))
        pro = m.device_type == "SOFTHAND PRO"
        lines = [
            "", f"Firmware version: {m.firmware_name} {FIRMWARE_VERSION}", "",
            "DEVICE INFO", f"ID: {self.device_id}", f"Device: {m.device_type}",
            f"Hand side: {'LEFT' if pro else 'RIGHT'}", "User: GENERIC USER", "",
            "MOTOR 1 INFO", f"Motor reference - Position: {ref} ",
            f"Motor enabled: {'YES' if self._ref[0] else 'NO'}",
        ]
        text = "\r\n".join(lines) + "\r\nPWM rescaling activation: NO\n"  # sic: the firmware's lone \n
        lines = [
            "PWM Limit: 100", "", "MEASUREMENTS INFO", "Sensor value: " + ", ".join(str(e) for e in enc),
            "Battery 1 Voltage (mV): 12000", "Full charge power tension 1 (mV): 12600",
            f"Current 1 (mA): {p.currents_ma()[0]}",
        ]
        if pro:
            lines.append(f"Last Grasp Hold Current 1 (mA): {p.currents_ma()[0]}")
        lines += [
            "", "MOTOR 1 CONFIGURATION",
            "PID Controller: P -> 0.016495  I -> 0.000000  D -> 0.006989",
            "Current PID Controller: P -> 1.000000  I -> 0.000992  D -> 0.000000",
            "Startup activation: NO", "Input mode: USB", "Control mode: Position",
            f"Absolute encoder position: {'YES' if pro else 'NO'}", "Motor-Handle Ratio: 22", "",
            "Sensor resolution: 3, 3, 3", "Measurement Offset: 0, 0, 0",
            "Measurement Multiplier: 1.000000, 1.000000, 1.000000",
            "Current lookup table: 0.000000, 0.000000, 0.000000, 0.000000, 0.000000, 0.000000",
            "Position limit active: 1", f"Position limit motor: inf -> 0  sup -> {self.max_ticks}  ",
            "Max step pos and neg: 0 0", f"Current limit: {int(round(self.current_limit_ma))}", "",
            "EMG CONFIGURATION", "EMG thresholds [0 - 1024]: 200, 200", "EMG max values [0 - 4096]: 1024, 1024",
            "EMG inversion: NO", "Calibration enabled: NO", "EMG max speed: 100 100", "",
            "Last FW cycle time: 110 us", "", "",
        ]
        return text + "\r\n".join(lines)

    # -- timing ------------------------------------------------------------------------------------
    def _cycle(self) -> None:
        """The control loop's copy g_refOld := g_ref := g_refNew, once per plant step."""
        p = self.plant
        if p.time_s != self._cycle_t:
            self._cycle_t = p.time_s
            self._ref_old, self._ref = self._ref, (p.active, p.reference)

    def _emit(self, data: bytes, delay_s: float) -> None:
        due = self._clock() + delay_s
        if self._out and self._out[-1][0] > due:
            due = self._out[-1][0]  # one UART: a later reply never overtakes an earlier one
        self._out.append((due, data))

    def take_output(self) -> bytes:
        """The reply bytes that have come due."""
        now = self._clock()
        out = bytearray()
        while self._out and self._out[0][0] <= now + 1e-12:
            out += self._out.popleft()[1]
        return bytes(out)

    @property
    def waiting_output(self) -> int:
        return len(self._out)

    def poll(self) -> None:
        """After a plant step: the loop's reference copy and the requests that waited; the replies that
        come due stay queued for take_output() (the PtyServer writes them)."""
        self._cycle()
        self._process()

    def feed(self, data: bytes) -> bytes:
        """Process request bytes (any split, any garbage); returns the reply bytes due now, maybe b""."""
        self._cycle()
        self.rx.push(data)
        self._process()
        return self.take_output()

    def _process(self) -> None:
        while self._clock() >= self._busy_until:
            pkt = self.rx.next_packet()
            if pkt is None:
                return
            dev, body = pkt
            if dev < 0:  # "?\r\n"
                self._send_info()
                continue
            if qb.checksum(body[:-1]) != body[-1]:
                self.bad_checksum += 1  # commProcess: dropped, no reply
                continue
            self.frames += 1
            self.commands[body[0]] += 1
            try:
                reply = self._handle(body[0], bytes(body[1:-1]))
            except qb.ProtocolError:
                self.malformed += 1
                continue
            if reply:
                self._emit(reply, self.reply_delay_s)

    def _send_info(self) -> None:
        self._emit(self.info_text().encode("ascii"), self.info_delay_s)
        self._busy_until = self._out[-1][0]  # nothing else runs while the firmware writes the text

    def _handle(self, c: int, payload: bytes) -> bytes:
        p, me = self.plant, self.device_id
        if c not in HANDLED:
            self.unknown += 1
            return b""
        if c == Cmd.PING:
            return qb.ping_reply(me)
        if c == Cmd.GET_INFO:
            if len(payload) < 2:
                raise qb.ProtocolError("GET_INFO needs an info type")
            if int.from_bytes(payload[:2], "big") == 0:  # INFO_ALL; other types are SD/counter texts
                self._send_info()
            return b""
        if c == Cmd.ACTIVATE:
            if len(payload) < 1:
                raise qb.ProtocolError("ACTIVATE needs 1 byte")
            p.activate(bool(payload[0] & 0x01))  # the plant sets reference := position on switch-on
            return b""
        if c == Cmd.GET_ACTIVATE:
            # g_ref[0].onoff (bit 0; bit 1 is a second motor's): this cycle's copy, maybe stale
            return qb.encode_frame(me, Cmd.GET_ACTIVATE, bytes((int(self._ref[0]),)))
        if c == Cmd.SET_INPUTS:
            if len(payload) < 4:
                raise qb.ProtocolError("SET_INPUTS needs 2 int16")
            ref, _second = qb.unpack_int16s(payload[:4], 2)
            if self.record is not None:
                self.record(SetInputsRecord(p.time_s, ref, self._last_pos, self._last_cur))
            p.set_reference(min(max(ref, 0), self.max_ticks))  # pos_lim_inf .. pos_lim_sup
            return b""
        if c == Cmd.GET_INPUTS:
            return qb.inputs_reply(me, int(round(self._ref_old[1])), 0)
        if c == Cmd.GET_MEASUREMENTS:
            enc = p.encoders()
            self._last_pos = enc[0]
            return qb.measurements_reply(me, enc)
        if c == Cmd.GET_CURRENTS:
            cur = p.currents_ma()
            self._last_cur = cur[0]
            return qb.currents_reply(me, cur)
        cur, enc = p.currents_ma(), p.encoders()  # GET_CURR_AND_MEAS
        self._last_pos, self._last_cur = enc[0], cur[0]
        return qb.curr_and_meas_reply(me, cur, enc)


class PtyServer:
    """The firmware behind a raw-mode pseudo-terminal, symlinked at link_path for the driver to open."""

    def __init__(self, firmware: Firmware, link_path: str | os.PathLike[str]) -> None:
        self.firmware = firmware
        self.link_path = os.fspath(link_path)
        self._master = -1
        self._slave = -1
        self.slave_name = ""
        self.bytes_in = 0
        self.bytes_out = 0
        self.dropped_replies = 0  # nobody reading and the pty buffer full
        self._open()

    def _open(self) -> None:
        if os.path.exists(self.link_path) and not os.path.islink(self.link_path):
            raise FileExistsError(f"{self.link_path} exists and is not a symlink; refusing to replace it")
        parent = os.path.dirname(os.path.abspath(self.link_path))
        if not os.path.isdir(parent):
            raise FileNotFoundError(f"directory {parent} for the pty link does not exist")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave, termios.TCSANOW)  # no echo, no line editing, 8-bit clean
        os.set_blocking(self._master, False)
        self.slave_name = os.ttyname(self._slave)
        tmp = f"{self.link_path}.{os.getpid()}.tmp"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.link_path)  # atomic: a stale link from a killed emulator is replaced
        log.info("SoftHand emulator on %s -> %s (id %d)", self.link_path, self.slave_name, self.firmware.device_id)

    def fileno(self) -> int:
        return self._master

    def service(self, timeout_s: float = 0.0) -> int:
        """Wait up to timeout_s for request bytes, answer them; returns the number of bytes read."""
        if self._master < 0:
            return 0
        try:
            r, _, _ = select.select([self._master], [], [], max(0.0, timeout_s))
        except InterruptedError:
            return 0
        if not r:
            self.poll()
            return 0
        return self.handle_readable()

    def poll(self) -> None:
        """After a plant step (or when idle): let the firmware run and send the replies now due."""
        if self._master >= 0:
            self.firmware.poll()
            self._write(self.firmware.take_output())

    def handle_readable(self) -> int:
        """Read and answer what is waiting (for callers that run their own select on fileno())."""
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return 0
        except OSError as exc:
            if exc.errno == errno.EIO:  # no slave open (cannot happen while we hold ours); do not spin
                time.sleep(0.001)
                return 0
            raise
        self.bytes_in += len(data)
        self._write(self.firmware.feed(data))
        return len(data)

    def _write(self, reply: bytes) -> None:
        if not reply:
            return
        try:
            n = os.write(self._master, reply)
            self.bytes_out += n
            if n < len(reply):
                self.dropped_replies += 1
        except BlockingIOError:
            self.dropped_replies += 1

    def close(self) -> None:
        """Remove the link if it is still ours, close the pty (the driver then sees the port vanish)."""
        try:
            if os.path.islink(self.link_path) and os.readlink(self.link_path) == self.slave_name:
                os.unlink(self.link_path)
        except OSError:
            pass
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1

    def __enter__(self) -> PtyServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- standalone -----------------------------------------------------------------------------------

OBJECTS = ("none", "rigid", "soft")


def make_contact(kind: str) -> NoObject | ScriptedObject:
    """Simple test objects: `rigid` stops all fingers at mid closure hard (the motor runs into its
    current limit), `soft` touches at the same place but yields (a sponge)."""
    if kind == "none":
        return NoObject()
    if kind == "rigid":
        return ScriptedObject([0.45, 0.5, 0.5, 0.5, 0.5], stiffness_n_per_mm=20.0)
    if kind == "soft":
        return ScriptedObject([0.45, 0.5, 0.5, 0.5, 0.5], stiffness_n_per_mm=0.3)
    raise ValueError(f"unknown object {kind!r}; expected one of {', '.join(OBJECTS)}")


def run_realtime(server: PtyServer, plant: SoftHandPlant, rate_hz: float, stop: Callable[[], bool]) -> dict:
    """Step the plant at rate_hz in real time and service the pty in between, until stop()."""
    dt = 1.0 / rate_hz
    nxt = time.monotonic() + dt
    steps = late = 0
    while not stop():
        now = time.monotonic()
        if now >= nxt:
            plant.step(dt)
            server.poll()
            steps += 1
            nxt += dt
            if now - nxt > 0.05:  # fell far behind (slow contact solve): slip rather than burst
                late += 1
                nxt = now + dt
            server.service(0.0)  # never starve the serial side, even when behind
            continue
        server.service(nxt - now)
    return {"steps": steps, "late": late}


def add_firmware_args(ap: argparse.ArgumentParser) -> None:
    """The emulated firmware's options (the standalone emulator and the simulated world share them)."""
    ap.add_argument("--firmware", choices=tuple(MODELS), default=DEFAULT_MODEL.name,
                    help="firmware build: its position limit and info text (gentlegrasp.hand.model)")
    ap.add_argument("--info-delay-ms", type=float, default=INFO_DELAY_S * 1e3,
                    help="GET_INFO text this long after the request (the firmware is busy meanwhile)")
    ap.add_argument("--reply-delay-ms", type=float, default=0.0,
                    help="every framed reply this much later (a slow legacy firmware; qbrobotics' tools allow 200)")


def firmware_from_args(plant: SoftHandPlant, args: argparse.Namespace, **kw) -> Firmware:
    """A firmware for a process: its reply delays on the wall clock."""
    return Firmware(plant, model=args.firmware, info_delay_s=args.info_delay_ms / 1e3,
                    reply_delay_s=args.reply_delay_ms / 1e3, clock=time.monotonic, **kw)


def main(argv: list[str] | None = None) -> int:
    from gentlegrasp.node.runtime import StopFlag, setup_logging

    ap = argparse.ArgumentParser(description="SoftHand firmware emulator on a pseudo-terminal")
    ap.add_argument("--pty-link", required=True, help="path of the symlink to the pty (the driver's --port)")
    ap.add_argument("--object", choices=OBJECTS, default="none")
    ap.add_argument("--device-id", type=int, default=qb.DEFAULT_ID)
    ap.add_argument("--rate", type=float, default=1000.0, help="plant step rate, Hz")
    add_firmware_args(ap)
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    setup_logging(args.log_level, "softhand_emulator")
    if args.rate <= 0:
        print("softhand_emulator: --rate must be positive", file=sys.stderr)
        return 2
    plant = SoftHandPlant(contact=make_contact(args.object))
    try:
        fw = firmware_from_args(plant, args, device_id=args.device_id)
        server = PtyServer(fw, args.pty_link)
    except (ValueError, OSError) as exc:
        print(f"softhand_emulator: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag().install()
    try:
        stats = run_realtime(server, plant, args.rate, lambda: bool(stop))
    finally:
        server.close()
    log.info(
        "stopped: %d steps (%d late), %d frames, %d bad checksum, %d bytes in, %d out",
        stats["steps"], stats["late"], fw.frames, fw.bad_checksum, server.bytes_in, server.bytes_out,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
