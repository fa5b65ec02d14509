"""Launch profiles: a TOML table of processes, validated with errors that name file, line and field.

A profile is the one place that says which processes make up a system and how each is run,
restarted and stopped. Pure: parsing and validation only; launch.py does the running.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RESTART_POLICIES = ("never", "on-failure", "always")


class ProfileError(ValueError):
    """A profile that cannot be used; str() names the file, the line and the field."""

    def __init__(self, path: str, line: int | None, field_name: str, message: str) -> None:
        self.path, self.line, self.field, self.message = path, line, field_name, message
        where = f"{path}:{line}" if line else path
        super().__init__(f"{where}: {field_name}: {message}")


@dataclass
class ProcessSpec:
    name: str
    cmd: list[str]
    restart: str = "on-failure"
    required: bool = False
    heartbeat: bool = True  # expects HEARTBEAT messages under its name
    heartbeat_timeout_s: float = 2.0
    restart_on_unhealthy: bool = False
    max_restarts: int = 5
    restart_window_s: float = 30.0
    backoff_initial_s: float = 0.01
    backoff_max_s: float = 1.0
    stop_timeout_s: float = 3.0
    stop_priority: int = 50  # lower stops first
    start_delay_s: float = 0.0  # wait after the previous process started
    env: dict[str, str] = field(default_factory=dict)
    enabled: bool = True
    hand_driver: bool = False  # the hand is released (GRASP_REQUEST open) before this one stops
    nice: int = 0  # scheduling niceness for the process (negative needs privilege; ignored if refused)
    rt_priority: int = 0  # SCHED_FIFO priority 1..99 (needs privilege; normal scheduling if refused)
    after: list[str] = field(default_factory=list)  # started once these are ready (their first OK heartbeat)
    ready_timeout_s: float = 60.0  # not ready this long after its first start: the run ends, naming it
    host: str = ""  # the host it runs on ("": the main host); elsewhere it is waited for by its heartbeat


@dataclass
class Profile:
    path: str
    name: str
    description: str = ""
    lcm_url: str | None = None
    log: str = "logs/{timestamp}.mcap"
    release_wait_s: float = 1.0
    release_before_priority: int = 0  # the hand is released before stopping processes at/above this
    stop_when: str = ""  # "" = run until stopped, "handover_done" = stop after one handover
    real_time: bool = False  # real hardware: wall time only, never a run clock (docs/decisions/0009)
    processes: list[ProcessSpec] = field(default_factory=list)
    vars: dict[str, str] = field(default_factory=dict)

    def process(self, name: str) -> ProcessSpec:
        for p in self.processes:
            if p.name == name:
                return p
        raise KeyError(name)


_PROFILE_KEYS = {
    "name": str, "description": str, "lcm_url": str, "log": str,
    "release_wait_s": (int, float), "stop_when": str, "release_before_priority": int, "real_time": bool,
}
_PROC_TYPES: dict[str, Any] = {
    "name": str, "cmd": list, "restart": str, "required": bool, "heartbeat": bool,
    "heartbeat_timeout_s": (int, float), "restart_on_unhealthy": bool, "max_restarts": int,
    "restart_window_s": (int, float), "backoff_initial_s": (int, float), "backoff_max_s": (int, float),
    "stop_timeout_s": (int, float), "stop_priority": int, "start_delay_s": (int, float), "env": dict,
    "enabled": bool, "hand_driver": bool, "nice": int, "rt_priority": int, "after": list,
    "ready_timeout_s": (int, float), "host": str,
}
_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]*$")


class _Locator:
    """Finds the line of a key inside the n-th [[process]] block (tomllib gives no positions)."""

    def __init__(self, text: str) -> None:
        self.lines = text.splitlines()
        self.blocks: list[int] = [i for i, ln in enumerate(self.lines) if re.match(r"\s*\[\[\s*process\s*\]\]", ln)]

    def line(self, key: str, block: int | None = None) -> int | None:
        if block is None:
            start, end = 0, (self.blocks[0] if self.blocks else len(self.lines))
        elif block >= len(self.blocks):  # inline tables (process = [{...}]): search the whole file
            start, end = 0, len(self.lines)
        else:
            start = self.blocks[block]
            end = self.blocks[block + 1] if block + 1 < len(self.blocks) else len(self.lines)
        pat = re.compile(rf"\s*{re.escape(key)}\s*=")
        for i in range(start, end):
            if pat.match(self.lines[i]):
                return i + 1
        inline = re.compile(rf"[{{,]\s*{re.escape(key)}\s*=")  # key inside an inline table
        for i in range(start, end):
            if inline.search(self.lines[i]):
                return i + 1
        return start + 1 if block is not None and block < len(self.blocks) else None


def load_profile(path: str | Path) -> Profile:
    path = str(path)
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ProfileError(path, None, "file", f"cannot read: {exc.strerror}") from None
    return parse_profile(text, path)


def parse_profile(text: str, path: str = "<profile>") -> Profile:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        line = int(m.group(1)) if m else (len(text.splitlines()) if "end of document" in str(exc) else None)
        raise ProfileError(path, line, "syntax", str(exc)) from None
    loc = _Locator(text)
    known_top = {"profile", "defaults", "process", "vars"}
    for key in data:
        if key not in known_top:
            raise ProfileError(path, loc.line(key), key, f"unknown section; expected one of {sorted(known_top)}")
    head = data.get("profile", {})
    if not isinstance(head, dict):
        raise ProfileError(path, loc.line("profile"), "profile", "must be a table")
    for k, v in head.items():
        _check(path, loc, None, f"profile.{k}", k, v, _PROFILE_KEYS)
    defaults = data.get("defaults", {})
    for section in ("defaults", "vars"):
        if not isinstance(data.get(section, {}), dict):
            raise ProfileError(path, loc.line(section), section, "must be a table")
    for k, v in defaults.items():
        _check(path, loc, None, f"defaults.{k}", k, v, _PROC_TYPES)
    prof = Profile(path=path, name=head.get("name", Path(path).stem))
    for k in ("description", "lcm_url", "log", "stop_when"):
        if k in head:
            setattr(prof, k, head[k])
    if "release_before_priority" in head:
        prof.release_before_priority = head["release_before_priority"]
    if "release_wait_s" in head:
        prof.release_wait_s = float(head["release_wait_s"])
    prof.real_time = bool(head.get("real_time", False))
    if prof.stop_when not in ("", "handover_done"):
        raise ProfileError(path, loc.line("stop_when"), "profile.stop_when", "must be '' or 'handover_done'")
    prof.vars = {str(k): str(v) for k, v in data.get("vars", {}).items()}
    procs = data.get("process", [])
    if not isinstance(procs, list) or not procs:
        raise ProfileError(path, None, "process", "a profile needs at least one [[process]] table")
    seen: set[str] = set()
    for i, raw in enumerate(procs):
        if not isinstance(raw, dict):
            raise ProfileError(path, loc.line("process", i), f"process[{i}]", "must be a table ([[process]])")
        merged = {**defaults, **raw}
        label = raw["name"] if isinstance(raw.get("name"), str) and raw["name"] not in seen else f"process[{i}]"
        for k, v in raw.items():
            _check(path, loc, i, f"{label}.{k}", k, v, _PROC_TYPES)
        name = merged.get("name")
        if not name:
            raise ProfileError(path, loc.line("name", i), f"process[{i}].name", "missing")
        if not _NAME_RE.match(name):
            raise ProfileError(path, loc.line("name", i), f"process[{i}].name", f"{name!r} is not a valid name")
        if name in seen:
            raise ProfileError(path, loc.line("name", i), f"process[{i}].name", f"duplicate process name {name!r}")
        seen.add(name)
        cmd = merged.get("cmd")
        if not cmd or not all(isinstance(c, str) for c in cmd):
            raise ProfileError(path, loc.line("cmd", i), f"{name}.cmd", "must be a non-empty list of strings")
        if merged.get("restart", "on-failure") not in RESTART_POLICIES:
            raise ProfileError(
                path, loc.line("restart", i), f"{name}.restart",
                f"{merged['restart']!r} is not one of {', '.join(RESTART_POLICIES)}",
            )
        if not 0 <= merged.get("rt_priority", 0) <= 99:
            raise ProfileError(path, loc.line("rt_priority", i), f"{name}.rt_priority", "must be 0..99")
        after = merged.get("after", [])
        if not all(isinstance(a, str) for a in after):
            raise ProfileError(path, loc.line("after", i), f"{name}.after", "must be a list of process names")
        host = merged.get("host", "")
        if host and not _NAME_RE.match(host):
            raise ProfileError(path, loc.line("host", i), f"{name}.host", f"{host!r} is not a valid host name")
        if host and not merged.get("heartbeat", True):
            raise ProfileError(path, loc.line("host", i), f"{name}.host",
                               "a process on another host is known by its heartbeats alone: it needs heartbeat = true")
        for k in ("max_restarts", "restart_window_s", "backoff_initial_s", "backoff_max_s", "stop_timeout_s",
                  "heartbeat_timeout_s", "start_delay_s", "ready_timeout_s"):
            if k in merged and merged[k] < 0:
                raise ProfileError(path, loc.line(k, i), f"{name}.{k}", "must not be negative")
        spec = ProcessSpec(name=name, cmd=list(cmd))
        for k, v in merged.items():
            if k in ("name", "cmd"):
                continue
            setattr(spec, k, {str(a): str(b) for a, b in v.items()} if k == "env" else v)
        prof.processes.append(spec)
    _check_order(path, loc, prof)
    return prof


def _check_order(path: str, loc: _Locator, prof: Profile) -> None:
    """Every `after` names a process of the profile, and the start order has no cycle."""
    names = [p.name for p in prof.processes]
    for i, p in enumerate(prof.processes):
        for dep in p.after:
            if dep not in names:
                raise ProfileError(path, loc.line("after", i), f"{p.name}.after",
                                   f"no process named {dep!r} (processes: {', '.join(names)})")
            if dep == p.name:
                raise ProfileError(path, loc.line("after", i), f"{p.name}.after", "a process cannot wait for itself")
    deps = {p.name: set(p.after) for p in prof.processes}
    done: set[str] = set()
    while len(done) < len(deps):
        free = [n for n, d in deps.items() if n not in done and d <= done]
        if not free:
            cycle = sorted(n for n in deps if n not in done)
            i = names.index(cycle[0])
            raise ProfileError(path, loc.line("after", i), f"{cycle[0]}.after",
                               f"the start order has a cycle among {', '.join(cycle)}")
        done.update(free)


def hosts(prof: Profile) -> list[str]:
    """The hosts the profile places processes on, the main host ("") first."""
    return sorted({p.host for p in prof.processes}, key=lambda h: (h != "", h))


def restrict_after(prof: Profile) -> None:
    """Drop `after` entries that name processes left out of this run (--only, --without, enabled = false)."""
    names = {p.name for p in prof.processes}
    for p in prof.processes:
        p.after = [a for a in p.after if a in names]


def _check(path: str, loc: _Locator, block: int | None, label: str, key: str, value: Any,
           types: dict[str, Any]) -> None:
    if key not in types:
        raise ProfileError(path, loc.line(key, block), label, f"unknown field; expected one of {sorted(types)}")
    want = types[key]
    ok = isinstance(value, want) and not (want in (int, (int, float)) and isinstance(value, bool))
    if not ok:
        names = "/".join(t.__name__ for t in (want if isinstance(want, tuple) else (want,)))
        raise ProfileError(path, loc.line(key, block), label, f"must be {names}, got {type(value).__name__}")


def expand(arg: str, variables: dict[str, str]) -> str:
    """Replace {var} with profile/run variables; unknown braces are left as they are."""
    def sub(m: re.Match) -> str:
        return variables.get(m.group(1), m.group(0))
    return re.sub(r"\{([a-z_][a-z0-9_]*)\}", sub, arg)
