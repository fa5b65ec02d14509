#!/usr/bin/env python3
"""gentlegrasp process supervisor: runs the processes of a profile (default: the full simulated system).

    python launch.py                       # simulated handover demo
    python launch.py --profile profiles/hardware.toml
    python launch.py --list | --only a,b | --without logger | --with foxglove_bridge | --duration 30 | --log run.mcap
    python launch.py --profile profiles/sim-multihost.toml --host pi-thumb   # this host's part of a deployment
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import clock
from gentlegrasp.comms.bus import Bus, BusError
from gentlegrasp.comms.channels import HANDOVER_STATUS, SIM_EVENT
from gentlegrasp.node.runtime import handle_signals_in_thread
from gentlegrasp.system import pace
from gentlegrasp.system.profile import Profile, ProfileError, hosts, load_profile, restrict_after
from gentlegrasp.system.supervisor import Supervisor

ROOT = Path(__file__).resolve().parent

DEFAULT_PROFILE = ROOT / "profiles" / "sim.toml"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default=str(DEFAULT_PROFILE), help="TOML profile (default: profiles/sim.toml)")
    ap.add_argument("--duration", type=float, default=None, help="stop by itself after S seconds")
    ap.add_argument("--log", default=None, help="where the MCAP log goes (default from the profile)")
    ap.add_argument("--only", action="append", default=[], help="run only these processes (comma list)")
    ap.add_argument("--without", action="append", default=[], help="leave these processes out (comma list)")
    ap.add_argument("--with", dest="with_", action="append", default=[], metavar="NAMES",
                    help="also run these processes that the profile leaves off (enabled = false; comma list), "
                         "e.g. --with foxglove_bridge")
    ap.add_argument("--list", action="store_true", help="list the profile's processes and exit")
    ap.add_argument("--check", action="store_true",
                    help="check the devices of the profile's processes (nothing moves) and exit: 1 if any check failed")
    ap.add_argument("--lcm-url", default=None, help="LCM URL (default: profile, then $LCM_DEFAULT_URL)")
    ap.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="override a profile [vars] entry")
    ap.add_argument("--host", default="", metavar="NAME",
                    help="run the processes the profile places on host NAME (their `host` field; default: those "
                         "without one); the others are not started here, only waited for by their heartbeats")
    ap.add_argument("--no-colour", action="store_true")
    return ap.parse_args(argv)


def _names(values: list[str]) -> set[str]:
    return {n.strip() for v in values for n in v.split(",") if n.strip()}


class HandoverWatch:
    """Prints the executive's phases and the outcome; tells the loop when a handover has ended."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self.phase = -1
        self.final: msgs.handover_status_t | None = None
        self.done = threading.Event()

    def __call__(self, msg: msgs.handover_status_t, _ch: str, _recv: int) -> None:
        if msg.phase != self.phase:
            self.phase = msg.phase
            self.sup.say(f"handover: {msg.phase_name} {msg.detail}".rstrip())
        if msg.phase in (msgs.handover_status_t.DONE, msgs.handover_status_t.ABORTED) and not self.done.is_set():
            self.final = msg
            self.done.set()


OUTCOMES = {0: "none", 1: "success", 2: "partial success", 3: "failure"}
WAIT_REPORT_S = 3.0  # while processes start: say what the run waits for this often
SLOW_REPORT_S = 5.0  # while a process runs below its rate: say so at most this often


class Progress:
    """Says, while it happens, what the run waits for (start-up) and which processes fall behind the rate
    they are for (a busy or slow machine); keeps the worst slowdown for the outcome line."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self._next_wait = time.monotonic() + WAIT_REPORT_S
        self._next_slow = 0.0
        self._was_ready = False
        self._last_slow = ""
        self.worst = ""
        self._worst_share = 1.0

    def report(self, now: float) -> None:
        sup = self.sup
        if not self._was_ready:
            if sup.all_ready:
                self._was_ready = True
                sup.say(f"all {len(sup.procs)} processes ready")
            elif now >= self._next_wait:
                self._next_wait = now + WAIT_REPORT_S
                sup.say("waiting for " + "; ".join(sup.waiting_for()))
            return
        slow = sup.degraded()
        text = ", ".join(f"{n} {r:.0f}/{t:.0f} Hz" for n, r, t in slow)
        for _n, r, t in slow:
            if r / t < self._worst_share:
                self._worst_share, self.worst = r / t, text
        if text != self._last_slow and (now >= self._next_slow or not text):
            self._next_slow = now + SLOW_REPORT_S
            self._last_slow = text
            sup.say(f"slow (machine busy): {text}" if text else "rates back to nominal")


def rates_line(sup: Supervisor) -> str:
    """Each rate-keeping process's rate now and its lowest once ready, against its target."""
    parts = []
    rates = sup.rates()
    sensors = [n for n in rates if n.startswith("tactile_")]
    if len(sensors) > 1:  # one entry for the five fingertips: the slowest now and the lowest seen
        now_hz = min(rates[n][0] for n in sensors)
        worst_hz = min(rates[n][1] for n in sensors)
        target_hz = rates[sensors[0]][2]
        worst = f", lowest {worst_hz:.0f}" if 0 <= worst_hz < 0.995 * now_hz else ""
        parts.append(f"{len(sensors)} tactile sensors {now_hz:.0f}{worst}/{target_hz:.0f} Hz")
        rates = {n: r for n, r in rates.items() if n not in sensors}
    for name, (now_hz, worst_hz, target_hz) in rates.items():
        if "speed_permille" in sup.procs[name].counters:  # the simulated world: its speed against the clock
            worst = f", lowest {worst_hz / target_hz:.2f}" if 0 <= worst_hz < 0.995 * now_hz else ""
            what = "real time" if clock.scale == 1.0 else "its clock"
            parts.append(f"{name} {now_hz / target_hz:.2f}x {what}{worst}")
            continue
        worst = f", lowest {worst_hz:.0f}" if 0 <= worst_hz < 0.995 * now_hz else ""
        parts.append(f"{name} {now_hz:.0f}{worst}/{target_hz:.0f} Hz")
    ages = [mp.counters["processing_us"] for mp in sup.procs.values() if "processing_us" in mp.counters]
    if ages:
        parts.append(f"tactile capture-to-publish {max(ages) / 1000:.1f} ms")
    at = f" (run time, at {clock.scale:g}x real time)" if clock.scale != 1.0 else ""
    return f"rates{at}: " + ("; ".join(parts) if parts else "none reported")


def run_time_scale(profile: Profile, variables: dict[str, str], hosts_n: int) -> tuple[float, str]:
    """The run's time scale (run seconds per wall second) and what to say about it: the clock this
    launch.py inherited (started by a slowed run or test session; an inherited scale of 1 only stands
    for "auto"), else the profile's `time_scale` ("auto": probe this machine). A profile of real
    devices (`real_time = true`) runs in real time."""
    asked = pace.parse_scale(variables["time_scale"]) if "time_scale" in variables else 1.0
    if clock.scale != 1.0:  # keep the clock of the process that started this one
        inherited = clock.scale
        if profile.real_time:
            raise ValueError(f"profile {profile.name} runs real devices in real time, and this launch.py "
                             f"inherits a run clock at {inherited:g}x ({clock.ENV_SCALE})")
        explicit = variables.get("time_scale", "auto") != profile.vars.get("time_scale", "auto")  # a --set
        if explicit and asked is not None and asked != inherited:
            raise ValueError(f"this launch.py inherits a run clock at {inherited:g}x ({clock.ENV_SCALE}); "
                             f"it cannot run at {asked:g}x")
        return inherited, f"time: {inherited:g}x real time, the clock of the process that started launch.py"
    if asked is None and os.environ.get(clock.ENV_SCALE):  # the parent (a test session) chose real time
        asked = 1.0
    if asked == 1.0:
        return 1.0, ""
    if "time_scale" not in profile.vars or profile.real_time:
        raise ValueError(f"profile {profile.name} runs in real time (it has no time_scale; real devices "
                         "cannot be slowed)")
    if hosts_n > 1:
        raise ValueError("a profile spread over several hosts runs in real time: set time_scale = \"1\"")
    if asked is not None:
        return asked, f"time: {asked:g}x real time (time_scale={variables['time_scale']})"
    us = pace.measure_us()
    s = pace.choose_scale(us)
    if s == 1.0:
        return s, ""
    return s, (f"time: the simulation runs at {s:g}x real time: this machine's speed probe took {us:.0f} us, "
               f"real time needs at most {pace.REFERENCE_US:.0f} us (python -m gentlegrasp.system.pace); "
               "--set time_scale=1 forces real time")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        profile = load_profile(args.profile)
    except ProfileError as exc:
        print(f"launch: bad profile: {exc}", file=sys.stderr)
        return 2
    only, without, with_ = _names(args.only), _names(args.without), _names(args.with_)
    unknown = (only | without | with_) - {p.name for p in profile.processes}
    if unknown:
        print(f"launch: no such process in {args.profile}: {', '.join(sorted(unknown))}", file=sys.stderr)
        return 2
    profile.processes = [
        p for p in profile.processes
        if (p.enabled or p.name in with_) and (not only or p.name in only) and p.name not in without
    ]
    restrict_after(profile)
    placed = hosts(profile)
    if args.host not in placed:
        names = ", ".join(h or "main (no --host)" for h in placed)
        print(f"launch: no process of {args.profile} is placed on host {args.host!r} (its hosts: {names})",
              file=sys.stderr)
        return 2
    here = [p for p in profile.processes if p.host == args.host]
    if args.list:
        for p in profile.processes:
            flags = ",".join(f for f, on in (("required", p.required), ("hand", p.hand_driver)) if on)
            after = f"after {','.join(p.after)}" if p.after else ""
            where = f"host={p.host or 'main':10s} " if len(placed) > 1 else ""
            print(f"{p.name:18s} {where}restart={p.restart:10s} {flags:14s} {after:40s} {' '.join(p.cmd)}")
        return 0
    if args.check:  # each host checks its own devices
        from gentlegrasp.system.devicecheck import run_check
        profile.processes = here
        return run_check(profile, args.set, args.lcm_url)

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = tempfile.mkdtemp(prefix=f"gentlegrasp-{stamp}-")
    log = args.log or profile.log.replace("{timestamp}", stamp)
    log_path = Path(log) if Path(log).is_absolute() else Path.cwd() / log
    log_path.parent.mkdir(parents=True, exist_ok=True)
    variables = {**profile.vars, "run_dir": run_dir, "log": str(log_path), "timestamp": stamp}
    for kv in args.set:
        k, _, v = kv.partition("=")
        variables[k] = v

    try:
        scale, scale_note = run_time_scale(profile, variables, len(placed))
    except ValueError as exc:
        print(f"launch: time_scale: {exc}", file=sys.stderr)
        return 2
    if scale != clock.scale:  # every process of the run keeps the same run time, this one too (comms/clock.py)
        clock.start(scale)

    url = args.lcm_url or profile.lcm_url or None
    try:
        bus = Bus(url, name="launch")
    except BusError as exc:
        print(f"launch: {exc}", file=sys.stderr)
        return 2
    sup = Supervisor(profile, variables, bus, colour=not args.no_colour and None, host=args.host)
    watch = HandoverWatch(sup)
    bus.subscribe(HANDOVER_STATUS, msgs.handover_status_t, watch)
    # In simulation, the ground truth says where the object really ended (for the demo's summary only;
    # launch is not a control process).
    truth: list[str] = []

    def on_truth(m: msgs.sim_event_t, _c: str, _t: int) -> None:
        # As the paper scores it (and gentlegrasp.sim.experiment.score_handover): a slip counts when the object
        # slips out of the grasp, before the hand opens over the bin.
        if m.kind in ("deposited", "dropped") or (m.kind == "slip" and watch.phase < msgs.handover_status_t.RELEASE):
            truth.append(m.kind)

    bus.subscribe(SIM_EVENT, msgs.sim_event_t, on_truth)

    stop = threading.Event()
    reason = ["duration elapsed"]

    def on_signal(signum: int) -> None:
        if stop.is_set():
            return
        reason[0] = signal.Signals(signum).name
        stop.set()

    handle_signals_in_thread({signal.SIGINT: on_signal, signal.SIGTERM: on_signal})
    elsewhere = sorted({p.host or "main" for p in profile.processes if p.host != args.host})
    sup.say(f"profile {profile.name}: {len(profile.processes)} processes, bus {bus.url}" + (
        f"; on host {args.host or 'main'}: {len(here)}, the others on {', '.join(elsewhere)}" if elsewhere else ""))
    if scale_note:
        sup.say(scale_note)
    t0 = time.monotonic()
    code = 0
    progress = Progress(sup)
    try:
        while not stop.is_set():
            sup.poll()
            progress.report(time.monotonic())
            if sup.failed_required:
                reason[0] = sup.failed_required
                code = 1
                break
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            if profile.stop_when == "handover_done" and watch.done.is_set():
                reason[0] = "handover finished"
                break
            stop.wait(0.02)
    finally:
        sup.say(f"stopping ({reason[0]})")
        sup.stop_all()
        bus.drain()
    sup.say(rates_line(sup))
    slow = "; while the machine was too slow for real time: " + progress.worst if progress.worst else ""
    scaled = f"; the simulation ran at {scale:g}x real time" if scale != 1.0 else ""
    slow += scaled
    if watch.final is not None:
        f = watch.final
        settle = f"{f.settle_time_s:.2f} s" if f.settle_time_s >= 0 else "not settled"
        failed = f.outcome == msgs.handover_status_t.OUTCOME_FAILURE
        sup.say(
            f"OUTCOME: {OUTCOMES.get(f.outcome, f.outcome)}; settle time {settle}; "
            f"peak motor current {f.peak_current_ma} mA; {f.detail}" + (slow if failed else scaled)
        )
        if truth:
            slipped = "slip" in truth
            where = "in the bin" if "deposited" in truth else ("dropped" if "dropped" in truth else "?")
            score = {"in the bin": 0.5 if slipped else 1.0, "dropped": 0.0}.get(where, 0.0)
            sup.say(f"simulation truth: object {where}{' after slipping' if slipped else ''}; "
                    f"paper's handover score {score:g}")
        if f.outcome == msgs.handover_status_t.OUTCOME_FAILURE and profile.stop_when:
            code = code or 3
    elif code:
        sup.say(f"OUTCOME: failure; {reason[0]}{slow}")
    elif profile.stop_when == "handover_done" and reason[0] not in ("SIGINT", "SIGTERM"):
        sup.say(f"OUTCOME: none; no handover finished ({reason[0]}){slow}")
    if any(p.name == "logger" for p in here):
        sup.say(f"MCAP log: {log_path}")
    for name in os.listdir(run_dir):
        try:
            os.unlink(os.path.join(run_dir, name))
        except OSError:
            pass
    try:
        os.rmdir(run_dir)
    except OSError:
        pass
    return code


if __name__ == "__main__":
    sys.exit(main())
