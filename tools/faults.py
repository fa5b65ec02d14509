#!/usr/bin/env python3
"""Fault injection for the running (simulated) system: the primitives the fault tests and the soak use.

    python tools/faults.py kill hand_driver            # SIGKILL a process by name (pid from PROCESS_TABLE)
    python tools/faults.py estop [--release-after 2]   # engage ESTOP (and release it later)
    python tools/faults.py camera thumb frozen         # simulated TacTip fault: none|frozen|dark|disconnected
    python tools/faults.py garbage --count 10000       # random bytes on every channel of the table
    python tools/faults.py dashboard "sim protective stop"   # a UR emulator dashboard command
    python tools/faults.py profile out.toml --trials 3 --stop-when ""   # a derived launch profile

Run it on the system's bus (tools/netns.sh, same LCM_DEFAULT_URL). Nothing here knows about pytest:
tests/faultlib.py and tools/soak.py build on it.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import socket
import sys
import time
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus, now_utime

ROOT = Path(__file__).resolve().parent.parent

SIM_PROFILE = ROOT / "profiles" / "sim.toml"
CAMERA_FAULT_EVENT = "camera_fault"  # procs/tactile_sensor.py's run-time fault request (SIM_EVENT kind)


# -- derived profiles ---------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


def dump_profile(data: dict[str, Any]) -> str:
    """TOML text of a profile dict as tomllib reads it ([profile], [vars], [defaults], [[process]])."""
    out: list[str] = []
    for section in ("profile", "vars", "defaults"):
        if section in data:
            out.append(f"[{section}]")
            out += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data[section].items()]
            out.append("")
    for p in data.get("process", []):
        out.append("[[process]]")
        out += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in p.items()]
        out.append("")
    return "\n".join(out)


def set_option(cmd: list[str], flag: str, value: str | None) -> list[str]:
    """cmd with `flag value` set (replaced if present, appended if not); "" sets a switch, None removes it.

    Handles both `--flag value` and `--flag=value` forms."""
    out: list[str] = []
    i = 0
    while i < len(cmd):
        a = cmd[i]
        if a == flag:  # with its value, unless it is a switch (the next word is another option)
            i += 1 if i + 1 >= len(cmd) or cmd[i + 1].startswith("--") else 2
            continue
        if a.startswith(flag + "="):
            i += 1
            continue
        out.append(a)
        i += 1
    if value == "":
        out.append(flag)  # a switch (store_true)
    elif value is not None:
        out += [f"{flag}={value}"] if value.startswith("-") else [flag, value]
    return out


def derive_profile(
    out: str | Path,
    base: str | Path = SIM_PROFILE,
    *,
    name: str | None = None,
    stop_when: str | None = None,
    options: dict[str, dict[str, str | None]] | None = None,
    fields: dict[str, dict[str, Any]] | None = None,
    drop: Iterable[str] = (),
    profile_fields: dict[str, Any] | None = None,
) -> Path:
    """Write a copy of a launch profile with changes, so fault runs test the real profile, not a copy.

    options: {process: {"--flag": "value" or None}} command-line changes; fields: {process: {field: value}}
    profile field changes (restart, max_restarts, ...); drop: processes left out (and from every `after`).
    Returns the path."""
    data = tomllib.loads(Path(base).read_text())
    head = data.setdefault("profile", {})
    if name:
        head["name"] = name
    if stop_when is not None:
        head["stop_when"] = stop_when
    head.update(profile_fields or {})
    procs = [p for p in data["process"] if p["name"] not in set(drop)]
    by_name = {p["name"]: p for p in procs}
    for p in procs:  # a process left out is no longer waited for
        if "after" in p:
            p["after"] = [a for a in p["after"] if a in by_name]
    for pname, opts in (options or {}).items():
        p = by_name[pname]  # KeyError: a misspelt process name is a bug in the caller
        for flag, value in opts.items():
            p["cmd"] = set_option(list(p["cmd"]), flag, value)
    for pname, fl in (fields or {}).items():
        by_name[pname].update(fl)
    data["process"] = procs
    path = Path(out)
    path.write_text(dump_profile(data))
    return path


# -- injections on the bus --------------------------------------------------------------------------
def estop_msg(engaged: bool, source: str = "faults", reason: str = "fault injection") -> msgs.estop_t:
    m = msgs.estop_t()
    m.utime, m.engaged, m.source, m.reason = now_utime(), engaged, source, reason
    return m


def publish_estop(bus: Bus, engaged: bool, reason: str = "fault injection", repeat: int = 1) -> int:
    """Publish ESTOP (engaged or released); returns the utime of the first message."""
    m = estop_msg(engaged, reason=reason)
    for _ in range(max(1, repeat)):
        bus.publish(channels.ESTOP, m)
    return m.utime


def camera_fault(bus: Bus, finger: str, mode: str) -> None:
    """Ask the simulated TacTip source of finger (or 'all') for a camera fault: none|frozen|dark|disconnected."""
    m = msgs.sim_event_t()
    m.utime, m.kind, m.object_id, m.detail = now_utime(), CAMERA_FAULT_EVENT, -1, f"{finger} {mode}"
    bus.publish(channels.SIM_EVENT, m)


def garbage(
    bus: Bus, count: int, chans: Iterable[str] | None = None, seed: int = 0, max_len: int = 300,
    exclude: Iterable[str] = (), pool: int = 64,
) -> dict[str, int]:
    """Publish `count` undecodable messages on each channel, round-robin over the channels, as fast as
    possible: random bytes, the right length with a wrong fingerprint, or a valid message cut short, in
    turn (from a pool of `pool` payloads per channel, made up front so the burst is a burst).
    Returns the number sent per channel."""
    rng = random.Random(seed)
    names = [c for c in (chans or channels.CHANNELS) if c not in set(exclude)]
    payloads: dict[str, list[bytes]] = {}
    for c in names:
        good = channels.CHANNELS[c].type().encode() if c in channels.CHANNELS else b""
        out = []
        for k in range(pool):
            kind = k % 3
            if kind == 0 or not good:
                out.append(rng.randbytes(rng.randrange(0, max_len)))
            elif kind == 1:
                out.append(bytes(b ^ 0xFF for b in good[:8]) + good[8:])
            else:
                out.append(good[: rng.randrange(0, max(1, len(good) - 1))])
        payloads[c] = out
    publish = bus.publish_raw
    for i in range(count):
        k = i % pool
        for c in names:
            publish(c, payloads[c][k])
    return dict.fromkeys(names, count)


# -- the UR emulator's dashboard -----------------------------------------------------------------
def dashboard(cmd: str, host: str = "127.0.0.1", port: int = 29999, timeout_s: float = 5.0) -> str:
    """One dashboard command (e.g. 'sim protective stop'); returns the reply line."""
    with socket.create_connection((host, port), timeout=timeout_s) as s:
        f = s.makefile("rwb")
        f.readline()  # banner
        f.write(cmd.encode() + b"\n")
        f.flush()
        return f.readline().decode(errors="replace").strip()


# -- processes ---------------------------------------------------------------------------------------
class TableWatch:
    """The supervisor's newest PROCESS_TABLE (bus callbacks; call bus.handle / start_thread)."""

    def __init__(self, bus: Bus) -> None:
        self.table: dict[str, msgs.process_info_t] = {}
        self.utime = 0
        bus.subscribe(channels.PROCESS_TABLE, msgs.process_table_t, self._on)

    def _on(self, msg: msgs.process_table_t, _c: str, _t: int) -> None:
        self.table = {p.name: p for p in msg.processes}
        self.utime = msg.utime

    def pid(self, name: str) -> int:
        p = self.table.get(name)
        return p.pid if p is not None else 0


def on_bus(pid: int, url: str) -> bool:
    """True if pid runs with LCM_DEFAULT_URL = url (the supervisor gives every child its bus URL): a pid
    read from a process table may have been reused by an unrelated process since; never signal that."""
    try:
        with open(f"/proc/{pid}/environ", "rb") as f:
            return f"LCM_DEFAULT_URL={url}".encode() in f.read().split(b"\0")
    except OSError:
        return False


def kill(pid: int, sig: int = signal.SIGKILL) -> bool:
    try:
        os.kill(pid, sig)
        return True
    except ProcessLookupError:
        return False


# -- command line -----------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lcm-url", default=None)
    sub = ap.add_subparsers(dest="what", required=True)
    k = sub.add_parser("kill", help="SIGKILL a supervised process by name")
    k.add_argument("name")
    k.add_argument("--signal", default="KILL")
    e = sub.add_parser("estop", help="engage ESTOP")
    e.add_argument("--release-after", type=float, default=None, help="release after S seconds")
    e.add_argument("--release", action="store_true", help="release instead of engaging")
    c = sub.add_parser("camera", help="simulated TacTip camera fault")
    c.add_argument("finger", choices=(*channels.FINGERS, "all"))
    c.add_argument("mode", choices=("none", "frozen", "dark", "disconnected"))
    g = sub.add_parser("garbage", help="undecodable messages on every channel")
    g.add_argument("--count", type=int, default=10000)
    g.add_argument("--channel", action="append", default=None)
    g.add_argument("--seed", type=int, default=0)
    d = sub.add_parser("dashboard", help="a UR emulator dashboard command")
    d.add_argument("command")
    d.add_argument("--host", default="127.0.0.1")
    p = sub.add_parser("profile", help="write a derived launch profile")
    p.add_argument("out")
    p.add_argument("--base", default=str(SIM_PROFILE))
    p.add_argument("--trials", type=int, default=None, help="executive --trials")
    p.add_argument("--stop-when", default=None)
    a = ap.parse_args(argv)
    if a.what == "dashboard":
        print(dashboard(a.command, a.host))
        return 0
    if a.what == "profile":
        opts = {"executive": {"--trials": str(a.trials)}} if a.trials else None
        print(derive_profile(a.out, a.base, stop_when=a.stop_when, options=opts))
        return 0
    bus = Bus(a.lcm_url, name="faults")
    if a.what == "kill":
        tw = TableWatch(bus)
        end = time.monotonic() + 3.0
        while not tw.table and time.monotonic() < end:
            bus.handle(0.1)
        pid = tw.pid(a.name)
        if not pid or not on_bus(pid, bus.url):
            print(f"faults: no running process {a.name!r} on {bus.url} in PROCESS_TABLE", file=sys.stderr)
            return 1
        kill(pid, getattr(signal, "SIG" + a.signal.upper().removeprefix("SIG")))
        print(f"killed {a.name} (pid {pid})")
    elif a.what == "estop":
        print(f"ESTOP {'released' if a.release else 'engaged'} at utime {publish_estop(bus, not a.release)}")
        if a.release_after is not None and not a.release:
            time.sleep(a.release_after)
            publish_estop(bus, False)
            print("ESTOP released")
    elif a.what == "camera":
        camera_fault(bus, a.finger, a.mode)
    elif a.what == "garbage":
        sent = garbage(bus, a.count, a.channel, a.seed)
        print(f"sent {sum(sent.values())} undecodable messages on {len(sent)} channels")
    return 0


if __name__ == "__main__":
    sys.exit(main())
