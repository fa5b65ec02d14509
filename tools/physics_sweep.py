"""Batch check of the physics against the paper: the real grasp controller on the simulated world.

No bus, no processes: World (plant + contact + load model) and GraspController stepped in lockstep on a
simulated clock. The tactile sensors are replaced by a Delta(indentation, shear) table rendered once at
start-up with the real TacTip renderer + preprocessing + SSIM (gentlegrasp.sim.tactip / camera / tactile),
sampled at 30 Hz with a 35 ms capture-to-controller latency. Per trial (the paper's Experiment 1 then 2):
place the object (seeded placement), grasp palm-up for 4 s at the operator, then carry to the bin while
turning palm-down (--turn-s), hold, release above the bin. Score: 1 deposited with no slip, 0.5 deposited after a
slip, 0 otherwise (the paper's scoring).

    python tools/physics_sweep.py                 # all 43 objects, 5 trials each
    python tools/physics_sweep.py --ids 9 11 13 --trials 2 --verbose
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from gentlegrasp.grasp.control import GRASP, RELEASE, ControlInputs, GraspController
from gentlegrasp.sim.objects import load_objects
from gentlegrasp.sim.world import DEPOSITED, STATE_NAMES, HandMotion, World

ROOT = Path(__file__).resolve().parent.parent

HOME = np.array([0.55, 0.10, 0.22])  # where the hand takes the object: below the operator's palm
BIN = np.array([0.25, -0.50, 0.30])
IND = np.array([0.0, 0.3, 0.6, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0])
SHEAR = np.array([0.0, 0.25, 0.5, 1.0, 2.0, 4.0])
_TABLE: np.ndarray | None = None


def delta_table(frames: int = 2, seed: int = 1) -> np.ndarray:
    """Delta of the simulated sensor over (indentation, shear), central contact, as the process computes it."""
    from gentlegrasp.sim.camera import sim_preprocess_config
    from gentlegrasp.sim.tactip import Contact, TacTipConfig, TacTipRenderer
    from gentlegrasp.tactile.ssim import Deformation
    from gentlegrasp.vision.camera import Preprocess

    tip = TacTipConfig()
    r = TacTipRenderer(tip)
    pp = Preprocess(sim_preprocess_config(tip))
    rng = np.random.default_rng(seed)
    ref = np.rint(np.mean(np.stack([pp(r.render(Contact(), rng)) for _ in range(5)]), axis=0)).astype(np.uint8)
    d = Deformation(ref)
    t = np.zeros((IND.size, SHEAR.size))
    for a, ind in enumerate(IND):
        for b, sh in enumerate(SHEAR):
            c = Contact(float(ind), 0.0, 0.0, float(sh), 0.0)
            t[a, b] = np.mean([d(pp(r.render(c, rng))) for _ in range(frames)])
    return t


def delta_of(table: np.ndarray, ind: float, shear: float) -> float:
    ind = min(max(ind, 0.0), IND[-1])
    sh = min(max(shear, 0.0), SHEAR[-1])
    a = int(np.clip(np.searchsorted(IND, ind) - 1, 0, IND.size - 2))
    b = int(np.clip(np.searchsorted(SHEAR, sh) - 1, 0, SHEAR.size - 2))
    u = (ind - IND[a]) / (IND[a + 1] - IND[a])
    v = (sh - SHEAR[b]) / (SHEAR[b + 1] - SHEAR[b])
    return float((1 - u) * (1 - v) * table[a, b] + u * (1 - v) * table[a + 1, b]
                 + (1 - u) * v * table[a, b + 1] + u * v * table[a + 1, b + 1])


def carry_motion(tc: float, turn_s: float) -> HandMotion:
    """Home -> bin while turning palm-down about world x, cosine-smooth (analytic accelerations)."""
    x = min(1.0, max(0.0, tc / turn_s))
    s = 0.5 - 0.5 * math.cos(math.pi * x)
    w = math.pi / turn_s
    ds = 0.5 * w * math.sin(math.pi * x) if x < 1 else 0.0
    dds = 0.5 * w * w * math.cos(math.pi * x) if x < 1 else 0.0
    m = HandMotion.turned_about_x(math.pi * s, HOME + s * (BIN - HOME))
    m.velocity_m_s = ds * (BIN - HOME)
    m.accel_m_s2 = dds * (BIN - HOME)
    m.angular_accel_rad_s2 = np.array([math.pi * dds, 0.0, 0.0])
    return m


def trial(spec, seed: int, table: np.ndarray, grasp_s: float = 4.0, turn_s: float = 2.0, hold_s: float = 0.5,
          release_s: float = 1.5, dt: float = 0.001, verbose: bool = False) -> dict:
    w = World(spec, seed=seed)
    w.place_in_hand()
    w.step(0.01, HandMotion.turned_about_x(0.0, HOME))
    ctl = GraspController()
    latency, period = 0.035, 1.0 / 30.0
    pending: list[tuple[float, tuple[float, ...], int]] = []
    defs, tut = (0.0,) * 5, (0,) * 5
    next_frame, t, pmc, settle = 0.0, 0.0, 0, -1.0
    w.plant.activate(True)
    t_end = grasp_s + turn_s + hold_s + release_s
    while t < t_end:
        now = int(1_000_000 + t * 1e6)
        if t >= next_frame:
            d = tuple(delta_of(table, f.indentation_mm, math.hypot(f.shear_x, f.shear_y)) if f.in_contact else 0.004
                      for f in w.finger_contacts())
            pending.append((t + latency, d, now))
            next_frame += period
        while pending and pending[0][0] <= t:
            _, defs, cu = pending.pop(0)
            tut = (cu,) * 5
        enc, cur = w.plant.encoders(), w.plant.currents_ma()[0]
        mode = RELEASE if t >= grasp_s + turn_s + hold_s else GRASP
        out = ctl.step(ControlInputs(now_utime=now, deformation=defs, tactile_utimes=tut if tut[0] else (now,) * 5,
                                     position=enc[0], hand_utime=now, current_ma=cur, mode=mode))
        w.plant.set_reference(out.reference)
        if t < grasp_s:
            pmc = max(pmc, cur)
            if out.settle_time_s >= 0 and settle < 0:
                settle = out.settle_time_s
            motion = None
        else:
            motion = carry_motion(t - grasp_s, turn_s)
        w.step(dt, motion)
        if verbose and int(round(t * 1000)) % 250 == 0:
            tr = w.object_truth()
            print(f"  t={t:5.2f} u={enc[0]:5d} i={cur:3d} mu={out.mu:.2f} {STATE_NAMES[w.state]:9s} "
                  f"F={tr.total_force_n:5.2f} margin={tr.grip_margin_n:6.2f} slip={tr.slip_mm:6.1f}")
        t += dt
    kinds = [e.kind for e in w.events]
    t_release = grasp_s + turn_s + hold_s
    slipped = any(e.kind == "slip" for e in w.events if e.time_s < t_release)  # opening into the bin is no slip
    score = (0.5 if slipped else 1.0) if w.state == DEPOSITED else 0.0
    return dict(pmc=pmc, settle=settle, score=score, state=STATE_NAMES[w.state], slip_mm=w.slip_mm, events=kinds,
                slipped=slipped)


def _run(args: tuple) -> tuple[int, int, dict]:
    spec, seed, kw = args
    global _TABLE
    if _TABLE is None:
        _TABLE = kw.pop("table")
    else:
        kw.pop("table")
    return spec.id, seed, trial(spec, seed, _TABLE, **kw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ids", type=int, nargs="*", help="object ids (default: all)")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--turn-s", type=float, default=2.0, help="duration of the carry/turn palm-down")
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args(argv)
    specs = [s for s in load_objects() if not a.ids or s.id in a.ids]
    t0 = time.perf_counter()
    table = delta_table()
    jobs = [(s, 1000 * s.id + k, dict(table=table, turn_s=a.turn_s, verbose=a.verbose)) for s in specs
            for k in range(a.trials)]
    if a.jobs > 1:
        with ProcessPoolExecutor(a.jobs) as ex:
            results = list(ex.map(_run, jobs))
    else:
        results = [_run(j) for j in jobs]
    by: dict[int, list[dict]] = {}
    for oid, _seed, r in results:
        by.setdefault(oid, []).append(r)
    print(f"| id | object | category | PMC mean (mA) | PMC max | settle (s) | score /{a.trials} | outcomes |")
    print("|---|---|---|---|---|---|---|---|")
    cats: dict[str, list[float]] = {}
    total, full, n = 0.0, 0, 0
    for s in specs:
        rs = by[s.id]
        pm = [r["pmc"] for r in rs]
        st = [r["settle"] for r in rs if r["settle"] >= 0]
        sc = sum(r["score"] for r in rs)
        total += sc
        full += sum(r["score"] == 1.0 for r in rs)
        n += len(rs)
        cats.setdefault(s.category, []).append(statistics.mean(pm))
        outs = ", ".join(sorted({r["state"] + ("+slip" if r["slipped"] else "") for r in rs}))
        print(f"| {s.id} | {s.name} | {s.category} | {statistics.mean(pm):.0f} | {max(pm)} | "
              f"{statistics.mean(st) if st else float('nan'):.2f} | {sc:g} | {outs} |")
    print()
    for c, v in cats.items():
        print(f"{c:10s} PMC mean {statistics.mean(v):5.0f} mA  min {min(v):4.0f}  max {max(v):4.0f}")
    allp = [r["pmc"] for _o, _s, r in results]
    print(f"\nPMC range over objects: {min(statistics.mean([r['pmc'] for r in by[s.id]]) for s in specs):.0f}"
          f" .. {max(statistics.mean([r['pmc'] for r in by[s.id]]) for s in specs):.0f} mA; max single {max(allp)} mA")
    print(f"handover success: {100 * full / n:.0f} % full, {100 * total / n:.0f} % counting partials "
          f"({n} trials, paper: 80 % / 87 %)")
    print(f"wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
