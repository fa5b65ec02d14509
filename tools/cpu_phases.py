"""CPU of each process, second by second, with the handover phase, from a launch's MCAP log (the
supervisor's PROCESS_TABLE and HANDOVER_STATUS); then the mean per phase. Shows which processes a
full machine starves, and when (docs/decisions/0002-process-scheduling.md):

    python tools/cpu_phases.py run.mcap [--per-second]
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict

from gentlegrasp.handover.executive import PHASE_NAMES
from gentlegrasp.logs import iter_messages


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log")
    ap.add_argument("--per-second", action="store_true", help="also print every second")
    a = ap.parse_args(argv)
    rows: dict[int, dict[str, float]] = defaultdict(dict)
    phase_at: dict[int, int] = {}
    t0 = None
    for m in iter_messages(a.log, channels="PROCESS_TABLE|HANDOVER_STATUS", on_problem=lambda p: None):
        if m.msg is None:
            continue
        t = m.log_time_ns * 1e-9
        t0 = t if t0 is None else t0
        s = int(t - t0)
        if m.channel == "HANDOVER_STATUS":
            phase_at[s] = m.msg.phase
        else:
            for p in m.msg.processes:
                rows[s][p.name] = p.cpu_percent
    names = sorted({n for r in rows.values() for n in r})
    short = [n.replace("tactile_", "t_")[:8] for n in names]
    by_phase: dict[int, list[dict[str, float]]] = defaultdict(list)
    ph = -1
    if a.per_second:
        print("   s phase      " + " ".join(f"{x:>8s}" for x in short) + "    total")
    for s in sorted(rows):
        ph = phase_at.get(s, ph)
        by_phase[ph].append(rows[s])
        if a.per_second:
            r = rows[s]
            print(f"{s:4d} {PHASE_NAMES.get(ph, '?'):10s} " + " ".join(f"{r.get(n, 0):8.0f}" for n in names)
                  + f" {sum(r.values()):8.0f}")
    print("\nmean CPU % of a core per phase (seconds sampled)")
    print("phase         n " + " ".join(f"{x:>8s}" for x in short) + "    total")
    for ph in sorted(by_phase):
        rs = by_phase[ph]
        means = [sum(r.get(n, 0.0) for r in rs) / len(rs) for n in names]
        print(f"{PHASE_NAMES.get(ph, '?'):10s} {len(rs):4d} " + " ".join(f"{v:8.1f}" for v in means)
              + f" {sum(means):8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
