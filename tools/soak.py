#!/usr/bin/env python3
"""Soak: the whole simulated system for a long time, handover after handover; reports what wore out.

    tools/netns.sh python -m tools.soak --minutes 30            # repeated handovers, default profile
    tools/netns.sh python -m tools.soak --minutes 10 --kill-every 45   # plus a random SIGKILL every 45 s
    tools/netns.sh python -m tools.soak --minutes 5 --json soak.json --keep-log

Runs launch.py with a copy of the profile that keeps running (stop_when = "") and lets the executive
repeat handovers (--trials); the simulated world offers the next object after each. Meanwhile it
listens to the bus: HANDOVER_STATUS (handovers, outcomes, abort reasons), SIM_EVENT (deposited,
dropped), PROCESS_TABLE (restarts, states, RSS and CPU per process, sampled every --sample-s) and the
logger's heartbeat (dropped messages). At the end: a table per process with RSS at the start (after a
warm-up) and the end, its growth per hour (least squares), restarts; and the handover tally.
Not a test (no pass/fail): figures for docs/reliability.md. Exit code 1 only if launch.py failed.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import Bus, resolve_url
from gentlegrasp.node.runtime import heartbeat_counters
from tools import faults

ROOT = Path(__file__).resolve().parent.parent

S = msgs.handover_status_t
OUTCOMES = {S.OUTCOME_NONE: "none", S.OUTCOME_SUCCESS: "success", S.OUTCOME_PARTIAL: "partial",
            S.OUTCOME_FAILURE: "failure"}


class Soak:
    def __init__(self, bus: Bus, sample_s: float, warmup_s: float) -> None:
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self.sample_s, self.warmup_s = sample_s, warmup_s
        self.ends: list[dict] = []  # one per finished handover
        self._last: dict[tuple[int, int], int] = {}  # (executive pid proxy = restarts, trial) -> phase
        self.events: Counter = Counter()
        self.rss: dict[str, list[tuple[float, int]]] = defaultdict(list)
        self.cpu: dict[str, list[float]] = defaultdict(list)
        self.restarts: dict[str, int] = {}
        self.states: dict[str, str] = {}
        self.logger: dict[str, int] = {}
        self.kills: list[tuple[float, str]] = []
        self._next_sample = 0.0
        self.table: dict[str, msgs.process_info_t] = {}
        bus.subscribe(C.HANDOVER_STATUS, msgs.handover_status_t, self._on_status)
        bus.subscribe(C.SIM_EVENT, msgs.sim_event_t, self._on_event)
        bus.subscribe(C.PROCESS_TABLE, msgs.process_table_t, self._on_table)
        bus.subscribe(C.HEARTBEAT, msgs.heartbeat_t, self._on_hb)

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def _on_status(self, m: msgs.handover_status_t, _c: str, _t: int) -> None:
        exe = self.table.get("executive")
        key = (exe.restarts if exe else 0, m.trial)
        with self.lock:
            prev = self._last.get(key)
            self._last[key] = m.phase
            if m.phase in (S.DONE, S.ABORTED) and prev not in (S.DONE, S.ABORTED):
                self.ends.append({"t": round(self.elapsed(), 1), "trial": m.trial, "phase": m.phase_name,
                                  "outcome": OUTCOMES.get(m.outcome, str(m.outcome)), "detail": m.detail,
                                  "settle_s": round(m.settle_time_s, 2), "peak_ma": m.peak_current_ma})

    def _on_event(self, m: msgs.sim_event_t, _c: str, _t: int) -> None:
        with self.lock:
            self.events[m.kind] += 1

    def _on_table(self, m: msgs.process_table_t, _c: str, _t: int) -> None:
        now = self.elapsed()
        with self.lock:
            self.table = {p.name: p for p in m.processes}
            for p in m.processes:
                self.restarts[p.name] = p.restarts
                self.states[p.name] = p.state
            if now >= self._next_sample:
                self._next_sample = now + self.sample_s
                for p in m.processes:
                    if p.pid and p.rss_bytes:
                        self.rss[p.name].append((now, p.rss_bytes))
                        self.cpu[p.name].append(p.cpu_percent)

    def _on_hb(self, m: msgs.heartbeat_t, _c: str, _t: int) -> None:
        if m.name == "logger":
            with self.lock:
                self.logger = heartbeat_counters(m)

    # -- the report ------------------------------------------------------------------------------------
    def memory(self) -> dict[str, dict]:
        out = {}
        with self.lock:
            for name, pts in self.rss.items():
                pts = [(t, r) for t, r in pts if t >= self.warmup_s] or pts
                if len(pts) < 2:
                    continue
                ts = [t for t, _ in pts]
                rs = [r / 2**20 for _, r in pts]
                n = len(ts)
                mt, mr = sum(ts) / n, sum(rs) / n
                var = sum((t - mt) ** 2 for t in ts)
                slope = sum((t - mt) * (r - mr) for t, r in zip(ts, rs, strict=True)) / var if var else 0.0
                out[name] = {"rss_start_mb": round(rs[0], 1), "rss_end_mb": round(rs[-1], 1),
                             "rss_max_mb": round(max(rs), 1), "growth_mb_per_h": round(slope * 3600, 1),
                             "cpu_mean_pct": round(sum(self.cpu[name]) / max(1, len(self.cpu[name])), 1),
                             "restarts": self.restarts.get(name, 0), "state": self.states.get(name, "?")}
        return out

    def summary(self, minutes: float) -> dict:
        with self.lock:
            ends = list(self.ends)
            events = dict(self.events)
            logger = dict(self.logger)
            kills = list(self.kills)
        tally = Counter(e["outcome"] if e["phase"] == "done" else "aborted" for e in ends)
        reasons = Counter(e["detail"] for e in ends if e["phase"] == "aborted" or e["outcome"] != "success")
        return {
            "minutes": round(minutes, 2), "handovers": len(ends), "tally": dict(tally),
            "failure_reasons": dict(reasons.most_common(10)), "sim_events": events,
            "processes": self.memory(), "kills": kills,
            "logger": {k: logger.get(k) for k in ("received", "written", "dropped", "lost_to_errors",
                                                   "queue_peak", "unknown_dropped", "files")},
            "settle_s": [e["settle_s"] for e in ends if e["settle_s"] >= 0],
            "peak_ma": [e["peak_ma"] for e in ends],
        }


def print_report(r: dict) -> None:
    print(f"\nsoak: {r['minutes']:.1f} min, {r['handovers']} handovers: "
          + ", ".join(f"{k} {v}" for k, v in sorted(r["tally"].items())))
    if r["failure_reasons"]:
        print("  not successful: " + "; ".join(f"{v}x {k}" for k, v in r["failure_reasons"].items()))
    print("  simulation: " + ", ".join(f"{k} {v}" for k, v in sorted(r["sim_events"].items())))
    if r["peak_ma"]:
        print(f"  peak motor current per handover: max {max(r['peak_ma'])} mA; settle time: "
              + (f"median {sorted(r['settle_s'])[len(r['settle_s']) // 2]:.2f} s" if r["settle_s"] else "none"))
    if r["kills"]:
        print(f"  injected kills: {len(r['kills'])} ({', '.join(n for _t, n in r['kills'])})")
    lg = r["logger"]
    print(f"  logger: received {lg['received']}, written {lg['written']}, dropped {lg['dropped']}, "
          f"lost to errors {lg['lost_to_errors']}, queue peak {lg['queue_peak']}, files {lg['files']}")
    print(f"  {'process':18s} {'restarts':>8s} {'RSS start':>10s} {'RSS end':>8s} {'max':>7s} "
          f"{'MB/h':>7s} {'CPU %':>6s}  state")
    for name, p in sorted(r["processes"].items()):
        print(f"  {name:18s} {p['restarts']:8d} {p['rss_start_mb']:10.1f} {p['rss_end_mb']:8.1f} "
              f"{p['rss_max_mb']:7.1f} {p['growth_mb_per_h']:7.1f} {p['cpu_mean_pct']:6.1f}  {p['state']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--profile", default=str(faults.SIM_PROFILE))
    ap.add_argument("--trials", type=int, default=100000, help="executive --trials (handovers to repeat)")
    ap.add_argument("--trial-gap-s", type=float, default=3.0,
                    help="executive --trial-gap-s: after a handover the world offers the next object 2 s later "
                    "(sim_world --next-trial-s), and the arm should plan on that operator (docs/reliability.md)")
    ap.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="passed on to launch.py")
    ap.add_argument("--sample-s", type=float, default=10.0, help="RSS/CPU sampling period")
    ap.add_argument("--warmup-s", type=float, default=60.0, help="RSS growth is fitted after this")
    ap.add_argument("--kill-every", type=float, default=0.0,
                    help="SIGKILL a random process (not sim_world) every S seconds (0 = no faults)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the report as JSON here")
    ap.add_argument("--keep-log", action="store_true", help="keep the MCAP log (it grows ~15 MB/min)")
    ap.add_argument("--lcm-url", default=None)
    a = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="gentlegrasp-soak-"))
    profile = faults.derive_profile(work / "soak.toml", a.profile, name="soak", stop_when="",
                                    options={"executive": {"--trials": str(a.trials),
                                                           "--trial-gap-s": str(a.trial_gap_s)}})
    url = resolve_url(a.lcm_url)
    bus = Bus(url, name="soak")
    soak = Soak(bus, a.sample_s, a.warmup_s)
    bus.start_thread()
    log = work / "soak.mcap"
    cmd = [sys.executable, str(ROOT / "launch.py"), "--no-colour", "--profile", str(profile), "--log", str(log)]
    for kv in a.set:
        cmd += ["--set", kv]
    out_path = work / "launch.out"
    print(f"soak: {a.minutes:g} min in {work} (launch output: {out_path})", flush=True)
    with open(out_path, "w") as out:
        p = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, LCM_DEFAULT_URL=url), stdout=out,
                             stderr=subprocess.STDOUT, start_new_session=True)
        rng = random.Random(a.seed)
        end = time.monotonic() + a.minutes * 60
        next_kill = time.monotonic() + a.kill_every if a.kill_every > 0 else float("inf")
        next_print = time.monotonic() + 60
        stopped = False

        def on_signal(_s: int, _f: object) -> None:
            nonlocal stopped
            stopped = True

        signal.signal(signal.SIGINT, on_signal)
        try:
            while time.monotonic() < end and p.poll() is None and not stopped:
                time.sleep(0.5)
                now = time.monotonic()
                if now >= next_kill:
                    next_kill = now + a.kill_every
                    names = [n for n, i in soak.table.items() if i.pid and n != "sim_world"]
                    if names:
                        name = rng.choice(names)
                        pid = soak.table[name].pid
                        if faults.on_bus(pid, url):  # still that process (not a reused pid)
                            faults.kill(pid)
                            soak.kills.append((round(soak.elapsed(), 1), name))
                if now >= next_print:
                    next_print = now + 60
                    r = soak.summary(soak.elapsed() / 60)
                    print(f"soak: {r['minutes']:.1f} min, {r['handovers']} handovers {r['tally']}", flush=True)
        finally:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
    report = soak.summary(soak.elapsed() / 60)
    report["launch_exit_code"] = p.returncode
    print_report(report)
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    if a.keep_log:
        print(f"soak: log kept in {log}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if p.returncode not in (0, None) and not stopped else 0


if __name__ == "__main__":
    sys.exit(main())
