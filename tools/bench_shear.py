#!/usr/bin/env python3
"""Benchmark: the pins' displacement field per TacTip frame (gentlegrasp.tactile.shear), against its budget.

    python tools/bench_shear.py [--size 256] [--frames 3000] [--budget-ms 0.5]

Renders simulated mini-TacTip frames at the sensor's image size (a press with a shear that grows, as a
load coming on), then measures ShearSensor.on_reading on them over and over: the work a sensor process
adds per frame for TACTILE_SHEAR_<FINGER>. CPU time per frame is the thread's own (CLOCK_THREAD_CPUTIME_ID),
so other work on the machine inflates it less than wall time; both are printed. A frame without contact
(the sensor's Delta below its threshold) is not measured at all: that cost is printed too. Exit 1 when the
mean CPU time of a frame in contact is over the budget (the five sensors share two cores with the system).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import cv2
import numpy as np

from gentlegrasp.sim.camera import sim_preprocess_config
from gentlegrasp.sim.tactip import NO_CONTACT, Contact, TacTipConfig, TacTipRenderer
from gentlegrasp.system.hostinfo import cpu_model
from gentlegrasp.tactile.shear import ShearConfig, ShearSensor
from gentlegrasp.tactile.ssim import Deformation
from gentlegrasp.vision.camera import Preprocess


def frames(size: int, n: int, seed: int = 1) -> tuple[np.ndarray, list[np.ndarray]]:
    tip = TacTipConfig()
    renderer = TacTipRenderer(tip)
    pre = Preprocess(sim_preprocess_config(tip, size))
    rng = np.random.default_rng(seed)
    ref = np.rint(np.mean([pre(renderer.render(NO_CONTACT, rng)).astype(np.float32) for _ in range(5)],
                          axis=0)).astype(np.uint8)
    out = []
    for k in range(n):  # 2.3 mm (the setpoint) off-centre, shear growing to 0.6 mm and back
        s = 0.6 * abs(((k % 60) - 30) / 30.0)
        out.append(pre(renderer.render(Contact(2.3 + 0.2 * (k % 7) / 7, 0.3, 0.2, s, 0.1 * s), rng)))
    return ref, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--size", type=int, default=256, help="sensor image side, px (the sensor's: 256)")
    ap.add_argument("--frames", type=int, default=3000, help="frames measured")
    ap.add_argument("--distinct", type=int, default=60, help="distinct rendered frames cycled through")
    ap.add_argument("--budget-ms", type=float, default=0.5, help="CPU budget per frame in contact")
    ap.add_argument("--downsample", type=int, default=1, help="ShearConfig.downsample")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    ref, imgs = frames(a.size, a.distinct)
    sensor = ShearSensor(ShearConfig(downsample=a.downsample))
    sensor.on_reading(imgs[0], 1, True, ref, 1)  # the reference's pins, once
    cpu, wall = [], []
    for k in range(a.frames):
        img = imgs[k % len(imgs)]
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        r = sensor.on_reading(img, (k + 2) * 33_333, True, ref, 1)
        cpu.append((time.thread_time_ns() - c0) * 1e-6)
        wall.append((time.perf_counter_ns() - w0) * 1e-6)
    idle = []
    for k in range(1000):
        c0 = time.thread_time_ns()
        sensor.on_reading(imgs[0], (a.frames + k + 2) * 33_333, False, ref, 1)
        idle.append((time.thread_time_ns() - c0) * 1e-6)
    d = Deformation(ref)
    ssim = []
    for k in range(300):
        c0 = time.thread_time_ns()
        d(imgs[k % len(imgs)])
        ssim.append((time.thread_time_ns() - c0) * 1e-6)

    def line(name, v):
        v = sorted(v)
        return (f"{name:34s} mean {statistics.fmean(v):.3f}  p50 {v[len(v) // 2]:.3f}  "
                f"p99 {v[int(0.99 * (len(v) - 1))]:.3f} ms")

    print(f"bench_shear: {a.size}x{a.size} sensor image, {a.frames} frames in contact, {len(imgs)} distinct; "
          f"{os.cpu_count()} cores ({cpu_model()}), load average {os.getloadavg()[0]:.1f}")
    print(line("pins + shear, frame in contact, CPU", cpu))
    print(line("pins + shear, frame in contact, wall", wall))
    print(line("frame without contact (not measured)", idle))
    print(line("for scale: SSIM (opencv) of a frame", ssim))
    print(f"last reading: {r.pins} pins found, {r.pressed} pressed, shear ({r.shear_x:.3f}, {r.shear_y:.3f}) pitches")
    mean = statistics.fmean(cpu)
    ok = mean <= a.budget_ms
    print(f"budget {a.budget_ms:.2f} ms per frame in contact: {'within' if ok else 'OVER'} ({mean:.3f} ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
