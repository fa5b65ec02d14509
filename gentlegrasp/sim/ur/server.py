"""The controller's TCP servers on one selector: dashboard 29999, RTDE 30004 (several clients at once),
script 30003 (ur_rtde uploads its program there and never reads), and the control-cycle loop."""

from __future__ import annotations

import ipaddress
import logging
import re
import selectors
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

from gentlegrasp.comms import clock
from gentlegrasp.node.runtime import StopFlag
from gentlegrasp.sim.ur.controller import Controller
from gentlegrasp.sim.ur.dashboard import Dashboard
from gentlegrasp.sim.ur.rtde import (
    FMT,
    INPUT_TYPES,
    OUTPUT_TYPES,
    RTDE_CONTROL_PACKAGE_PAUSE,
    RTDE_CONTROL_PACKAGE_SETUP_INPUTS,
    RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS,
    RTDE_CONTROL_PACKAGE_START,
    RTDE_DATA_PACKAGE,
    RTDE_GET_URCONTROL_VERSION,
    RTDE_PROTOCOL_VERSION,
    RTDE_TEXT_MESSAGE,
    frame,
)

log = logging.getLogger("ur_emulator")


def check_bind_address(host: str, allow_non_loopback: bool = False) -> str:
    """Refuse anything but a 127.x.x.x address unless explicitly allowed (never 0.0.0.0 by default)."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"--host must be an IPv4 address such as 127.0.0.2, got {host!r}") from None
    if not ip.is_loopback and not allow_non_loopback:
        raise ValueError(
            f"refusing to bind {host}: the emulator binds loopback addresses (127.x.x.x) only; "
            "pass --allow-non-loopback to serve a real network on purpose"
        )
    return host



class Conn:
    """One accepted TCP connection with buffered non-blocking output."""

    def __init__(self, sock: socket.socket, server: Server) -> None:
        self.sock = sock
        self.server = server
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.closed = False
        sock.setblocking(False)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass

    def send(self, data: bytes) -> None:
        if self.closed:
            return
        self.outbuf += data
        self.flush()

    def flush(self) -> None:
        while self.outbuf and not self.closed:
            try:
                n = self.sock.send(self.outbuf)
            except BlockingIOError:
                break
            except OSError:
                self.close()
                return
            del self.outbuf[:n]
        self.server.want_write(self, bool(self.outbuf))

    def on_data(self, data: bytes) -> None:
        self.inbuf += data

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.server.drop(self)
            try:
                self.sock.close()
            except OSError:
                pass


class OutputPacker:
    """One client's output recipe as a data package's body: the recipe id, then each field at its
    width. The fields that never change are laid into a template once; a cycle fills in the rest."""

    def __init__(self, ctl: Controller, names: list[str], types: list[str]) -> None:
        self.struct = struct.Struct(">B" + "".join(FMT[t] for t in types))
        self.template: list[Any] = [1]  # the recipe id (one recipe a connection)
        self.dynamic: list[tuple[int, int, Callable[[dict[str, Any]], Any]]] = []  # start, width, getter
        for name, t in zip(names, types, strict=True):
            width = int(FMT[t][:-1] or 1)
            value = ctl.static_output(name)
            if value is None:
                self.dynamic.append((len(self.template), width, ctl.value_getter(name)))
                self.template.extend([0] * width)
            else:
                self.template.extend(value if width > 1 else [value])

    def pack(self, snap: dict[str, Any]) -> bytes:
        vals = self.template.copy()
        for i, width, get in self.dynamic:
            if width == 1:
                vals[i] = get(snap)
            else:
                vals[i:i + width] = get(snap)
        return self.struct.pack(*vals)


class RTDEConn(Conn):
    MAX_BACKLOG = 256 * 1024  # a client that stops reading loses data packages, never framing

    def __init__(self, sock: socket.socket, server: Server) -> None:
        super().__init__(sock, server)
        self.inputs: list[tuple[list[str], struct.Struct]] = []
        self.out_names: list[str] = []
        self.out: OutputPacker | None = None
        self.period = server.ctl.dt
        self.started = False
        self.next_send = 0.0
        self.sent = 0
        self.dropped = 0
        self.bad_inputs = 0

    def _reply(self, mtype: int, payload: bytes = b"") -> None:
        self.send(frame(mtype, payload))

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        while len(self.inbuf) >= 3:
            size, mtype = struct.unpack_from(">HB", self.inbuf)
            if size < 3:
                log.warning("RTDE: bad package size %d; closing the connection", size)
                self.close()
                return
            if len(self.inbuf) < size:
                return
            payload = bytes(self.inbuf[3:size])
            del self.inbuf[:size]
            self.handle(mtype, payload)

    def handle(self, mtype: int, payload: bytes) -> None:
        ctl = self.server.ctl
        if mtype == RTDE_PROTOCOL_VERSION:
            self._reply(mtype, struct.pack(">B", 1))
        elif mtype == RTDE_GET_URCONTROL_VERSION:
            self._reply(mtype, struct.pack(">IIII", *ctl.model.version))
        elif mtype == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            freq = struct.unpack_from(">d", payload)[0] if len(payload) >= 8 else 125.0
            names = [n.strip() for n in payload[8:].decode("ascii", "replace").split(",") if n.strip()]
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            missing = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            if missing:
                log.warning("RTDE: output variables not emulated: %s", ", ".join(missing))
            else:
                self.out_names = names
                self.out = OutputPacker(ctl, names, types)
                self.period = max(ctl.dt, 1.0 / max(1.0, freq))  # at most one packet a cycle
            self._reply(mtype, struct.pack(">B", 0 if missing else 1) + ",".join(types).encode())
        elif mtype == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]
            types = [INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            if "NOT_FOUND" in types:
                log.warning("RTDE: input variables not emulated: %s",
                            ", ".join(n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"))
                self._reply(mtype, struct.pack(">B", 0) + ",".join(types).encode())
                return
            self.inputs.append((names, struct.Struct(">" + "".join(FMT[t] for t in types))))
            self._reply(mtype, struct.pack(">B", len(self.inputs)) + ",".join(types).encode())
        elif mtype == RTDE_CONTROL_PACKAGE_START:
            ok = self.out is not None or not self.out_names
            self.started = True
            self.next_send = time.monotonic()
            self._reply(mtype, struct.pack(">B", int(ok)))
        elif mtype == RTDE_CONTROL_PACKAGE_PAUSE:
            self.started = False
            self._reply(mtype, struct.pack(">B", 1))
        elif mtype == RTDE_DATA_PACKAGE:
            self.on_input(payload)
        elif mtype == RTDE_TEXT_MESSAGE:
            log.info("RTDE text message from client: %r", payload[:200])
        else:
            log.warning("RTDE: unknown package type %d ignored", mtype)

    def on_input(self, payload: bytes) -> None:
        if not payload:
            return
        rid = payload[0]
        if rid < 1 or rid > len(self.inputs):
            self.bad_inputs += 1
            log.warning("RTDE: input package for unknown recipe %d ignored", rid)
            return
        names, st = self.inputs[rid - 1]
        if len(payload) - 1 != st.size:
            self.bad_inputs += 1
            log.warning("RTDE: input package for recipe %d has %d bytes, expected %d; ignored",
                        rid, len(payload) - 1, st.size)
            return
        flat = st.unpack_from(payload, 1)
        values: dict[str, Any] = {}
        k = 0
        for n in names:
            width = {"VECTOR6D": 6, "VECTOR3D": 3}.get(INPUT_TYPES[n], 1)
            values[n] = flat[k] if width == 1 else flat[k:k + width]
            k += width
        self.server.ctl.regs.apply_inputs(values, time.monotonic())

    def maybe_stream(self, now: float, snap_fn: Callable[[], dict[str, Any]]) -> None:
        if not self.started or self.out is None or now < self.next_send:
            return
        self.next_send += self.period
        if now - self.next_send > 10 * self.period:  # fell far behind: do not burst
            self.next_send = now + self.period
        if len(self.outbuf) > self.MAX_BACKLOG:
            self.dropped += 1
            return
        self.send(frame(RTDE_DATA_PACKAGE, self.out.pack(snap_fn())))
        self.sent += 1


class DashboardConn(Conn):
    def __init__(self, sock: socket.socket, server: Server) -> None:
        super().__init__(sock, server)
        self.send(b"Connected: Universal Robots Dashboard Server\n")

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        while b"\n" in self.inbuf:
            line, _, rest = bytes(self.inbuf).partition(b"\n")
            self.inbuf = bytearray(rest)
            cmd = line.decode("utf-8", "replace").strip()
            if not cmd:
                continue
            reply = self.server.dashboard.reply(cmd)
            self.send((reply + "\n").encode())
            if cmd.lower() == "quit":
                self.close()
                return


class ScriptConn(Conn):
    """Port 30003: collects uploaded programs (ur_rtde never reads from this socket)."""

    MAX = 2 * 1024 * 1024

    def on_data(self, data: bytes) -> None:
        self.inbuf += data
        if len(self.inbuf) > self.MAX:
            log.warning("script port: %d bytes without a complete program; discarded", len(self.inbuf))
            self.inbuf.clear()
            return
        text = self.inbuf.decode("utf-8", "replace")
        stripped = text.rstrip()
        if re.match(r"\s*def\s+\w+\s*\(\s*\)\s*:", text) and re.search(r"(^|\n)end$", stripped):
            self.inbuf.clear()
            self.server.ctl.on_program(text)
        elif not re.match(r"\s*def\s", text) and text.endswith("\n"):
            self.inbuf.clear()  # a single script line (secondary program)
            log.info("script port: ignoring a one-line script: %r", text.strip()[:120])


class Server:
    """All listening sockets and connections on one selector, plus the controller's cycle."""

    def __init__(self, args: Any, ctl: Controller, bus: Any = None) -> None:
        self.args = args
        self.ctl = ctl
        self.dashboard = Dashboard(ctl)
        self.bus = bus
        # select(2), not epoll: its timeout is to the microsecond (epoll's to the millisecond), so the wait
        # for the next tick needs no second, finer sleep; the emulator has a handful of sockets
        self.sel = selectors.SelectSelector()
        self.conns: list[Conn] = []
        self.listeners: dict[socket.socket, type[Conn]] = {}
        for port, cls in ((args.dashboard_port, DashboardConn), (args.rtde_port, RTDEConn),
                          (args.script_port, ScriptConn)):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((args.host, port))
            s.listen(8)
            s.setblocking(False)
            self.listeners[s] = cls
            self.sel.register(s, selectors.EVENT_READ, ("listen", s))
        self._snap: dict[str, Any] | None = None
        self.late_ticks = 0
        self.sim_published = 0

    # -- connection bookkeeping -------------------------------------------------------------
    def want_write(self, conn: Conn, flag: bool) -> None:
        if conn.closed:
            return
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if flag else 0)
        try:
            self.sel.modify(conn.sock, ev, ("conn", conn))
        except (KeyError, ValueError):
            pass

    def drop(self, conn: Conn) -> None:
        try:
            self.sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        if conn in self.conns:
            self.conns.remove(conn)

    def _accept(self, lsock: socket.socket) -> None:
        try:
            sock, _ = lsock.accept()
        except OSError:
            return
        conn = self.listeners[lsock].__new__(self.listeners[lsock])
        self.sel.register(sock, selectors.EVENT_READ, ("conn", conn))
        self.conns.append(conn)
        conn.__init__(sock, self)  # may send a banner, which needs the registration

    # -- main loop --------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        if self._snap is None:
            self._snap = self.ctl.snapshot()
        return self._snap

    def _io(self, timeout: float) -> None:
        for key, mask in self.sel.select(clock.wall_s(timeout)):
            tag, obj = key.data
            if tag == "listen":
                self._accept(obj)
            else:
                conn: Conn = obj
                if mask & selectors.EVENT_READ and not conn.closed:
                    try:
                        data = conn.sock.recv(65536)
                    except (BlockingIOError, InterruptedError):
                        data = None
                    except OSError:
                        data = b""
                    if data == b"":
                        conn.close()
                        continue
                    if data:
                        try:
                            conn.on_data(data)
                        except Exception:  # one bad client must not take the controller down
                            log.exception("error handling data from a client; closing it")
                            conn.close()
                            continue
                if mask & selectors.EVENT_WRITE and not conn.closed:
                    conn.flush()

    def run(self, stop: StopFlag, on_tick: Callable[[int], None]) -> None:
        next_tick = time.monotonic()
        while not stop:
            wait = next_tick - time.monotonic()
            if wait > 0:  # the cycle's one wake-up: the tick itself, unless a client's data comes first
                self._io(wait)
                continue
            if self.bus is not None:
                # ESTOP is read once a cycle (a real UR samples its E-stop input each cycle too); woken by
                # every datagram, the emulator spent its time on the whole group's ~3,000 messages/s.
                self.bus.drain(1_000_000)
            self.ctl.tick()
            self._snap = None
            now = time.monotonic()
            for c in list(self.conns):
                if isinstance(c, RTDEConn):
                    c.maybe_stream(now, self.snapshot)
            on_tick(self.ctl.ticks)
            next_tick += self.ctl.dt
            if now - next_tick > 0.05:  # stalled (machine busy): resume without a burst
                self.late_ticks += 1
                next_tick = now + self.ctl.dt

    def close(self) -> None:
        for c in list(self.conns):
            c.close()
        for s in self.listeners:
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()

