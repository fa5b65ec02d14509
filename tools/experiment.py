#!/usr/bin/env python3
"""Run the paper's experiments in simulation and write trials.csv, summary.json and the figures.

    python tools/experiment.py exp1 --trials 5 --jobs 2 --out results/exp1          # all 43 objects, batch
    python tools/experiment.py exp2 --objects 1,9,43 --trials 2 --out /tmp/e2
    tools/netns.sh python tools/experiment.py exp2 --objects 20 --trials 1 --mode live --out /tmp/e2live

batch: gentlegrasp.sim.experiment on a simulated clock (no processes, no bus), --jobs worker processes.
live:  one `python launch.py --set object=N --set seed=S --set model=M --set controller=C` per trial and
       controller (profiles/sim.toml, the whole process system inside the private network namespace of
       tools/netns.sh), scored from its MCAP log: SIM_EVENT
       (placed / slip / deposited / dropped), HANDOVER_STATUS (phases), GRASP_STATE (mu, epsilon), HAND_STATE
       (motor current). The live system always runs a handover, so live exp1 is the grasp phase of it.

The same (object, trial seed) is the same placement in both modes (gentlegrasp.sim.experiment.world_seed).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections import Counter, defaultdict
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from gentlegrasp import ConfigError
from gentlegrasp.comms.channels import FINGERS
from gentlegrasp.node.runtime import die_with_parent
from gentlegrasp.sim import experiment as ex
from gentlegrasp.sim.model import MODELS
from gentlegrasp.sim.objects import CATEGORIES, ObjectSpec, load_objects, object_by_id
from gentlegrasp.system import pace
from gentlegrasp.system.hostinfo import cpu_model

ROOT = Path(__file__).resolve().parent.parent

CATEGORY_LABELS = {"rigid": "rigid", "household": "household", "soft": "soft", "fruit_veg": "fruit & veg",
                   "irregular": "irregular & multi"}
CATEGORY_COLOURS = {"rigid": "#4c72b0", "household": "#dd8452", "soft": "#55a868", "fruit_veg": "#c44e52",
                    "irregular": "#8172b3"}
CONTROLLER_LABELS = {"paper": "paper's controller", "slip": "slip-aware controller"}
GENTLE_MA = 350.0  # the paper's gentle-grasp current threshold (Mura et al. 2018)
CSV_FIELDS = [f.name for f in fields(ex.TrialResult) if f.name != "trace"] + ["mode"]


# ------------------------------------------------------------------------------------ batch ----
def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)  # one core per worker: OpenCV's own threads would only contend
    ex.FingerSensors(ex.TactileConfig(), 0)  # warm up (imports, the SSIM kernel) outside the trials' timing


def _run_batch_trial(job: tuple) -> ex.TrialResult:
    experiment, oid, k, seed, cfg = job
    t0, c0 = time.perf_counter(), time.process_time()
    r = ex.RUNNERS[experiment](object_by_id(oid), seed, k, cfg)
    r.wall_s, r.cpu_s = time.perf_counter() - t0, time.process_time() - c0
    return r


class Progress:
    """A one-line progress bar on stderr (a line per 10 % when stderr is not a terminal)."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label, self.done = total, label, 0
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()
        self._last_decile = -1

    def step(self, note: str = "") -> None:
        self.done += 1
        el = time.monotonic() - self.t0
        eta = el / self.done * (self.total - self.done)
        frac = self.done / self.total
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        line = f"{self.label} [{bar}] {self.done}/{self.total} {el:5.0f} s elapsed, ETA {eta:4.0f} s {note}"
        if self.tty:
            sys.stderr.write("\r" + line[:150].ljust(150))
            if self.done == self.total:
                sys.stderr.write("\n")
        elif int(frac * 10) != self._last_decile or self.done == self.total:
            self._last_decile = int(frac * 10)
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def run_batch(experiment: str, specs: list[ObjectSpec], trials: int, seed: int, jobs: int,
              cfg: ex.TrialConfig, trace_trial: int = 0, controllers: tuple[str, ...] | None = None
              ) -> list[ex.TrialResult]:
    """All trials of one experiment, for each grasp controller on the same trial seeds; the trial
    `trace_trial` of every object keeps its trace."""
    work = []
    for c in controllers or (cfg.grasp,):
        ccfg = replace(cfg, grasp=c)
        traced = replace(ccfg, trace_every=ccfg.trace_every or 5)
        work += [(experiment, s.id, k, ex.trial_seed(seed, s.id, k), traced if k == trace_trial else ccfg)
                 for s in specs for k in range(trials)]
    # longest first: fewer idle workers at the end
    bar = Progress(len(work), experiment)
    out: list[ex.TrialResult] = []
    if jobs <= 1:
        _init_worker()
        for job in work:
            r = _run_batch_trial(job)
            out.append(r)
            bar.step(f"#{r.object} {r.outcome}")
    else:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(jobs, initializer=_init_worker) as pool:
            for r in pool.imap_unordered(_run_batch_trial, work, chunksize=1):
                out.append(r)
                bar.step(f"#{r.object} {r.outcome}")
    order = {c: j for j, c in enumerate(controllers or (cfg.grasp,))}
    out.sort(key=lambda r: (order.get(r.controller, 0), r.object, r.trial))
    return out


# ------------------------------------------------------------------------------------- live ----
class LiveUnavailable(RuntimeError):
    """The live system cannot be run here (no network namespace); the message says why."""


def netns_prefix() -> list[str]:
    """[] inside the namespace already, else tools/netns.sh; LiveUnavailable if no namespace can be made."""
    if os.environ.get("GG_IN_NETNS") == "1":
        return []
    netns = ROOT / "tools" / "netns.sh"
    try:
        ok = subprocess.run([str(netns), "true"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise LiveUnavailable(f"cannot run {netns}: {exc}") from None
    if ok.returncode != 0:
        raise LiveUnavailable(f"no private network namespace ({netns} true failed: {ok.stderr.strip()[-300:]}); "
                              "live runs need one (network safety: LCM multicast must stay on this machine)")
    return [str(netns)]


def run_live_trial(spec: ObjectSpec, k: int, seed: int, experiment: str, out_dir: Path, timeout_s: float,
                   prefix: list[str], model: str, controller: str, time_scale: str = "") -> ex.TrialResult:
    """One launch.py run (one handover) of this simulation model and grasp controller, and its score from
    the MCAP log. time_scale: the run's clock (launch.py's time_scale; "": the profile's)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log = out_dir / f"obj{spec.id:02d}-t{k}-s{seed}-{model}-{controller}.mcap"
    txt = log.with_suffix(".log")
    for p in (log, txt):
        if p.exists():
            p.unlink()
    cmd = [*prefix, sys.executable, str(ROOT / "launch.py"), "--set", f"object={spec.id}", "--set", f"seed={seed}",
           "--set", f"model={model}", "--set", f"controller={controller}", "--log", str(log), "--no-colour"]
    if time_scale:
        cmd += ["--set", f"time_scale={time_scale}"]
    t0 = time.perf_counter()
    with open(txt, "w") as fh:
        try:
            proc = subprocess.run(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout_s,
                                  preexec_fn=die_with_parent)
            rc = proc.returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    wall = time.perf_counter() - t0
    if not log.exists():
        raise RuntimeError(f"launch.py wrote no log ({log}; exit {rc}); see {txt}")
    r = score_live_log(log, spec, k, seed, experiment)
    r.controller = live_controller(log)  # what ran, from the log, not what was asked for
    r.wall_s = wall
    if rc not in (0, 3):  # 3 = the handover failed (a result, not a system fault)
        r.exec_detail = f"launch exit {rc}: {r.exec_detail}"
    return r


def live_controller(path: Path) -> str:
    """Which grasp controller a live run had: the slip-aware one publishes GRASP_SLIP_STATE beside every
    GRASP_STATE, the paper's does not."""
    from gentlegrasp.logs import iter_messages

    slip = iter_messages(path, channels="GRASP_SLIP_STATE", decode=False, on_problem=lambda p: None)
    return "slip" if next(slip, None) is not None else "paper"


def read_live_log(path: Path) -> dict:
    """The channels a score needs, as arrays (time in s from the first message) and event lists."""
    from gentlegrasp.logs import iter_messages

    chans = "GRASP_STATE|HAND_STATE|SIM_EVENT|HANDOVER_STATUS|SIM_OBJECT|TACTILE_[A-Z]+"  # regex, full match
    gs: list[tuple] = []
    hs: list[tuple] = []
    events: list[tuple] = []
    phases: list[tuple] = []
    status = None
    state = None
    proc_us: list[int] = []
    obj_t: list[float] = []
    t0 = None
    for m in iter_messages(path, channels=chans, on_problem=lambda p: None):
        if m.msg is None:
            continue
        u = int(getattr(m.msg, "utime", 0)) or m.publish_time_ns // 1000
        if t0 is None:
            t0 = u
        t = (u - t0) * 1e-6
        ch = m.channel
        if ch == "GRASP_STATE":
            g = m.msg
            gs.append((t, g.mu, g.epsilon, g.current_ma, g.mode, g.stable, g.settle_time_s, g.command,
                       *g.deformation))
        elif ch == "HAND_STATE":
            hs.append((t, m.msg.current_ma[0], m.msg.position[0]))
        elif ch == "SIM_EVENT":
            events.append((t, m.msg.kind, m.msg.detail))
        elif ch == "HANDOVER_STATUS":
            st = m.msg
            if not phases or phases[-1][1] != st.phase:
                phases.append((t, st.phase, st.detail))
            status = st
        elif ch == "SIM_OBJECT":
            state = int(m.msg.state)
            obj_t.append(t)
        elif ch.startswith("TACTILE_"):
            proc_us.append(int(m.msg.processing_us))
    return dict(gs=np.array(gs, dtype=float).reshape(-1, 13), hs=np.array(hs, dtype=float).reshape(-1, 3),
                events=events, phases=phases, status=status, state=state, processing_us=proc_us,
                object_t=np.asarray(obj_t))


def live_health(d: dict, t0: float, t1: float, object_rate_hz: float = 50.0) -> str:
    """Whether the live system kept real time in [t0, t1]: the world's speed (SIM_OBJECT is due every
    1/object_rate of world time), the HAND_STATE rate (1 kHz when healthy) and the tactile readings'
    age at publication (~3-5 ms when healthy)."""
    if not (math.isfinite(t0) and math.isfinite(t1)) or t1 <= t0:
        return ""
    ot, hs = d["object_t"], d["hs"]
    speed = float(np.sum((ot >= t0) & (ot < t1))) / object_rate_hz / (t1 - t0)
    hz = float(np.sum((hs[:, 0] >= t0) & (hs[:, 0] < t1))) / (t1 - t0) if len(hs) else 0.0
    pu = np.asarray(d["processing_us"], dtype=float)
    lat = ""
    if pu.size:
        lat = f", tactile age (whole run) p50 {np.median(pu) / 1e3:.0f} ms p90 {np.percentile(pu, 90) / 1e3:.0f} ms"
    return f"world {speed:.2f}x real time, HAND_STATE {hz:.0f} Hz{lat}"


def score_live_log(path: Path, spec: ObjectSpec, k: int, seed: int, experiment: str) -> ex.TrialResult:
    """A TrialResult from one live handover log, with the batch definitions (gentlegrasp.sim.experiment)."""
    d = read_live_log(path)
    gs, hs, events, phases = d["gs"], d["hs"], d["events"], d["phases"]
    P = ex.PH
    first = {}
    for t, ph, _detail in phases:
        first.setdefault(ph, t)
    t_grasp = first.get(P.GRASP, math.nan)
    t_carry = first.get(P.CARRY, math.nan)
    t_release = first.get(P.RELEASE, math.inf)
    t_end = float(gs[-1, 0]) if len(gs) else 0.0
    t_gend = t_carry if math.isfinite(t_carry) else min(t_release, t_end)
    nan = float("nan")
    if math.isfinite(t_grasp) and len(gs):
        # PMC from HAND_STATE (the firmware's reading), the rest from GRASP_STATE
        g = ex.grasp_metrics(gs[:, 0], gs[:, 1], gs[:, 2], gs[:, 3], t_grasp, t_gend)
        m = (hs[:, 0] >= t_grasp) & (hs[:, 0] <= t_gend)
        pmc = float(np.max(hs[m, 1])) if np.any(m) else nan
        i = min(int(np.searchsorted(gs[:, 0], t_gend)), len(gs) - 1)
        defs = gs[i, 8:13]
    else:
        g = ex.grasp_metrics([], [], [], [], 0, 0)
        pmc, defs = nan, np.zeros(5)
    pmc_carry = mu_min = mu_max = nan
    if math.isfinite(t_carry) and len(hs):
        m = (hs[:, 0] >= t_carry) & (hs[:, 0] < t_release)
        if np.any(m):
            pmc_carry = float(np.max(hs[m, 1]))
        m = (gs[:, 0] >= t_carry) & (gs[:, 0] < t_release)
        if np.any(m):
            mu_min, mu_max = float(np.min(gs[m, 1])), float(np.max(gs[m, 1]))
    kinds = [e[1] for e in events]
    state = d["state"]
    if "deposited" in kinds:
        state = ex.DEPOSITED
    elif "dropped" in kinds:
        state = ex.DROPPED
    st = d["status"]
    detail = st.detail if st is not None else "no HANDOVER_STATUS in the log"
    last_phase = ex.EXEC_PHASES.get(phases[-1][1], "?") if phases else "none"
    slips = ex.slip_starts(events, t_release)
    if experiment == "exp1":
        outcome = "stable" if math.isfinite(t_carry) else "not_stable"
        score = 1.0 if outcome == "stable" else 0.0
    else:
        outcome, score = ex.score_handover(state if state is not None else -1, slips, math.isfinite(t_carry),
                                           "placed" in kinds)
    settle_ctl = float(st.settle_time_s) if st is not None and st.settle_time_s >= 0 else nan
    placed = [e[2] for e in events if e[1] == "placed"]
    return ex.TrialResult(
        experiment=experiment, object=spec.id, name=spec.name, category=spec.category, trial=k, seed=seed,
        world_seed=ex.world_seed(seed), outcome=outcome, score=score, settle_time_s=g.settle_time_s,
        controller_settle_s=settle_ctl, first_contact_s=g.first_contact_s, pmc_ma=pmc, overshoot_pct=g.overshoot_pct,
        oscillation=g.oscillation, final_mu=g.final_mu, contacts=ex.contact_string(x > 0.05 for x in defs),
        n_contacts=int(np.sum(defs > 0.05)), on_object="", slip_events=slips,
        slip_mm=_slip_mm(events), duration_s=t_end, placement=placed[0] if placed else "",
        pmc_carry_ma=pmc_carry, carry_mu_min=mu_min, carry_mu_max=mu_max, exec_phase=last_phase,
        exec_detail=detail, rendered_frames=len(d["processing_us"]),
        live_health=live_health(d, t_grasp, t_gend),
    )


def _slip_mm(events: list[tuple]) -> float:
    """The slip the world reported at deposit ("slip X mm"), nan if it did not say."""
    for _t, kind, detail in events:
        if kind == "deposited" and detail.startswith("slip"):
            try:
                return float(detail.split()[1])
            except (IndexError, ValueError):
                pass
    return float("nan")


def run_live(experiment: str, specs: list[ObjectSpec], trials: int, seed: int, out: Path,
             timeout_s: float, model: str, controllers: tuple[str, ...], time_scale: str = "") -> list[ex.TrialResult]:
    """Every trial through the whole process system, once per controller on the same trial seeds."""
    prefix = netns_prefix()
    work = [(c, s, k) for c in controllers for s in specs for k in range(trials)]
    bar = Progress(len(work), f"{experiment} live")
    res = []
    for c, s, k in work:
        r = run_live_trial(s, k, ex.trial_seed(seed, s.id, k), experiment, out / "live", timeout_s, prefix,
                           model, c, time_scale)
        res.append(r)
        bar.step(f"#{s.id} {c} {r.outcome}")
    return res


# ---------------------------------------------------------------------------------- outputs ----
def _fmt(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


def write_csv(path: Path, results: list[ex.TrialResult], mode: str) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in results:
            row = {k: _fmt(v) for k, v in r.row().items()}
            row["mode"] = mode
            w.writerow(row)


def _stats(v: list[float]) -> dict:
    v = [x for x in v if x is not None and math.isfinite(x)]
    if not v:
        return {"n": 0}
    a = np.asarray(v)
    return {"n": len(v), "mean": float(a.mean()), "median": float(np.median(a)), "min": float(a.min()),
            "max": float(a.max()), "p10": float(np.percentile(a, 10)), "p90": float(np.percentile(a, 90))}


def _settle_stats(v: list[float], n_all: int) -> dict:
    """_stats of settle times, with the share of all n_all trials in 1-3 s and the counts under 1 s and
    over 3 s (nan: not settled)."""
    fin = [x for x in v if math.isfinite(x)]
    return {**_stats(fin), "frac_within_1_3_s": sum(1.0 <= x <= 3.0 for x in fin) / n_all,
            "under_1_s": sum(x < 1.0 for x in fin), "over_3_s": sum(x > 3.0 for x in fin)}


def summarise(experiment: str, results: list[ex.TrialResult], mode: str, extra: dict) -> dict:
    by_obj: dict[int, list[ex.TrialResult]] = defaultdict(list)
    for r in results:
        by_obj[r.object].append(r)
    settle = [r.settle_time_s for r in results]
    pmc = [r.pmc_ma for r in results]
    fin_settle = [s for s in settle if math.isfinite(s)]
    n_all = max(1, len(results))
    # the same settles measured from the GRASP request: the hand's approach to first contact, then the settle
    from_request = [r.first_contact_s + r.settle_time_s for r in results]
    obj_pmc = {o: statistics.mean([r.pmc_ma for r in rs if math.isfinite(r.pmc_ma)] or [math.nan])
               for o, rs in by_obj.items()}
    fin_obj = {o: v for o, v in obj_pmc.items() if math.isfinite(v)}
    cat_pmc = {c: _stats([r.pmc_ma for r in results if r.category == c]) for c in CATEGORIES}
    s = {
        "experiment": experiment, "mode": mode, "trials": len(results), "objects": len(by_obj),
        "trials_per_object": max((len(v) for v in by_obj.values()), default=0),
        "outcomes": dict(Counter(r.outcome for r in results)),
        "settle_time_s": {**_settle_stats(settle, n_all), "settled": len(fin_settle),
                          "frac_under_3_s": sum(x <= 3.0 for x in fin_settle) / n_all},
        "settle_from_request_s": _settle_stats(from_request, n_all),
        "approach_s": _stats([r.first_contact_s for r in results]),
        "pmc_ma": {**_stats(pmc), "frac_below_350": sum(x < GENTLE_MA for x in pmc if math.isfinite(x)) / n_all,
                   "object_mean_min": min(fin_obj.values(), default=math.nan),
                   "object_mean_max": max(fin_obj.values(), default=math.nan),
                   "object_mean_spread": (max(fin_obj.values()) - min(fin_obj.values())) if fin_obj else math.nan,
                   "highest_objects": sorted(fin_obj, key=lambda o: -fin_obj[o])[:5],
                   "by_category": cat_pmc},
        "overshoot_pct": _stats([r.overshoot_pct for r in results]),
        "oscillation": {**_stats([float(r.oscillation) for r in results]),
                        "trials": sum(1 for r in results if r.oscillation > 0),
                        "most": sorted(by_obj, key=lambda o: -sum(r.oscillation for r in by_obj[o]))[:5]},
        "slip_events": int(sum(r.slip_events for r in results)),
        "per_object": {str(o): {"name": rs[0].name, "category": rs[0].category,
                                "pmc_mean_ma": obj_pmc[o], "settle_median_s": _nanmedian([r.settle_time_s for r in rs]),
                                "score": sum(r.score for r in rs), "outcomes": dict(Counter(r.outcome for r in rs))}
                       for o, rs in sorted(by_obj.items())},
        **extra,
    }
    s["slip_detection"] = detection_summary(results)
    if experiment == "exp2":
        n = len(results)
        s["score"] = {"full_pct": 100.0 * sum(r.score == 1.0 for r in results) / n if n else 0.0,
                      "with_partial_pct": 100.0 * sum(r.score > 0 for r in results) / n if n else 0.0,
                      "points_pct": 100.0 * sum(r.score for r in results) / n if n else 0.0,
                      "paper_full_pct": 80.0, "paper_with_partial_pct": 87.0}
        s["pmc_carry_ma"] = _stats([r.pmc_carry_ma for r in results])
    return s


def detection_summary(results: list[ex.TrialResult]) -> dict:
    """Incipient-slip detection over the trials, against the world's slip episodes (ground truth)."""
    lat = [float(x) for r in results for x in r.detect_ms.split(";") if x]
    events = sum(r.gt_slips for r in results)
    detected = sum(r.gt_detected for r in results)
    steady_min = sum(r.steady_s for r in results) / 60.0
    fa = sum(r.false_alarms for r in results)
    unseen = sum(r.gt_unseen for r in results)
    seen_detected = sum(r.gt_seen_detected for r in results)
    holding_min = sum(r.holding_s for r in results) / 60.0
    unconfirmed = sum(r.unconfirmed_flags for r in results)
    return {"events": events, "detected": detected, "detected_pct": 100.0 * detected / events if events else None,
            "latency_ms": _stats(lat), "within_frames": 2, "false_alarms": fa, "steady_min": steady_min,
            "false_alarms_per_min": fa / steady_min if steady_min > 0 else None,
            "unseen": unseen, "seen": events - unseen, "seen_detected": seen_detected,
            "flag_runs": sum(r.flag_runs for r in results), "unconfirmed_flags": unconfirmed,
            "holding_min": holding_min,
            "unconfirmed_per_min": unconfirmed / holding_min if holding_min > 0 else None}


def _nanmedian(v: list[float]) -> float:
    f = [x for x in v if math.isfinite(x)]
    return float(np.median(f)) if f else math.nan


def _json_clean(o):
    if isinstance(o, float):
        return None if not math.isfinite(o) else o
    if isinstance(o, dict):
        return {str(k): _json_clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_json_clean(v) for v in o]
    if isinstance(o, np.generic):
        return _json_clean(o.item())
    return o


def machine() -> dict:
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = math.nan
    return {"nproc": os.cpu_count(), "cpu": cpu_model(), "python": platform.python_version(), "load_at_end": load}


# ---------------------------------------------------------------------------------- figures ----
def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def typical_trials(results: list[ex.TrialResult]) -> dict[str, ex.TrialResult]:
    """Per category, the traced trial whose settle time is nearest the category's median (a typical response)."""
    out = {}
    for c in CATEGORIES:
        rs = [r for r in results if r.category == c and r.trace is not None]
        if not rs:
            continue
        fin = [r for r in rs if math.isfinite(r.settle_time_s)] or rs
        med = _nanmedian([r.settle_time_s for r in fin])
        out[c] = min(fin, key=lambda r: (abs(r.settle_time_s - med) if math.isfinite(med) and
                                         math.isfinite(r.settle_time_s) else 0.0, r.object))
    return out


def fig_responses(picks: list[ex.TrialResult], title: str, setpoint: float = 0.5, band: float = 0.05):
    """Control responses, one column per trial (e.g. a typical one per category): mu and each Delta_n;
    command and motor position; motor current. Time from the GRASP request."""
    plt = _mpl()
    picks = [r for r in picks if r.trace is not None]
    fig, axes = plt.subplots(3, max(1, len(picks)), figsize=(3.2 * max(1, len(picks)), 7.2), sharex="col",
                             squeeze=False)
    names = FINGERS
    for j, r in enumerate(picks):
        c = r.category
        tr = r.trace
        t = tr["t"]
        grasp = np.flatnonzero(tr["mode"] == ex.GRASP)
        t0 = float(t[grasp[0]]) if grasp.size else 0.0
        x = t - t0
        keep = x >= -0.2
        if r.experiment == "exp2":
            end = np.flatnonzero((tr["phase"] >= ex.PH.RELEASE) & keep)
            if end.size:
                keep &= t <= t[end[0]] + 0.5
        x = x[keep]
        a0, a1, a2 = axes[0, j], axes[1, j], axes[2, j]
        a0.axhspan(setpoint * (1 - band), setpoint * (1 + band), color="0.85", label="±5 % band")
        for i in range(5):
            a0.plot(x, tr[f"d{i}"][keep], lw=0.7, label=f"Δ {names[i]}")
        a0.plot(x, tr["mu"][keep], "k", lw=1.6, label="μ (mean Δ)")
        a0.set_ylim(-0.02, 1.0)
        a0.set_title(f"{CATEGORY_LABELS[c]}: #{r.object} {r.name}" + ("" if r.experiment == "exp1" else
                     f" ({r.outcome.replace('_', ' ')})"), fontsize=9)
        a1.plot(x, tr["command"][keep], "k", lw=1.2, label="controller command")
        a1.plot(x, tr["position"][keep], color="tab:blue", lw=0.9, label="motor position")
        a2.plot(x, tr["current"][keep], color="tab:red", lw=0.9, label="motor current")
        a2.axhline(GENTLE_MA, color="tab:red", ls="--", lw=0.8, label="350 mA gentle threshold")
        a2.set_ylim(0, max(400.0, float(np.max(tr["current"][keep])) * 1.1))
        if r.experiment == "exp2":
            carry = np.flatnonzero(tr["phase"][keep] == ex.PH.CARRY)
            for a in (a0, a1, a2):
                if carry.size:
                    a.axvspan(x[carry[0]], x[carry[-1]], color="tab:orange", alpha=0.12, lw=0,
                              label="carry (turning palm down)")
        fc = r.first_contact_s
        if math.isfinite(fc):
            a0.axvline(fc, color="0.4", ls=":", lw=0.8)
        a2.set_xlabel("time from GRASP request (s)")
        if j == 0:
            a0.set_ylabel("deformation Δ, μ (1 − SSIM)")
            a1.set_ylabel("hand position / command (ticks)")
            a2.set_ylabel("motor current (mA)")
        st = r.settle_time_s
        a0.text(0.98, 0.04, f"settle {st:.2f} s" if math.isfinite(st) else "not settled", ha="right",
                transform=a0.transAxes, fontsize=8)
        a2.text(0.98, 0.90, f"PMC {r.pmc_ma:.0f} mA", ha="right", transform=a2.transAxes, fontsize=8)
    if picks:
        for a in axes[:, 0]:
            a.legend(fontsize=6, loc="upper left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def fig_pmc(results: list[ex.TrialResult], title: str):
    """Average PMC per object (bars, min-max whiskers) and a box plot per category."""
    plt = _mpl()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [4, 1.2]})
    by: dict[int, list[ex.TrialResult]] = defaultdict(list)
    for r in results:
        by[r.object].append(r)
    ids = sorted(by)
    means = [np.nanmean([r.pmc_ma for r in by[o]]) for o in ids]
    lo = [m - np.nanmin([r.pmc_ma for r in by[o]]) for o, m in zip(ids, means, strict=True)]
    hi = [np.nanmax([r.pmc_ma for r in by[o]]) - m for o, m in zip(ids, means, strict=True)]
    cols = [CATEGORY_COLOURS[by[o][0].category] for o in ids]
    a0.bar(range(len(ids)), means, color=cols, yerr=[lo, hi], capsize=1.5, error_kw={"lw": 0.6})
    a0.axhline(GENTLE_MA, color="k", ls="--", lw=0.8)
    a0.text(len(ids) - 0.5, GENTLE_MA + 5, "350 mA gentle-grasp threshold", ha="right", fontsize=8)
    a0.set_xticks(range(len(ids)), [str(o) for o in ids], fontsize=7)
    a0.set_xlabel("object ID")
    a0.set_ylabel("peak motor current (mA)")
    a0.set_ylim(0, max(400.0, float(np.nanmax([r.pmc_ma for r in results] or [0])) * 1.1))
    from matplotlib.patches import Patch

    a0.legend(handles=[Patch(color=CATEGORY_COLOURS[c], label=CATEGORY_LABELS[c]) for c in CATEGORIES], fontsize=7,
              ncol=5, loc="upper left")
    cats = [c for c in CATEGORIES if any(r.category == c for r in results)]
    data = [[r.pmc_ma for r in results if r.category == c and math.isfinite(r.pmc_ma)] for c in cats]
    bp = a1.boxplot(data, patch_artist=True)
    for patch, c in zip(bp["boxes"], cats, strict=True):
        patch.set_facecolor(CATEGORY_COLOURS[c])
    a1.set_xticks(range(1, len(cats) + 1), [CATEGORY_LABELS[c] for c in cats], rotation=30, fontsize=7)
    a1.set_xlabel("category")
    a1.set_ylabel("peak motor current (mA)")
    a1.axhline(GENTLE_MA, color="k", ls="--", lw=0.8)
    a1.set_ylim(a0.get_ylim())
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def fig_settle(results: list[ex.TrialResult], title: str):
    """Settle time per object (every trial a dot, the median a bar), the paper's 1-3 s shaded."""
    plt = _mpl()
    fig, a = plt.subplots(figsize=(13, 3.6))
    by: dict[int, list[ex.TrialResult]] = defaultdict(list)
    for r in results:
        by[r.object].append(r)
    ids = sorted(by)
    a.axhspan(1.0, 3.0, color="0.88", label="paper: 1–3 s")
    for j, o in enumerate(ids):
        v = [r.settle_time_s for r in by[o]]
        f = [x for x in v if math.isfinite(x)]
        col = CATEGORY_COLOURS[by[o][0].category]
        if f:
            a.bar(j, float(np.median(f)), color=col, alpha=0.6)
            a.plot([j] * len(f), f, "k.", ms=3)
        miss = len(v) - len(f)
        if miss:
            a.text(j, 0.05, f"×{miss}", ha="center", fontsize=6, color="tab:red")
    a.set_xticks(range(len(ids)), [str(o) for o in ids], fontsize=7)
    a.set_xlabel("object ID")
    a.set_ylabel("settle time from first contact (s)")
    a.legend(fontsize=7, loc="upper left")
    a.set_title(title + "  (×n: trials not settled)", fontsize=10)
    fig.tight_layout()
    return fig


def fig_scores(results: list[ex.TrialResult], title: str):
    """Handover score per object: full successes (1 point) and partial ones (0.5), out of the trials."""
    plt = _mpl()
    fig, a = plt.subplots(figsize=(13, 3.8))
    by: dict[int, list[ex.TrialResult]] = defaultdict(list)
    for r in results:
        by[r.object].append(r)
    ids = sorted(by)
    full = [sum(r.score == 1.0 for r in by[o]) for o in ids]
    part = [0.5 * sum(r.score == 0.5 for r in by[o]) for o in ids]
    cols = [CATEGORY_COLOURS[by[o][0].category] for o in ids]
    x = np.arange(len(ids))
    a.bar(x, full, color=cols, label="success (1 point each)")
    a.bar(x, part, bottom=full, color=cols, alpha=0.4, hatch="//", label="partial: slipped, still in the bin (0.5)")
    n = max((len(v) for v in by.values()), default=1)
    a.set_ylim(0, n + 0.6)
    a.set_xticks(x, [str(o) for o in ids], fontsize=7)
    a.set_xlabel("object ID")
    a.set_ylabel(f"handover score (out of {n})")
    a.legend(fontsize=7, loc="upper right", ncol=2)
    a.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def fig_compare(experiment: str, by_ctl: dict[str, list[ex.TrialResult]], title: str):
    """The controllers side by side on the same trials: per object the handover score (Exp. 2) or the
    median settle time (Exp. 1), and every trial's peak motor current."""
    plt = _mpl()
    ctls = list(by_ctl)
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(13, 7))
    ids = sorted({r.object for rs in by_ctl.values() for r in rs})
    x = np.arange(len(ids))
    w = 0.8 / max(1, len(ctls))
    colours = ["#4c72b0", "#dd8452", "#55a868", "#c44e52"]
    for j, c in enumerate(ctls):
        by: dict[int, list[ex.TrialResult]] = defaultdict(list)
        for r in by_ctl[c]:
            by[r.object].append(r)
        off = (j - (len(ctls) - 1) / 2) * w
        if experiment == "exp2":
            full = [sum(r.score == 1.0 for r in by[o]) for o in ids]
            part = [0.5 * sum(r.score == 0.5 for r in by[o]) for o in ids]
            a0.bar(x + off, full, w, color=colours[j % 4], label=f"{c}: success")
            a0.bar(x + off, part, w, bottom=full, color=colours[j % 4], alpha=0.4, hatch="//",
                   label=f"{c}: partial (0.5)")
            a0.set_ylabel(f"handover score (out of {max(len(v) for v in by.values())})")
        else:
            med = [_nanmedian([r.settle_time_s for r in by[o]]) for o in ids]
            a0.bar(x + off, med, w, color=colours[j % 4], label=f"{c}: median settle")
            a0.set_ylabel("settle time from first contact (s)")
        pm = [(k + off, r.pmc_ma) for k, o in enumerate(ids) for r in by[o] if math.isfinite(r.pmc_ma)]
        if pm:
            a1.plot([q[0] for q in pm], [q[1] for q in pm], ".", color=colours[j % 4], ms=4, label=c)
    if experiment == "exp1":
        a0.axhspan(1.0, 3.0, color="0.9", zorder=0, label="paper: 1–3 s")
    a1.axhline(GENTLE_MA, color="k", ls="--", lw=0.8, label="350 mA gentle-grasp threshold")
    for a in (a0, a1):
        a.set_xticks(x, [str(o) for o in ids], fontsize=7)
        a.set_xlabel("object ID")
        a.legend(fontsize=7, ncol=3, loc="upper right")
    a1.set_ylabel("peak motor current, grasp (mA)")
    a1.set_ylim(0, max(400.0, max((r.pmc_ma for rs in by_ctl.values() for r in rs if math.isfinite(r.pmc_ma)),
                                  default=0.0) * 1.1))
    a0.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def compare_table(experiment: str, summaries: dict[str, dict], paper: bool = True) -> str:
    """One markdown table: a row per measure, a column per controller (and the paper's figure)."""
    ctls = list(summaries)
    rows: list[tuple[str, str, list[str]]] = []

    def pct(v):
        return "" if v is None else f"{v:.1f} %"

    def add(name, ref, f):
        rows.append((name, ref, [f(summaries[c]) for c in ctls]))

    if experiment == "exp2":
        add("full success", "80 %", lambda s: pct(s["score"]["full_pct"]))
        add("with partial successes", "87 %", lambda s: pct(s["score"]["with_partial_pct"]))
        add("failed handovers (0 points)", "", lambda s: str(sum(n for k, n in s["outcomes"].items()
                                                                if not k.startswith("deposited"))))
        add("objects not 5/5", "9, 11 fail; long objects partial",
            lambda s: ", ".join(f"{o} ({v['score']:g})" for o, v in s["per_object"].items()
                                if v["score"] < s["trials_per_object"]))
        add("PMC during the carry, max", "", lambda s: f"{s['pmc_carry_ma'].get('max', float('nan')):.0f} mA")
    st = "settled within the grasp window" if experiment == "exp2" else "settled"
    add("settle time from first contact, median", "1–3 s",
        lambda s: f"{s['settle_time_s'].get('median', float('nan')):.2f} s")
    add("settle time in 1–3 s", "mostly", lambda s: pct(100 * s["settle_time_s"]["frac_within_1_3_s"]))
    add("  from the GRASP request: median, in 1–3 s", "",
        lambda s: f"{s['settle_from_request_s'].get('median', float('nan')):.2f} s, "
                  f"{pct(100 * s['settle_from_request_s']['frac_within_1_3_s'])}")
    add(st, "", lambda s: f"{s['settle_time_s']['settled']}/{s['trials']}")
    add("PMC (grasp), max", "< 350 mA", lambda s: f"{s['pmc_ma'].get('max', float('nan')):.0f} mA")
    add("PMC below 350 mA", "always", lambda s: pct(100 * s["pmc_ma"]["frac_below_350"]))
    add("highest mean PMC", "small objects (13, 34)", lambda s: ", ".join(map(str, s["pmc_ma"]["highest_objects"])))
    add("trials leaving the band after entering it", "13, 34 oscillate", lambda s: str(s["oscillation"]["trials"]))
    add("most band exits", "", lambda s: ", ".join(map(str, s["oscillation"]["most"])))
    add("slip events (world)", "", lambda s: str(s["slip_detection"]["events"]))
    add("  flagged within 2 frames", ">= 90 %", lambda s: pct(s["slip_detection"]["detected_pct"]))
    add("  false alarms / min steady", "< 1", lambda s: "" if s["slip_detection"]["false_alarms_per_min"] is None
        else f"{s['slip_detection']['false_alarms_per_min']:.2f} ({s['slip_detection']['false_alarms']} in "
             f"{s['slip_detection']['steady_min']:.1f} min)")
    add("  of them, felt by a tip on the object: flagged", "", lambda s: f"{s['slip_detection']['seen_detected']}/"
        f"{s['slip_detection']['seen']}")
    add("  flag runs with no slip near them / min held", "", lambda s: "" if s["slip_detection"]["unconfirmed_per_min"]
        is None else f"{s['slip_detection']['unconfirmed_per_min']:.2f} ({s['slip_detection']['unconfirmed_flags']} of "
                     f"{s['slip_detection']['flag_runs']} runs in {s['slip_detection']['holding_min']:.1f} min)")
    head = "| measure | Ford et al. (the real cell) |" if paper else "| measure |"
    lines = [head + "".join(f" {CONTROLLER_LABELS.get(c, c)} |" for c in ctls),
             "|---|" + ("---|" if paper else "") + "---|" * len(ctls)]
    for name, ref, vals in rows:
        lines.append(f"| {name} |" + (f" {ref} |" if paper else "") + "".join(f" {v} |" for v in vals))
    return "\n".join(lines)


def write_figures(experiment: str, results: list[ex.TrialResult], out: Path, mode: str,
                  suffix: str = "") -> list[Path]:
    plt = _mpl()
    n = len(results)
    figs = []
    ctl = results[0].controller if results else "paper"
    tag = f"{experiment} ({mode}, {n} trials{'' if ctl == 'paper' and not suffix else ', ' + ctl + ' controller'})"
    picks = list(typical_trials(results).values())
    if picks:
        what = "Experiment 1: typical control responses" if experiment == "exp1" else \
            "Experiment 2: typical handover grasps (controller running through the carry)"
        figs.append((f"{experiment}_responses.png", fig_responses(picks, f"{what}, {tag}")))
    if experiment == "exp2":
        # the lowest-scoring objects' traced trials: how they were lost
        by: dict[int, list[ex.TrialResult]] = defaultdict(list)
        for r in results:
            by[r.object].append(r)
        worst = sorted((o for o in by if sum(r.score for r in by[o]) < len(by[o])),
                       key=lambda o: (sum(r.score for r in by[o]), o))[:4]
        lost = [next((r for r in by[o] if r.trace is not None and r.score < 1), None) for o in worst]
        lost = [r for r in lost if r is not None]
        if lost:
            figs.append(("exp2_failures.png", fig_responses(lost, f"Experiment 2: the handovers that failed, {tag}")))
    if experiment == "exp1":
        # the traced grasps that left the band after entering it, most band exits first: the oscillation
        osc = sorted((r for r in results if r.trace is not None and r.oscillation > 0),
                     key=lambda r: (-r.oscillation, r.object))[:4]
        if osc:
            figs.append(("exp1_oscillation.png",
                         fig_responses(osc, f"Exp. 1: grasps that left the band, {tag}")))
    figs.append((f"{experiment}_pmc.png", fig_pmc(results, f"Peak motor current per object and category, {tag}")))
    figs.append((f"{experiment}_settle.png", fig_settle(results, f"Settle time per object, {tag}")))
    if experiment == "exp2":
        figs.append(("exp2_scores.png", fig_scores(results, f"Experiment 2: handover score per object, {tag}")))
    paths = []
    for name, fig in figs:
        p = out / (name.replace(".png", f"{suffix}.png") if suffix else name)
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths


def save_traces(path: Path, results: list[ex.TrialResult]) -> None:
    arrays = {}
    for r in results:
        if r.trace is not None:
            for k, v in r.trace.items():
                arrays[f"{r.controller}_o{r.object}_t{r.trial}_{k}"] = v
    if arrays:
        np.savez_compressed(path, **arrays)


def load_results(out: Path) -> list[ex.TrialResult]:
    """TrialResults back from a run's trials.csv and traces.npz (to re-make the figures); out is the run's
    directory, or a trials CSV (then without traces)."""
    types = {f.name: f.type for f in fields(ex.TrialResult)}
    traces: dict[tuple[str, int, int], dict] = defaultdict(dict)
    table = out if out.is_file() else out / "trials.csv"
    if not out.is_file() and (out / "traces.npz").exists():
        with np.load(out / "traces.npz") as z:
            for key in z.files:
                if key.startswith("o"):  # written before traces named their controller: the paper's
                    key = "paper_" + key
                c, o, t, name = key.split("_", 3)
                traces[(c, int(o[1:]), int(t[1:]))][name] = z[key]
    res = []
    for row in csv.DictReader(open(table)):
        kw = {}
        for k, v in row.items():
            if k not in types:
                continue
            ty = types[k]
            if ty == "int":
                kw[k] = int(v)
            elif ty == "float":
                kw[k] = float(v) if v != "" else math.nan
            else:
                kw[k] = v
        r = ex.TrialResult(**kw)
        r.trace = traces.get((r.controller, r.object, r.trial))
        res.append(r)
    return res


# ------------------------------------------------------------------------------------- main ----
def parse_objects(text: str) -> list[ObjectSpec]:
    specs = load_objects()
    if text in ("", "all"):
        return specs
    ids = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            ids.extend(range(int(a), int(b) + 1))
        elif part:
            ids.append(int(part))
    known = {s.id: s for s in specs}
    bad = [i for i in ids if i not in known]
    if bad:
        raise SystemExit(f"experiment: no object(s) {bad} in the object set (ids 1..{max(known)})")
    return [known[i] for i in ids]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", choices=("exp1", "exp2"))
    ap.add_argument("--objects", default="all", help="object ids: all, or e.g. 1,9,43 or 1-10")
    ap.add_argument("--trials", type=int, default=5, help="trials per object (paper: 5)")
    ap.add_argument("--mode", choices=("batch", "live"), default="batch")
    ap.add_argument("--seed", type=int, default=1, help="base seed; trial seed = base*1e5 + id*100 + trial")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--jobs", type=int, default=1, help="batch worker processes")
    ap.add_argument("--controller", default="paper",
                    help="grasp controller(s), comma-separated: paper, slip; several run on the same trials and "
                         "write one comparison table (compare.md) and figure")
    ap.add_argument("--model", choices=sorted(MODELS), default="ideal",
                    help="simulation model (gentlegrasp.sim.model): ideal, or calibrated against the real cell")
    ap.add_argument("--latency-ms", type=float, default=None,
                    help="tactile capture -> controller latency, mean (default: the model's sensor path)")
    ap.add_argument("--set", action="append", default=[], metavar="PART.FIELD=VALUE",
                    help="batch: change one parameter for a sensitivity study (repeatable): the model's "
                         "plant.*, world.* or sensor.* (gentlegrasp.sim.model), or controller.* "
                         "(ControllerConfig), e.g. --set plant.link_stiffness_n=20 --set controller.ki_mu=5000")
    ap.add_argument("--hold-s", type=float, default=None, help="exp1: hold after stable")
    ap.add_argument("--live-timeout", type=float, default=240.0, help="live: seconds per launch.py run")
    ap.add_argument("--time-scale", default="",
                    help="live: the run clock, run seconds per wall second (launch.py's time_scale: auto, 1 for "
                         "real time, 0.5 for half speed; default: the profile's)")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--replot", action="store_true", help="only re-make the figures from --out's trials.csv")
    ap.add_argument("--summary", action="store_true",
                    help="only print the summary of --out's trials.csv (--out may name the CSV itself)")
    a = ap.parse_args(argv)
    if a.trials < 1 or a.jobs < 1:
        ap.error("--trials and --jobs must be >= 1")
    controllers = tuple(dict.fromkeys(c.strip() for c in a.controller.split(",") if c.strip()))
    bad = [c for c in controllers if c not in ex.CONTROLLERS]
    if bad or not controllers:
        ap.error(f"--controller: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(ex.CONTROLLERS)}")
    if a.mode == "live" and (a.latency_ms is not None or a.hold_s is not None):
        ap.error("--latency-ms and --hold-s set the batch rig; a live run has its own sensor path and hold "
                 "(the model's, and the executive's)")
    if a.set and a.mode == "live":
        ap.error("--set changes the batch rig's model and controller; a live run takes the profile's")
    try:
        cfg = ex.trial_config(a.model, controllers[0], a.set, a.hold_s, a.latency_ms)
    except (ValueError, ConfigError) as exc:
        ap.error(f"--set: {exc}")
    if a.time_scale:
        if a.mode != "live":
            ap.error("--time-scale sets a live run's clock; a batch trial runs as fast as it can")
        try:
            pace.parse_scale(a.time_scale)
        except ValueError as exc:
            ap.error(f"--time-scale: {exc}")
    out = Path(a.out)
    if a.summary:
        if not (out.is_file() or (out / "trials.csv").is_file()):
            ap.error(f"--summary: no trials.csv in {out}")
        res = [r for r in load_results(out) if r.experiment == a.experiment]
        if not res:
            ap.error(f"--summary: no {a.experiment} trials in {out}")
        for c in dict.fromkeys(r.controller for r in res):
            rs = [r for r in res if r.controller == c]
            _print_summary(summarise(a.experiment, rs, a.mode, {"controller": c,
                                                                 "trials_cpu_s": sum(r.cpu_s for r in rs)}))
        return 0
    if a.replot:
        res = [r for r in load_results(out) if r.experiment == a.experiment]
        mode = next(iter(csv.DictReader(open(out / "trials.csv"))), {}).get("mode", a.mode)
        for p in write_all_figures(a.experiment, res, out, mode):
            print(p)
        return 0
    specs = parse_objects(a.objects)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    c0 = _children_cpu()
    if a.mode == "batch":
        results = run_batch(a.experiment, specs, a.trials, a.seed, a.jobs, cfg, controllers=controllers)
    else:
        try:
            results = run_live(a.experiment, specs, a.trials, a.seed, out, a.live_timeout, a.model, controllers,
                               a.time_scale)
        except LiveUnavailable as exc:
            print(f"experiment: live mode unavailable: {exc}", file=sys.stderr)
            return 2
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - c0 + time.process_time()
    write_csv(out / "trials.csv", results, a.mode)
    save_traces(out / "traces.npz", results)
    summaries = {}
    for c in controllers:
        rs = [r for r in results if r.controller == c]
        extra = {"controller": c, "wall_s": wall, "cpu_s": cpu, "jobs": a.jobs if a.mode == "batch" else 1,
                 "seed": a.seed, "machine": machine(),
                 "config": {"model": cfg.model, "settings": a.set, "tactile_latency_s": cfg.tactile.latency_s,
                            "tactile_rate_hz": cfg.tactile.rate_hz, "untouched_bank": cfg.tactile.untouched_bank,
                            "image_size": cfg.tactile.image_size, "hold_s": cfg.hold_s, "dt_s": cfg.dt_s},
                 "sim_s": float(sum(r.duration_s for r in rs)),
                 "trial_wall_s": _stats([r.wall_s for r in rs]), "trial_cpu_s": _stats([r.cpu_s for r in rs]),
                 "trials_cpu_s": float(sum(r.cpu_s for r in rs))}
        summaries[c] = summarise(a.experiment, rs, a.mode, extra)
    doc = summaries[controllers[0]] if len(controllers) == 1 else {"controllers": summaries}
    (out / "summary.json").write_text(json.dumps(_json_clean(doc), indent=1) + "\n")
    table = compare_table(a.experiment, summaries)
    sets = f" ({', '.join(a.set)})" if a.set else ""
    (out / "compare.md").write_text(f"{a.experiment}, model {a.model}{sets}, {len(results)} trials, seed {a.seed}\n\n"
                                    + table + "\n")
    if not a.no_figures:
        write_all_figures(a.experiment, results, out, a.mode)
    for c in controllers:
        _print_summary(summaries[c])
    print(f"  wall {wall:.0f} s, CPU {cpu:.0f} s (all processes; wall is inflated when others share the machine)")
    if len(controllers) > 1:
        print(table)
    return 0


def _children_cpu() -> float:
    """CPU seconds of this process's finished children (the batch workers)."""
    r = os.times()
    return r.children_user + r.children_system


def write_all_figures(experiment: str, results: list[ex.TrialResult], out: Path, mode: str) -> list[Path]:
    """Every controller's figures (suffixed _<controller> when there are several) and, with several, the
    comparison figure."""
    ctls = list(dict.fromkeys(r.controller for r in results))
    paths = []
    for c in ctls:
        rs = [r for r in results if r.controller == c]
        paths += write_figures(experiment, rs, out, mode, suffix="" if len(ctls) == 1 else f"_{c}")
    if len(ctls) > 1:
        plt = _mpl()
        fig = fig_compare(experiment, {c: [r for r in results if r.controller == c] for c in ctls},
                          f"{experiment}: {' vs '.join(ctls)} on the same {len(results) // len(ctls)} trials")
        p = out / f"{experiment}_compare.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths


def _print_summary(s: dict) -> None:
    st, pm = s["settle_time_s"], s["pmc_ma"]
    run = f"{s['jobs']} jobs, {s['machine']['nproc']} cores; " if "machine" in s else ""
    print(f"{s['experiment']} {s['mode']}, {s.get('controller', 'paper')} controller: {s['trials']} trials on "
          f"{s['objects']} objects ({run}trials' CPU {s.get('trials_cpu_s', 0):.0f} s)")
    if st.get("n"):
        print(f"  settle time from first contact: median {st['median']:.2f} s (p10 {st['p10']:.2f}, p90 "
              f"{st['p90']:.2f}), settled {st['settled']}/{s['trials']}, within 1-3 s "
              f"{100 * st['frac_within_1_3_s']:.0f} %, {st['under_1_s']} under 1 s, {st['over_3_s']} over 3 s")
    sr, ap_ = s["settle_from_request_s"], s["approach_s"]
    if sr.get("n"):
        print(f"  from the GRASP request (approach median {ap_['median']:.2f} s, p10 {ap_['p10']:.2f}, p90 "
              f"{ap_['p90']:.2f}, then the settle): median {sr['median']:.2f} s (p10 {sr['p10']:.2f}, p90 "
              f"{sr['p90']:.2f}), within 1-3 s {100 * sr['frac_within_1_3_s']:.0f} %, {sr['under_1_s']} under 1 s, "
              f"{sr['over_3_s']} over 3 s")
    if pm.get("n"):
        print(f"  PMC: max {pm['max']:.0f} mA, {100 * pm['frac_below_350']:.0f} % below 350 mA, object means "
              f"{pm['object_mean_min']:.0f}..{pm['object_mean_max']:.0f} mA")
    print(f"  outcomes: {s['outcomes']}")
    d = s.get("slip_detection")
    if d and (d["events"] or d["flag_runs"]):
        fa = d["false_alarms_per_min"]
        print(f"  slip detection: {d['detected']}/{d['events']} slips flagged within 2 frames ({d['seen_detected']}/"
              f"{d['seen']} of those a tip on the object could feel); false alarms "
              f"{d['false_alarms']} in {d['steady_min']:.1f} min of steady holding"
              + (f" ({fa:.2f}/min)" if fa is not None else ""))
        if d["holding_min"] > 0:
            print(f"  flag runs while held: {d['flag_runs']}, of which {d['unconfirmed_flags']} with no slip starting "
                  f"near them ({d['unconfirmed_per_min']:.2f}/min over {d['holding_min']:.1f} min of holding)")
    if "score" in s:
        sc = s["score"]
        print(f"  handover: {sc['full_pct']:.0f} % full, {sc['with_partial_pct']:.0f} % with partial "
              f"(paper 80 % / 87 %)")


if __name__ == "__main__":
    sys.exit(main())
