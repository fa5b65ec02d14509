"""How fast this machine is for the simulated system, and how much slower than real time a run should go.

The simulated system is a dozen Python processes whose work is interpreter-bound: small numpy arrays,
struct packing, per-message dispatch. Machines of this project's kind differ up to ~3x in that speed.
A short probe of the same kind of work, timed before anything starts, says how this machine compares
with one on which the whole system keeps real time; a slower machine (or one whose cores are taken by
other work) runs the simulation that much slower than real time (comms/clock.py), so that every
process still gets the CPU its rates need.

    python -m gentlegrasp.system.pace      # this machine's probe, and the scale a run would take
"""

from __future__ import annotations

import math
import time

import numpy as np

# The probe's time (us per round, the best of five windows) up to which the simulated system keeps real
# time: the 2-core Xeon VM of docs/perf-system.md measures 232-268 us and keeps it, at its limit.
REFERENCE_US = 290.0
SCALES = (1.0, 0.75, 0.67, 0.5, 0.33, 0.25, 0.2, 0.15, 0.1)  # run seconds per wall second, in steps
HEADROOM = 0.8  # a slowed run asks for at most this share of what the reference machine gives real time
ROUND_OPS = 200


def _round(v: np.ndarray, acc: float) -> float:
    """One round of the system's kind of work: small-array arithmetic and Python-level bookkeeping."""
    d: dict[str, float] = {}
    for i in range(ROUND_OPS):
        w = v * 0.999 + 0.001
        acc += float(w[i % 6]) * 1e-3 + math.sin(acc)
        d[str(i & 7)] = acc
    return acc + len(d)


def probe_us(window_s: float = 0.1, windows: int = 5) -> float:
    """The machine's time for one round of work, in us: the best of `windows` windows of `window_s`
    each (a window's mean counts the CPU that other work takes; the best skips a one-off stall)."""
    v = np.arange(6, dtype=float)
    acc = 0.0
    _round(v, acc)  # warm
    best = math.inf
    for _ in range(windows):
        n = 0
        t0 = time.perf_counter()
        end = t0 + window_s
        while True:
            acc = _round(v, acc)
            n += 1
            t = time.perf_counter()
            if t >= end:
                break
        best = min(best, (t - t0) / n * 1e6)
    return best


def measure_us(confirm: int = 2) -> float:
    """probe_us(), probed `confirm` more times when it reads slower than the reference, the best kept: a
    busy moment of a shared host shows in one probe, a slow machine in every one."""
    best = probe_us()
    for _ in range(confirm):
        if best <= REFERENCE_US:
            break
        best = min(best, probe_us())
    return best


def choose_scale(measured_us: float, reference_us: float = REFERENCE_US) -> float:
    """The scale for a machine whose probe took `measured_us`: 1 on one at least as fast as the reference,
    else the largest of SCALES that leaves HEADROOM of the CPU that real time takes on the reference
    machine (whose own peaks, the grasp with five sensors in contact, use most of its two cores)."""
    ratio = reference_us / measured_us if measured_us > 0 else 1.0
    if ratio >= 1.0:
        return 1.0
    for s in SCALES:
        if s <= HEADROOM * ratio + 1e-9:
            return s
    return SCALES[-1]


def parse_scale(text: str) -> float | None:
    """A profile's `time_scale`: "auto" (None: probe the machine) or run seconds per wall second."""
    if text.strip().lower() == "auto":
        return None
    try:
        s = float(text)
    except ValueError:
        raise ValueError(f"time_scale must be 'auto' or a number in (0, 1], got {text!r}") from None
    if not SCALES[-1] <= s <= 1.0:
        raise ValueError(f"time_scale must be 'auto' or a number in [{SCALES[-1]}, 1], got {text!r}")
    return s


def main() -> int:
    us = measure_us()
    s = choose_scale(us)
    print(f"probe {us:.0f} us per round (real time up to {REFERENCE_US:.0f} us): a simulated run would go at "
          f"{s:g}x real time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
