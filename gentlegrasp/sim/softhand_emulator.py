"""SoftHand firmware emulator: the qbrobotics serial protocol in front of the SoftHand plant, on a pty.

Two layers, so the simulated world can embed it in its own loop:
- `Firmware(plant, device_id)`: pure; `feed(request bytes) -> reply bytes`. Behaves like the PSoC
  firmware as far as a driver can tell: sliding-window framing, own id or broadcast 0 accepted, replies
  carry its own id, bad checksum dropped silently, ACTIVATE sets the reference to the position, SET_INPUTS
  clipped to the position limits, GET_INFO answered with raw unframed ASCII, SET_WATCHDOG deactivates the
  motor when no valid frame comes within the period (timed on the plant's simulated clock, so it is
  deterministic and a paused world does not trip it).
- `PtyServer(firmware, link_path)`: a pseudo-terminal in raw mode symlinked at link_path, with
  `fileno()` and `service(timeout_s)` for a select-based single-threaded loop. The server keeps its own
  slave descriptor open, so a driver closing and reopening the port never makes the master read EIO.

Standalone (`python -m gentlegrasp.sim.softhand_emulator --pty-link PATH`) it steps the plant at 1 kHz
in real time and services the pty between steps.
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
from collections.abc import Callable
from dataclasses import dataclass

from gentlegrasp import qbproto as qb
from gentlegrasp.plant import NoObject, ScriptedObject, SoftHandPlant
from gentlegrasp.qbproto import Cmd, Frame

log = logging.getLogger("gentlegrasp.softhand_emulator")

INFO_TEXT = (
    "SoftHand firmware emulator (gentlegrasp)\r\n"
    "Protocol: qbrobotics legacy, 2000000 baud\r\n"
    "Device ID: {id}\r\n"
    "Motors: 1 (position control), encoders: 3\r\n"
    "Position limits: 0 .. {max}\r\n"
    "Current limit: {limit} mA\r\n"
)


@dataclass
class SetInputsRecord:
    """One SET_INPUTS as the firmware saw it, with the last measurement it had sent before (for tests)."""

    sim_time_s: float
    reference: int  # as requested (before clipping)
    last_sent_position: int | None
    last_sent_current_ma: int | None


class Firmware:
    """The device side of the protocol over a SoftHandPlant. Pure: bytes in, bytes out."""

    def __init__(
        self,
        plant: SoftHandPlant,
        device_id: int = qb.DEFAULT_ID,
        record: Callable[[SetInputsRecord], None] | None = None,
    ) -> None:
        if not 1 <= device_id <= 255:
            raise ValueError(f"device id {device_id} outside 1..255")
        self.plant = plant
        self.device_id = device_id
        self.parser = qb.FrameParser()
        self.record = record
        self.max_ticks = int(getattr(plant.params, "max_ticks", qb.MAX_TICKS))
        self.watchdog_s = 0.0
        self._last_rx_s = plant.time_s
        self.frames = 0
        self.other_id = 0  # frames for another device, ignored
        self.unknown = 0  # commands this emulator does not implement (ignored, like the firmware)
        self.malformed = 0  # right command, wrong payload length
        self.watchdog_trips = 0
        self._last_pos: int | None = None
        self._last_cur: int | None = None

    @property
    def bad_checksum(self) -> int:
        return self.parser.bad_checksum

    def info_text(self) -> str:
        limit = getattr(self.plant.params, "current_limit_ma", 0)
        return INFO_TEXT.format(id=self.device_id, max=self.max_ticks, limit=int(limit))

    def poll(self) -> None:
        """Watchdog check; the embedding loop calls it (service() does) after stepping the plant."""
        if self.watchdog_s > 0 and self.plant.active and self.plant.time_s - self._last_rx_s > self.watchdog_s:
            self.plant.activate(False)
            self.watchdog_trips += 1
            log.warning("watchdog: no frame for %.2f s, motor deactivated", self.plant.time_s - self._last_rx_s)

    def feed(self, data: bytes) -> bytes:
        """Process request bytes (any split, any garbage); returns the reply bytes to send, maybe b""."""
        self.poll()
        out = bytearray()
        for f in self.parser.feed(data):
            if f.device_id not in (self.device_id, qb.BROADCAST_ID):
                self.other_id += 1
                continue
            self.frames += 1
            self._last_rx_s = self.plant.time_s
            try:
                out += self._handle(f)
            except qb.ProtocolError:
                self.malformed += 1
        return bytes(out)

    def _handle(self, f: Frame) -> bytes:
        p, me = self.plant, self.device_id
        c = f.command
        if c == Cmd.PING:
            return qb.ping_reply(me)
        if c == Cmd.GET_INFO:
            return self.info_text().encode("ascii")
        if c == Cmd.ACTIVATE:
            if len(f.payload) != 1:
                raise qb.ProtocolError("ACTIVATE needs 1 byte")
            p.activate(bool(f.payload[0] & 0x01))  # the plant sets reference := position on switch-on
            return b""
        if c == Cmd.GET_ACTIVATE:
            return qb.activate_reply(me, p.active)
        if c in (Cmd.SET_INPUTS, Cmd.SET_INPUTS_ACK):
            ref, _second = qb.decode_set_inputs_request(f)
            if self.record is not None:
                self.record(SetInputsRecord(p.time_s, ref, self._last_pos, self._last_cur))
            p.set_reference(min(max(ref, 0), self.max_ticks))
            return qb.set_inputs_ack_reply(me) if c == Cmd.SET_INPUTS_ACK else b""
        if c == Cmd.GET_INPUTS:
            return qb.inputs_reply(me, int(round(p.reference)), 0)
        if c == Cmd.GET_MEASUREMENTS:
            enc = p.encoders()
            self._last_pos = enc[0]
            return qb.measurements_reply(me, enc)
        if c == Cmd.GET_CURRENTS:
            cur = p.currents_ma()
            self._last_cur = cur[0]
            return qb.currents_reply(me, cur)
        if c == Cmd.GET_CURR_AND_MEAS:
            cur, enc = p.currents_ma(), p.encoders()
            self._last_pos, self._last_cur = enc[0], cur[0]
            return qb.curr_and_meas_reply(me, cur, enc)
        if c == Cmd.SET_WATCHDOG:
            cs = qb.decode_watchdog_request(f)
            self.watchdog_s = min(cs, qb.MAX_WATCHDOG_CS) / 100.0
            return b""
        self.unknown += 1
        return b""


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
            self.firmware.poll()
            return 0
        return self.handle_readable()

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
        reply = self.firmware.feed(data)
        if reply:
            try:
                n = os.write(self._master, reply)
                self.bytes_out += n
                if n < len(reply):
                    self.dropped_replies += 1
            except BlockingIOError:
                self.dropped_replies += 1
        return len(data)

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
            server.firmware.poll()
            steps += 1
            nxt += dt
            if now - nxt > 0.05:  # fell far behind (slow contact solve): slip rather than burst
                late += 1
                nxt = now + dt
            server.service(0.0)  # never starve the serial side, even when behind
            continue
        server.service(nxt - now)
    return {"steps": steps, "late": late}


def main(argv: list[str] | None = None) -> int:
    from gentlegrasp.runtime import StopFlag, setup_logging

    ap = argparse.ArgumentParser(description="SoftHand firmware emulator on a pseudo-terminal")
    ap.add_argument("--pty-link", required=True, help="path of the symlink to the pty (the driver's --port)")
    ap.add_argument("--object", choices=OBJECTS, default="none")
    ap.add_argument("--device-id", type=int, default=qb.DEFAULT_ID)
    ap.add_argument("--rate", type=float, default=1000.0, help="plant step rate, Hz")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    setup_logging(args.log_level, "softhand_emulator")
    if args.rate <= 0:
        print("softhand_emulator: --rate must be positive", file=sys.stderr)
        return 2
    plant = SoftHandPlant(contact=make_contact(args.object))
    try:
        fw = Firmware(plant, args.device_id)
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
