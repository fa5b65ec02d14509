"""The device check before the first grasp (``python launch.py --check``), in the spirit of ``ros2 doctor``.

For each process of a profile it probes the devices that process will use, with that process's own
command line (its own argument parser, so the defaults are the ones it would run with):

* hand_driver: the serial port opens, the hand answers PING and GET_INFO (model, position range, current
  limit), the limits agree with the driver's and the controller's settings, and one measurement reads.
* tactile_sensor (--source opencv): the camera opens, gives frames at the asked size and rate, and its
  exposure and white balance read back manual.
* aruco_tracker: the RealSense (pyrealsense2, a distortion model OpenCV understands) or the calibrated
  OpenCV camera.
* executive: the robot answers on the dashboard (29999) and RTDE (30004) ports; its model, PolyScope
  version, robot mode, safety status and Remote Control.
* logger: the log directory is writable.
* the bus: LCM multicast loops back on every group of the profile's URL, with its ttl.

One line per check, with a fix hint that names the profile key to change; the exit status is 1 if any
check failed. Nothing moves: the hand is never activated nor given a reference, the robot gets only
read-only dashboard queries and the RTDE version handshake (no program, no motion).
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import socket
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl, urlsplit

from gentlegrasp.comms.bus import group_url, resolve_url
from gentlegrasp.comms.channels import GROUPS
from gentlegrasp.hand import qbproto as qb
from gentlegrasp.hand.model import HandLimits, LimitsError, resolve_limits
from gentlegrasp.system.profile import ProcessSpec, Profile, expand

ROOT = Path(__file__).resolve().parents[2]

OK, FAIL, WARN, SKIP = "OK", "FAIL", "WARN", "SKIP"
CHECK_CHANNEL = "GENTLEGRASP_DEVICE_CHECK"  # the bus check's own datagrams, on a bare LCM instance


@dataclass(frozen=True)
class Check:
    process: str
    status: str  # OK, FAIL, WARN, SKIP
    what: str
    fix: str = ""

    def line(self, width: int = 16) -> str:
        fix = f" -> fix: {self.fix}" if self.fix and self.status in (FAIL, WARN) else ""
        return f"{self.status:4s}  {self.process:{width}s} {self.what}{fix}"


# -- where a value comes from -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Where:
    """Names the profile key behind a process's option, for the fix hints."""

    profile_path: str
    spec: ProcessSpec

    def key(self, option: str) -> str:
        cmd = self.spec.cmd
        for i, arg in enumerate(cmd):
            value = None
            if arg == option and i + 1 < len(cmd):
                value = cmd[i + 1]
            elif arg.startswith(option + "="):
                value = arg.split("=", 1)[1]
            if value is not None:
                var = _single_var(value)
                if var:
                    return f"[vars] {var} in {self.profile_path} (or --set {var}=...)"
                return f"{option} in the cmd of process {self.spec.name!r} in {self.profile_path}"
        return f"{option} (add it) in the cmd of process {self.spec.name!r} in {self.profile_path}"


def _single_var(value: str) -> str | None:
    if value.startswith("{") and value.endswith("}") and value[1:-1].replace("_", "").isalnum():
        return value[1:-1]
    return None


def _load_parser(module: str) -> argparse.ArgumentParser | None:
    """The build_parser() of the process module a profile runs (procs.x), or None when it has none.

    Imported by the name the profile gives it, as the supervisor would run it."""
    if not module:
        return None
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise CheckError(f"{module}: cannot import it ({exc})") from None
    build = getattr(mod, "build_parser", None)
    return build() if build else None


def _parse(module: str, argv: list[str], extra: Callable[[argparse.ArgumentParser], None] | None = None
           ) -> argparse.Namespace:
    ap = _load_parser(module)
    if ap is None:
        ap = argparse.ArgumentParser(add_help=False)
        if extra:
            extra(ap)
        return ap.parse_known_args(argv)[0]
    try:
        return ap.parse_args(argv)
    except SystemExit:
        raise CheckError(f"{module}: its command line does not parse: {' '.join(argv)}") from None


class CheckError(ValueError):
    """A process's command line that its own parser refuses."""


# -- the hand ---------------------------------------------------------------------------------------------


def _qb_request(ser, req: bytes, expect: int | None, timeout_s: float, device_id: int) -> qb.Frame | None:
    """One request and its framed reply (expect=None: no reply), with a fresh parser."""
    ser.reset_input_buffer()
    ser.write(req)
    if expect is None:
        return None
    parser = qb.FrameParser()
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        data = ser.read(ser.in_waiting or 1)
        for f in parser.feed(data):
            if f.command == expect and f.device_id == device_id:
                return f
    return None


def _read_info(ser, device_id: int, wait_s: float) -> str:
    """The GET_INFO text: the first byte within wait_s, then until the line is quiet (qbAPI's way)."""
    ser.reset_input_buffer()
    ser.write(qb.get_info(device_id))
    out = bytearray()
    first = time.monotonic() + wait_s
    last = time.monotonic()
    while True:
        data = ser.read(ser.in_waiting or 1)
        now = time.monotonic()
        if data:
            out += data
            last = now
        elif (out and now - last >= qb.INFO_QUIET_S) or (not out and now >= first):
            break
    return qb.decode_info(bytes(out))


def check_hand(name: str, args: argparse.Namespace, where: Where) -> tuple[list[Check], HandLimits | None]:
    """Port, PING, GET_INFO, limits, one measurement. Never ACTIVATE, never SET_INPUTS."""
    import serial

    out: list[Check] = []
    port, dev = args.port, args.device_id
    port_key = where.key("--port")
    if "{" in port:
        return [Check(name, SKIP, f"port {port} is made by the run (simulated hand): nothing to check")], None
    if not os.path.exists(port):
        return [Check(name, FAIL, f"serial port {port}: no such device",
                      f"plug the hand in (ls -l /dev/serial/by-id/; docs/hardware.md has a udev rule) and set "
                      f"{port_key}")], None
    try:
        ser = serial.Serial(port, args.baud, timeout=0.01, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        why = str(exc)
        fix = ("another process has the port (a running hand_driver?); stop it" if "lock" in why.lower() or
               "busy" in why.lower() else f"check the permissions (group dialout) and {port_key}")
        return [Check(name, FAIL, f"serial port {port}: cannot open: {why}", fix)], None
    limits = None
    try:
        out.append(Check(name, OK, f"serial port {port} opens at {args.baud} baud"))
        t0 = time.monotonic()
        pong = None
        for _ in range(3):
            pong = _qb_request(ser, qb.ping(dev), qb.Cmd.PING, qb.VENDOR_REPLY_TIMEOUT_S, dev)
            if pong:
                break
        if pong is None:
            out.append(Check(name, FAIL, f"no answer to PING from device id {dev} within 3 x "
                             f"{qb.VENDOR_REPLY_TIMEOUT_S * 1e3:.0f} ms",
                             f"power the hand; check the port ({port_key}), --device-id and --baud"))
            return out, None
        try:
            serial_no = qb.decode_ping(pong)
        except qb.ProtocolError:
            serial_no = None
        sn = f", serial number {serial_no}" if serial_no is not None else ""
        out.append(Check(name, OK, f"PING answered by device id {dev} in {(time.monotonic() - t0) * 1e3:.1f} ms{sn}"))
        text = _read_info(ser, dev, args.info_timeout_ms / 1000.0)
        info = qb.parse_info(text)
        if not text:
            out.append(Check(name, WARN if args.hand_model != "auto" else FAIL,
                             f"no GET_INFO text within {args.info_timeout_ms:.0f} ms",
                             f"name the hand model (generic or softhand-pro): set {where.key('--hand-model')}"))
        elif not info.firmware:
            out.append(Check(name, WARN, "GET_INFO text not in the NMMI firmware's layout: "
                             + text.replace("\r\n", " | ")[:120]))
        else:
            out.append(Check(name, OK, f"GET_INFO: {info.summary()}"))
        try:
            limits = resolve_limits(info if text else None, args.hand_model, args.max_ticks,
                                    args.firmware_current_limit_ma)
        except LimitsError as exc:
            out.append(Check(name, FAIL, f"limits: {exc}",
                             f"set {where.key('--hand-model')} to generic or softhand-pro"))
            return out, None
        out.append(Check(name, OK, f"limits enforced: {limits.describe()}"))
        for note in limits.notes:
            key = where.key("--max-ticks") if "--max-ticks" in note else where.key("--hand-model")
            out.append(Check(name, WARN, note, f"set {key}"))
        if args.hard_current_ma > limits.firmware_current_limit_ma:
            out.append(Check(name, FAIL, f"hard current limit {args.hard_current_ma:g} mA is above the hand's "
                             f"firmware limit {limits.firmware_current_limit_ma:g} mA (the firmware would clamp first)",
                             f"lower {where.key('--hard-current-ma')}"))
        act = _qb_request(ser, qb.get_activate(dev), qb.Cmd.GET_ACTIVATE, qb.VENDOR_REPLY_TIMEOUT_S, dev)
        try:
            on = qb.decode_activate(act) if act else None
        except qb.ProtocolError:
            on = None
        cm = _qb_request(ser, qb.get_curr_and_meas(dev), qb.Cmd.GET_CURR_AND_MEAS, qb.VENDOR_REPLY_TIMEOUT_S, dev)
        try:
            meas = qb.decode_curr_and_meas(cm) if cm else None
        except qb.ProtocolError:
            meas = None
        if meas is None:
            out.append(Check(name, FAIL, "no answer to GET_CURR_AND_MEAS", "power-cycle the hand; check the cable"))
        else:
            pos, cur = meas.positions[0], meas.currents_ma[0]
            motor = {True: "on", False: "off", None: "?"}[on]
            st = OK
            fix = ""
            if not limits.min_ticks - 500 <= pos <= limits.max_ticks + 500:
                st, fix = WARN, "the encoder reads outside the closure range: check the hand's zero (qbtools)"
            elif abs(cur) > args.warn_current_ma:
                st, fix = WARN, "the motor is loaded at rest: open the hand / free the fingers before the first grasp"
            out.append(Check(name, st, f"measurement: position {pos} ticks, current {cur} mA, motor {motor}", fix))
    finally:
        ser.close()
    return out, limits


# -- cameras ----------------------------------------------------------------------------------------------


def rate_check(fps_measured: float, fps_asked: float) -> bool:
    """Frames arrive at the asked rate, within 20 % (USB cameras round their frame intervals)."""
    return fps_measured >= 0.8 * fps_asked


def check_camera(name: str, cfg, where: Where, seconds: float = 1.5, dev_option: str = "--device",
                 exposure_hint: bool = True) -> list[Check]:
    """Open as the process would, count frames for `seconds`, read the controls back."""
    from gentlegrasp.vision.camera import CameraError, OpenCVCamera, Preprocess, PreprocessConfig, is_camera_device

    dev = str(cfg.device)
    key = where.key(dev_option)
    if is_camera_device(dev) and not dev.isdigit() and not os.path.exists(dev):
        return [Check(name, FAIL, f"camera {dev}: no such device",
                      f"plug it in (v4l2-ctl --list-devices; docs/hardware.md has udev names) and set {key}")]
    if not is_camera_device(dev) and not os.path.exists(dev):
        return [Check(name, FAIL, f"camera {dev}: no such device or file", f"set {key}")]
    cam = OpenCVCamera(cfg, Preprocess(PreprocessConfig(size=None)))
    try:
        cam.start()
    except (CameraError, ValueError) as exc:
        msg = str(exc)
        if "automatic" in msg and exposure_hint:
            fix = (f"set {where.key('--exposure')} (100 us units) or --white-balance K; "
                   f"v4l2-ctl -d {dev} --list-ctrls shows the camera's controls")
        elif "reads back" in msg:
            fix = f"choose an exposure inside the camera's range (v4l2-ctl -d {dev} --list-ctrls)"
        else:
            fix = f"check the cable, that no other program uses it, and {key}"
        return [Check(name, FAIL, msg, fix)]
    out: list[Check] = []
    try:
        utimes: list[int] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            f = cam.wait(max(0.0, end - time.monotonic()))
            if f is not None:
                utimes.append(f.utime)
        shape = cam.raw_shape
        ctl = cam.controls
    finally:
        cam.stop()
    if len(utimes) < 2:
        return [Check(name, FAIL, f"camera {dev}: opened but gave {len(utimes)} frames in {seconds:g} s",
                      "check the USB bandwidth (MJPG, fewer cameras per controller) and the cable")]
    fps = (len(utimes) - 1) / max(1e-6, (utimes[-1] - utimes[0]) * 1e-6)
    h, w = shape[:2] if shape else (0, 0)
    size_ok = not (cfg.width and cfg.height) or (w, h) == (cfg.width, cfg.height)
    rate_ok = not cfg.fps or rate_check(fps, cfg.fps)
    asked = f"{cfg.width}x{cfg.height}" if cfg.width and cfg.height else "default size"
    what = f"camera {dev}: {w}x{h} at {fps:.1f} fps (asked {asked} at {cfg.fps:g} fps)"
    if size_ok and rate_ok:
        out.append(Check(name, OK, what))
    else:
        out.append(Check(name, FAIL, what, f"a size and rate the camera offers (v4l2-ctl -d {dev} --list-formats-ext): "
                         f"{where.key('--width')}, {where.key('--rate')}; or MJPG / another USB controller"))
    if ctl is not None:
        locked = ctl.exposure_locked is not False and ctl.white_balance_locked is not False
        out.append(Check(name, OK if locked or not exposure_hint else WARN, f"controls: {ctl.describe()}"))
    return out


def check_realsense(name: str, args: argparse.Namespace, where: Where) -> list[Check]:
    from gentlegrasp.vision.camera import CameraError, opencv_distortion

    try:
        import pyrealsense2 as rs
    except ImportError:
        return [Check(name, FAIL, "--source realsense needs the pyrealsense2 package, which is not installed",
                      "pip install pyrealsense2 (or use --source opencv with --calibration)")]
    pipe = rs.pipeline()
    cfg = rs.config()
    cfg.enable_stream(rs.stream.color, args.width, args.height, rs.format.bgr8, int(round(args.rate)))
    try:
        profile = pipe.start(cfg)
    except RuntimeError as exc:
        return [Check(name, FAIL, f"RealSense: cannot start the colour stream {args.width}x{args.height} at "
                      f"{args.rate:g} fps ({exc})", f"connect it to a USB 3 port; {where.key('--width')}")]
    out: list[Check] = []
    try:
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        if args.calibration:
            out.append(Check(name, OK, f"RealSense colour stream open; intrinsics from {args.calibration}"))
        else:
            try:
                opencv_distortion(str(intr.model), intr.coeffs)
                out.append(Check(name, OK, f"RealSense colour stream open; factory intrinsics ({intr.model}) usable"))
            except CameraError as exc:
                out.append(Check(name, FAIL, str(exc), f"set {where.key('--calibration')}"))
        n = 0
        for _ in range(10):
            try:
                pipe.wait_for_frames(1000)
                n += 1
            except RuntimeError:
                break
        out.append(Check(name, OK if n else FAIL, f"RealSense: {n} of 10 frames", "check the USB 3 cable"))
    finally:
        pipe.stop()
    return out


# -- the robot --------------------------------------------------------------------------------------------

DASHBOARD_PORT = 29999
RTDE_PORT = 30004
_RTDE_PROTOCOL_VERSION, _RTDE_GET_URCONTROL_VERSION = 86, 118  # 'V', 'v'


def dashboard_queries(host: str, lines: Iterable[str], timeout_s: float = 2.0, port: int = DASHBOARD_PORT
                      ) -> dict[str, str]:
    """Read-only dashboard commands and their replies (the banner under '')."""
    out: dict[str, str] = {}
    with socket.create_connection((host, port), timeout=timeout_s) as s:
        f = s.makefile("rw", newline="\n")
        out[""] = f.readline().strip()
        for line in lines:
            f.write(line + "\n")
            f.flush()
            out[line] = f.readline().strip()
        f.write("quit\n")
        f.flush()
    return out


def rtde_version(host: str, timeout_s: float = 2.0, port: int = RTDE_PORT) -> tuple[bool, tuple[int, ...]]:
    """The RTDE handshake ur_rtde starts with: protocol 2 accepted?, controller version."""
    def recv(s: socket.socket, want: int) -> bytes:
        while True:
            hdr = _recv_exact(s, 3)
            size, mtype = struct.unpack(">HB", hdr)
            body = _recv_exact(s, size - 3)
            if mtype == want:
                return body

    with socket.create_connection((host, port), timeout=timeout_s) as s:
        s.sendall(struct.pack(">HBH", 5, _RTDE_PROTOCOL_VERSION, 2))
        accepted = bool(recv(s, _RTDE_PROTOCOL_VERSION)[0])
        s.sendall(struct.pack(">HB", 3, _RTDE_GET_URCONTROL_VERSION))
        body = recv(s, _RTDE_GET_URCONTROL_VERSION)
        return accepted, struct.unpack(">IIII", body[:16])


def _recv_exact(s: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("connection closed")
        buf += chunk
    return bytes(buf)


ROBOT_QUERIES = ("PolyscopeVersion", "get robot model", "robotmode", "safetystatus", "is in remote control")


def robot_checks(name: str, replies: dict[str, str], version: tuple[int, ...] | None, where: Where) -> list[Check]:
    """Judge the dashboard's replies (pure)."""
    def value(cmd: str) -> str | None:
        r = replies.get(cmd, "")
        if not r or r.lower().startswith("could not understand") or "unknown" in r.lower()[:20]:
            return None
        return r.split(":", 1)[1].strip() if ":" in r and cmd in ("robotmode", "safetystatus") else r

    out: list[Check] = []
    poly = value("PolyscopeVersion") or "?"
    model = value("get robot model") or "?"
    major = version[0] if version else 0
    series = "e-Series" if major >= 5 else ("CB3" if major == 3 else "?")
    out.append(Check(name, OK, f"robot {model}, {poly} ({series}, controller {'.'.join(map(str, version or ()))})"))
    mode = value("robotmode")
    if mode is None:
        out.append(Check(name, WARN, "robot mode: no answer to 'robotmode'"))
    elif mode.upper() == "RUNNING":
        out.append(Check(name, OK, "robot mode RUNNING (powered, brakes released)"))
    else:
        out.append(Check(name, FAIL, f"robot mode {mode}", "power the arm on and release the brakes on the pendant "
                         "(Initialize robot); the check never does it"))
    safety = value("safetystatus")
    if safety is None:
        out.append(Check(name, WARN, "safety status: no answer to 'safetystatus'"))
    elif safety.upper() == "NORMAL":
        out.append(Check(name, OK, "safety status NORMAL"))
    else:
        out.append(Check(name, FAIL, f"safety status {safety}", "clear it on the pendant (protective stop: "
                         "unlock; emergency stop: release the button, then reset)"))
    remote = replies.get("is in remote control", "").strip().lower()
    if remote == "true":
        out.append(Check(name, OK, "Remote Control on"))
    elif remote == "false":
        st = FAIL if major >= 5 else WARN
        out.append(Check(name, st, "Remote Control off: PolyScope 5.5+ refuses ur_rtde's control interface from "
                         "another host", "enable it in Settings > System > Remote Control, then switch the pendant "
                         "to Remote Control (top right)"))
    else:
        out.append(Check(name, SKIP, f"Remote Control: not reported ({series}: local control only)"))
    return out


def check_robot(name: str, host: str, where: Where) -> list[Check]:
    key = where.key("--robot-host")
    try:
        socket.getaddrinfo(host, DASHBOARD_PORT, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        return [Check(name, FAIL, f"robot address {host!r}: {exc.strerror}", f"set {key} to the robot's IP address")]
    try:
        replies = dashboard_queries(host, ROBOT_QUERIES)
    except OSError as exc:
        return [Check(name, FAIL, f"robot {host}: no dashboard server on port {DASHBOARD_PORT} "
                      f"({exc.strerror or exc})", f"is the robot on and on this network (ping {host})? "
                      f"Is {key} its address? e-Series: Settings > Security > Services, enable the Dashboard Server")]
    out = [Check(name, OK, f"dashboard {host}:{DASHBOARD_PORT}: {replies.get('', '')}")]
    version: tuple[int, ...] | None = None
    try:
        accepted, version = rtde_version(host)
        out.append(Check(name, OK if accepted else FAIL, f"RTDE {host}:{RTDE_PORT}: protocol 2 "
                         f"{'accepted' if accepted else 'refused'}", "update PolyScope (RTDE protocol 2: 3.5+)"))
    except (OSError, struct.error) as exc:
        out.append(Check(name, FAIL, f"RTDE {host}:{RTDE_PORT}: {exc}", "e-Series: Settings > Security > Services, "
                         "enable RTDE; check no firewall blocks port 30004"))
    return out + robot_checks(name, replies, version, where)


# -- the bus, the log ---------------------------------------------------------------------------------------


def check_bus(url: str, timeout_s: float = 1.0) -> list[Check]:
    """A datagram to ourselves on every group of the URL (channels.GROUPS)."""
    import lcm

    parts = urlsplit(url)
    ttl = dict(parse_qsl(parts.query)).get("ttl", "0") if parts.scheme == "udpm" else "-"
    scope = {"0": "this host only", "-": "in-process"}.get(ttl, "the LAN: let UDP through the firewall")
    out: list[Check] = []
    bad = []
    for g in GROUPS:
        u = group_url(url, g)
        try:
            lc = lcm.LCM(u)
        except (RuntimeError, OSError) as exc:
            return [Check("bus", FAIL, f"LCM {u}: cannot open ({exc})",
                          "route multicast: sudo ip link set lo multicast on; sudo ip route add 224.0.0.0/4 dev lo "
                          "(one host) or a LAN route; or lcm_url in [profile]")]
        got: list[bytes] = []
        sub = lc.subscribe(CHECK_CHANNEL, lambda _c, d, got=got: got.append(d))
        token = os.urandom(8)
        lc.publish(CHECK_CHANNEL, token)
        end = time.monotonic() + timeout_s
        while token not in got and time.monotonic() < end:
            lc.handle_timeout(int(max(1, (end - time.monotonic()) * 1000)))
        lc.unsubscribe(sub)
        if token not in got:
            bad.append(u)
    if bad:
        out.append(Check("bus", FAIL, f"LCM multicast does not loop back on {', '.join(bad)}",
                         "multicast loopback/route: sudo ip link set lo multicast on; sudo ip route add 224.0.0.0/4 "
                         "dev lo; a firewall must pass UDP to these ports"))
    else:
        out.append(Check("bus", OK, f"LCM {url}: {len(GROUPS)} groups loop back (ttl={ttl}: {scope})"))
    return out


def check_log_dir(name: str, log_path: str, where_key: str) -> list[Check]:
    p = Path(log_path).parent
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not os.access(probe, os.W_OK):
        return [Check(name, FAIL, f"log directory {p}: not writable", f"choose another log path ({where_key})")]
    free = shutil.disk_usage(probe).free / 1e9
    st = OK if free > 1.0 else WARN
    return [Check(name, st, f"log directory {p}: writable, {free:.1f} GB free", "free some disk space")]


# -- the profile ------------------------------------------------------------------------------------------


def _module(argv: list[str]) -> str:
    """The module a cmd runs: 'procs.x' for ["-m", "procs.x", ...] and for ["procs/x.py", ...]."""
    if argv and argv[0] == "-m" and len(argv) > 1:
        return argv[1]
    if argv and argv[0].endswith(".py"):
        path = Path(argv[0]) if Path(argv[0]).is_absolute() else ROOT / argv[0]
        try:
            return ".".join(path.resolve().relative_to(ROOT).with_suffix("").parts)
        except ValueError:
            return ""
    return ""


def _kind(argv: list[str]) -> str:
    """What the cmd runs, by its module's last name: 'hand_driver', 'ur_emulator', ..."""
    return _module(argv).rpartition(".")[2]


def _args(argv: list[str]) -> list[str]:
    """The arguments after the script or the module."""
    return argv[2:] if argv and argv[0] == "-m" else argv[1:]


def _controller_ref_max(profile: Profile, variables: dict[str, str]) -> tuple[float, str, Where] | None:
    """The grasp controller's reference ceiling (--ref-max, else --close-target, else its default)."""
    from gentlegrasp.grasp.control import ControllerConfig

    for spec in profile.processes:
        argv = [expand(a, variables) for a in spec.cmd]
        if _kind(argv) == "grasp_controller":
            ap = argparse.ArgumentParser(add_help=False)
            ap.add_argument("--ref-max", type=float, default=ControllerConfig().ref_max)
            ap.add_argument("--close-target", type=float, default=None)
            ns = ap.parse_known_args(_args(argv))[0]
            return max(ns.ref_max, ns.close_target or 0.0), spec.name, Where(profile.path, spec)
    return None


def run_check(profile: Profile, sets: list[str], lcm_url: str | None = None,
              out: Callable[[str], None] = print) -> int:
    """Check every device of the profile's processes; 0 when nothing failed, 1 otherwise."""
    variables = dict(profile.vars)
    unknown = []
    for kv in sets:
        k, _, v = kv.partition("=")
        if k not in variables:
            unknown.append(k)
        variables[k] = v
    log = profile.log.replace("{timestamp}", "check")
    variables.setdefault("log", log)
    checks: list[Check] = []
    names = [p.name for p in profile.processes]
    simulated_robot = any(_kind(p.cmd) == "ur_emulator" for p in profile.processes)
    width = max([len(n) for n in names] + [8]) + 1
    out(f"device check: profile {profile.name} ({profile.path}), {len(names)} processes; nothing will move")

    def emit(new: list[Check]) -> None:
        for c in new:
            checks.append(c)
            out(c.line(width))

    emit([Check("profile", WARN, f"--set {k}: no such [vars] entry in {profile.path}",
                f"one of: {', '.join(sorted(profile.vars)) or '(none)'}") for k in unknown])
    hand_limits: HandLimits | None = None
    for spec in profile.processes:
        argv = [expand(a, variables) for a in spec.cmd]
        module, kind, args = _module(argv), _kind(argv), _args(argv)
        where = Where(profile.path, spec)
        try:
            if kind == "hand_driver":
                new, lim = check_hand(spec.name, _parse(module, args), where)
                hand_limits = lim or hand_limits
                emit(new)
            elif kind == "tactile_sensor":
                emit(_check_tactile(spec.name, module, args, where))
            elif kind == "aruco_tracker":
                emit(_check_tracker(spec.name, module, args, where))
            elif kind == "executive":
                ns = _parse(module, args, lambda ap: ap.add_argument("--robot-host", default="127.0.0.1"))
                if simulated_robot:
                    emit([Check(spec.name, SKIP, f"robot {ns.robot_host}: the profile runs the UR emulator")])
                else:
                    emit(check_robot(spec.name, ns.robot_host, where))
            elif kind == "logger":
                ns = _parse(module, args)
                emit(check_log_dir(spec.name, ns.out, where.key("--out")))
        except CheckError as exc:
            emit([Check(spec.name, FAIL, str(exc), f"fix the cmd of process {spec.name!r} in {profile.path}")])
    if hand_limits is not None:
        ctl = _controller_ref_max(profile, variables)
        if ctl is not None and ctl[0] > hand_limits.max_ticks:
            emit([Check(ctl[1], FAIL, f"the controller's reference goes up to {ctl[0]:g} ticks, the hand's limit is "
                        f"{hand_limits.max_ticks}", f"set {ctl[2].key('--ref-max')} to {hand_limits.max_ticks} (the "
                        "controller's --ref-max and --close-target)")])
    emit(check_bus(resolve_url(lcm_url or profile.lcm_url)))
    failed = sum(c.status == FAIL for c in checks)
    warned = sum(c.status == WARN for c in checks)
    verdict = "fix the FAIL lines before the first grasp" if failed else "ready for the first grasp (docs/hardware.md)"
    out(f"{len(checks)} checks: {failed} failed, {warned} warnings; {verdict}")
    return 1 if failed else 0


def _check_tactile(name: str, module: str, args: list[str], where: Where) -> list[Check]:
    from gentlegrasp.vision.camera import OpenCVConfig

    ns = _parse(module, args)
    if ns.source != "opencv":
        return [Check(name, SKIP, f"{ns.source} camera: nothing to check")]
    try:
        cfg = OpenCVConfig(device=ns.device, width=ns.width, height=ns.height, fps=ns.rate, exposure=ns.exposure,
                           white_balance=ns.white_balance, require_locked=True, mjpg=not ns.no_mjpg,
                           discard=max(0, ns.discard)).validate()
    except ValueError as exc:
        return [Check(name, FAIL, f"camera settings: {exc}", f"set {where.key('--exposure')}")]
    return check_camera(name, cfg, where)


def _check_tracker(name: str, module: str, args: list[str], where: Where) -> list[Check]:
    from gentlegrasp.vision.calibration import load_calibration
    from gentlegrasp.vision.camera import OpenCVConfig

    ns = _parse(module, args)
    out: list[Check] = []
    if ns.source == "sim":
        return [Check(name, SKIP, "simulated camera: nothing to check")]
    if ns.calibration:
        try:
            load_calibration(ns.calibration)
            out.append(Check(name, OK, f"calibration {ns.calibration} loads"))
        except (OSError, ValueError) as exc:
            return [Check(name, FAIL, f"calibration: {exc}", f"set {where.key('--calibration')}")]
    elif ns.source == "opencv":
        return [Check(name, FAIL, "--source opencv needs --calibration FILE", f"set {where.key('--calibration')}")]
    if ns.source == "realsense":
        return out + check_realsense(name, ns, where)
    cfg = OpenCVConfig(device=ns.device, width=ns.width, height=ns.height, fps=ns.rate, mjpg=False)
    return out + check_camera(name, cfg, where, exposure_hint=False)
