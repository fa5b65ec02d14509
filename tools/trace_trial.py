"""One batch trial, traced cycle by cycle, summarised: why a trial came out as it did.

    python tools/trace_trial.py exp2 --object 1 --trial 2 --model calibrated --controller paper
    python tools/trace_trial.py exp1 --object 13 --trial 1 --model calibrated --every 0.1
    python tools/trace_trial.py exp2 --object 9 --trial 3 --model calibrated --controller slip --csv /tmp/t.csv

The trial is the one `tools/experiment.py` runs for the same experiment, object, trial, seed, model,
controller and --set / --hold-s: the same seed, so the same placement and the same outcome. Prints the
trial's row, the cycle of the peak motor current (each fingertip's Delta, the mean mu, the command, the
motor), one line per phase with the runs of the hand's slip flag in it (the executive's phases in
Exp. 2; before and after the GRASP request in Exp. 1), the object's state in the world over time
(held, slipping, falling, ...) and which tips press on it. --every S adds the trace every S seconds
of the trial; --csv writes every cycle.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from gentlegrasp import ConfigError
from gentlegrasp.comms.channels import FINGERS
from gentlegrasp.grasp.control import GRASP
from gentlegrasp.sim import experiment as ex
from gentlegrasp.sim.model import MODELS
from gentlegrasp.sim.objects import load_objects
from gentlegrasp.sim.world import STATE_NAMES

DELTAS = tuple(f"d{i}" for i in range(len(FINGERS)))


def phase_names(experiment: str, tr: dict[str, np.ndarray]) -> np.ndarray:
    """A phase name per cycle: the executive's (Exp. 2), or before / after the GRASP request (Exp. 1)."""
    if experiment == "exp2":
        return np.array([ex.EXEC_PHASES.get(int(p), "start") for p in tr["phase"]], dtype=object)
    return np.where(tr["mode"] == GRASP, "grasp", "placed").astype(object)


def phase_spans(names: np.ndarray) -> list[tuple[str, int, int]]:
    """(name, first index, last index + 1) of each run of one phase, in order."""
    spans: list[tuple[str, int, int]] = []
    start = 0
    for i in range(1, len(names) + 1):
        if i == len(names) or names[i] != names[start]:
            spans.append((str(names[start]), start, i))
            start = i
    return spans


def _deltas(tr: dict[str, np.ndarray], i: int) -> str:
    return " ".join(f"{f} {tr[d][i]:.2f}" for f, d in zip(FINGERS, DELTAS, strict=True))


def on_object(mask: float) -> str:
    """The tips on the object (world truth), from the trace's bit mask: "index middle", or "none"."""
    m = int(mask)
    return " ".join(f for i, f in enumerate(FINGERS) if m >> i & 1) or "none"


def cycle_line(tr: dict[str, np.ndarray], names: np.ndarray, i: int) -> str:
    line = (f"t {tr['t'][i]:7.3f} s  {names[i]:<11} mu {tr['mu'][i]:.3f}  {_deltas(tr, i)}  "
            f"command {tr['command'][i]:6.0f}  motor {tr['position'][i]:6.0f}  {tr['current'][i]:4.0f} mA")
    line += f"  on the object: {on_object(tr['on_object'][i])}"
    if tr["floor"][i] >= 0:
        line += f"  floor {tr['floor'][i]:6.0f}  load {tr['load'][i]:.2f}"
    return line + ("  slip flag" if tr["slip"][i] > 0.5 else "")


def report(r: ex.TrialResult, every_s: float = 0.0) -> list[str]:
    tr, n = r.trace, len(r.trace["t"])
    names = phase_names(r.experiment, tr)
    out = [f"{r.experiment} object {r.object} ({r.name}, {r.category}) trial {r.trial}, seed {r.seed}, "
           f"{r.controller} controller",
           f"  outcome {r.outcome} (score {r.score:g}); placement {r.placement or '-'}",
           f"  first contact {r.first_contact_s:.2f} s after the GRASP request; settle {r.settle_time_s:.2f} s from "
           f"first contact; overshoot {r.overshoot_pct:.1f} %; band exits {r.oscillation}",
           f"  PMC {r.pmc_ma:.0f} mA in the grasp" + (f", {r.pmc_carry_ma:.0f} mA in the carry"
                                                     if math.isfinite(r.pmc_carry_ma) else ""),
           f"  world: {r.slip_events} slip event(s), {r.slip_mm:.1f} mm slid; fingers reading contact at the end "
           f"of the grasp {r.contacts} ({', '.join(FINGERS)})"]
    k = int(np.argmax(tr["current"]))
    out += ["", "peak motor current:", "  " + cycle_line(tr, names, k)]
    out += ["", "phase        from      to   mu min..max    command min..max   motor max   current max  "
                "slip flag runs  Delta max per finger"]
    # the runs of the hand's flag as the detection score counts them (flags under 0.2 s apart are one run)
    starts = np.array([a for a, _b in ex.flag_runs(tr["t"][tr["slip"] > 0.5].tolist())])
    for name, a, b in phase_spans(names):
        s = slice(a, b)
        dmax = " ".join(f"{tr[d][s].max():.2f}" for d in DELTAS)
        runs = int(np.count_nonzero((starts >= tr["t"][a]) & (starts <= tr["t"][b - 1]))) if starts.size else 0
        out.append(f"  {name:<10} {tr['t'][a]:6.2f} {tr['t'][b - 1]:7.2f}   "
                   f"{tr['mu'][s].min():.3f}..{tr['mu'][s].max():.3f}   "
                   f"{tr['command'][s].min():6.0f}..{tr['command'][s].max():6.0f}   {tr['position'][s].max():8.0f}   "
                   f"{tr['current'][s].max():8.0f} mA   {runs:14d}  {dmax}")
    states = np.array([STATE_NAMES.get(int(x), "?") for x in tr["state"]], dtype=object)
    out += ["", "the object (world truth): " + ", ".join(
        f"{name} from {tr['t'][a]:.2f} s" for name, a, _b in phase_spans(states))]
    tips = np.array([on_object(x) for x in tr["on_object"]], dtype=object)
    out += ["tips on the object (world truth; the others press on the palm or touch nothing): " + ", ".join(
        f"{name} from {tr['t'][a]:.2f} s" for name, a, _b in phase_spans(tips))]
    if every_s > 0:
        dt = float(tr["t"][1] - tr["t"][0]) if n > 1 else 1.0
        step = max(1, int(round(every_s / dt)))
        out += ["", f"every {every_s:g} s:"] + ["  " + cycle_line(tr, names, i) for i in range(0, n, step)]
    return out


def write_csv(path: Path, tr: dict[str, np.ndarray], names: np.ndarray) -> None:
    keys = list(ex.TRACE_FIELDS)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*keys, "phase_name"])
        for i in range(len(tr["t"])):
            w.writerow([f"{tr[k][i]:.6g}" for k in keys] + [names[i]])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("experiment", choices=("exp1", "exp2"))
    ap.add_argument("--object", type=int, required=True, help="object id (1-43)")
    ap.add_argument("--trial", type=int, default=0, help="trial number (0-4 in a 5-trial run)")
    ap.add_argument("--seed", type=int, default=1, help="base seed, as tools/experiment.py --seed")
    ap.add_argument("--model", choices=sorted(MODELS), default="ideal")
    ap.add_argument("--controller", choices=ex.CONTROLLERS, default="paper")
    ap.add_argument("--hold-s", type=float, default=None, help="exp1: hold after stable, as tools/experiment.py")
    ap.add_argument("--set", action="append", default=[], metavar="PART.FIELD=VALUE",
                    help="one parameter of the model or the controller, as tools/experiment.py --set (repeatable)")
    ap.add_argument("--every", type=float, default=0.0, metavar="S", help="also print the trace every S seconds")
    ap.add_argument("--csv", type=Path, help="write every cycle of the trace to this CSV")
    a = ap.parse_args(argv)
    objects = {o.id: o for o in load_objects()}
    if a.object not in objects:
        ap.error(f"--object {a.object}: no such object (1-{max(objects)})")
    if a.trial < 0 or a.every < 0:
        ap.error("--trial and --every must be >= 0")
    try:
        cfg = replace(ex.trial_config(a.model, a.controller, a.set, a.hold_s), trace_every=1)
    except (ValueError, ConfigError) as exc:
        ap.error(f"--set: {exc}")
    run = ex.run_exp1 if a.experiment == "exp1" else ex.run_exp2
    r = run(objects[a.object], ex.trial_seed(a.seed, a.object, a.trial), a.trial, cfg)
    print("\n".join(report(r, a.every)))
    if a.csv:
        write_csv(a.csv, r.trace, phase_names(r.experiment, r.trace))
        print(f"\ntrace: {a.csv} ({len(r.trace['t'])} cycles)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
