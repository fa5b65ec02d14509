#!/usr/bin/env python3
"""The demo on a busy or slower machine: `bash tools/demo.sh` N times, each beside K CPU-bound processes,
or under tools/slow_machine.py.

    python tools/busy_demo.py --runs 5 --hogs 1
    python tools/busy_demo.py --runs 5 --hogs 0 --slow 3     # as if this machine were 3x slower

Each hog is `python -c "while True: pass"` at normal priority (a user's compile, a browser tab), started
before the demo and killed after it. Prints each run's outcome line, its rates line and how many times
it said "slow (machine busy)" while it ran and the time scale it chose (docs/decisions/0009), then the
tally. Exit code 0 only when every run succeeded.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HOG = "while True: pass"


def run_once(hogs: int, timeout_s: float, extra: list[str], slow: float = 0.0) -> tuple[bool, str]:
    procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
    t0 = time.monotonic()
    thief = [sys.executable, str(ROOT / "tools" / "slow_machine.py"), "--factor", str(slow), "--"] if slow else []
    try:
        p = subprocess.run([*thief, "bash", str(ROOT / "tools" / "demo.sh"), *extra], cwd=ROOT, capture_output=True,
                           text=True, timeout=timeout_s)
        out, code = p.stdout + p.stderr, p.returncode
    except subprocess.TimeoutExpired as exc:
        out, code = (exc.stdout or b"").decode(errors="replace") if isinstance(exc.stdout, bytes) else (
            exc.stdout or ""), -1
    finally:
        for h in procs:
            h.kill()
            h.wait()
    outcome = next((ln.strip() for ln in out.splitlines() if "OUTCOME:" in ln), "no OUTCOME line")
    rates = next((ln.strip() for ln in out.splitlines() if re.search(r"\] +rates\b.*?:", ln)), "")
    scale = re.search(r"the simulation runs at ([\d.]+)x real time", out)
    said = len(re.findall(r"slow \(machine busy\)", out))
    ok = code == 0 and "OUTCOME: success" in outcome
    report = (f"exit {code} in {time.monotonic() - t0:.0f} s: {outcome}\n    {rates}\n"
              f"    'slow (machine busy)' said {said}x; time scale {scale.group(1) if scale else 1}")
    return ok, report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--hogs", type=int, default=1, help="CPU-bound processes beside each run")
    ap.add_argument("--slow", type=float, default=0.0, metavar="F",
                    help="run each demo under tools/slow_machine.py --factor F (as if F times slower)")
    ap.add_argument("--timeout", type=float, default=600.0, help="give up on one run after this long (s)")
    ap.add_argument("demo_args", nargs="*", help="passed on to tools/demo.sh (after --)")
    a = ap.parse_args(argv)
    ok = 0
    for i in range(1, a.runs + 1):
        good, report = run_once(a.hogs, a.timeout, a.demo_args, a.slow)
        ok += good
        print(f"run {i}: {report}", flush=True)
    slower = f", as if {a.slow:g}x slower" if a.slow else ""
    print(f"busy demo: {ok} of {a.runs} succeeded beside {a.hogs} CPU-bound process(es){slower}")
    return 0 if ok == a.runs else 1


if __name__ == "__main__":
    sys.exit(main())
