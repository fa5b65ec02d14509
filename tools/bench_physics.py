"""Step cost of the physics: SoftHand plant alone and the whole world, per simulated millisecond.

    python tools/bench_physics.py
"""

from __future__ import annotations

import math
import os
import statistics
import time

from gentlegrasp.sim.objects import object_by_id
from gentlegrasp.sim.plant import ScriptedObject, SoftHandPlant
from gentlegrasp.sim.world import HandMotion, World
from gentlegrasp.system.hostinfo import cpu_model


def per_step_us(fn, steps: int = 2000, reps: int = 3) -> float:
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        for k in range(steps):
            fn(k)
        out.append((time.perf_counter() - t) / steps * 1e6)
    return statistics.median(out)


def main() -> int:
    print(f"machine: {os.cpu_count()} cores, {cpu_model()}; load {os.getloadavg()[0]:.1f}\n")
    print("| case | us per 1 ms step | x real time |\n|---|---|---|")
    rows = []
    p = SoftHandPlant()
    p.activate(True)
    p.set_reference(19000)
    rows.append(("plant, empty hand, closing", per_step_us(lambda k: p.step(0.001))))
    p = SoftHandPlant(contact=ScriptedObject([0.5] * 5, 3.0))
    p.activate(True)
    p.set_reference(0.56 * 19000)
    p.step(1.5)
    rows.append(("plant, holding an object", per_step_us(lambda k: p.step(0.001))))
    w = World(object_by_id(28), seed=1)
    w.place_in_hand()
    w.plant.activate(True)
    w.plant.set_reference(9600)
    w.step(1.5)
    rows.append(("world, apple held, palm up", per_step_us(lambda k: w.step(0.001))))
    rows.append(("world, apple held, turning",
                 per_step_us(lambda k: w.step(0.001, HandMotion.turned_about_x(math.pi * (k % 2000) / 2000)))))
    rows.append(("world + finger_contacts() every step", per_step_us(lambda k: (w.step(0.001), w.finger_contacts()))))
    for name, us in rows:
        print(f"| {name} | {us:.0f} | {1000 / us:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
