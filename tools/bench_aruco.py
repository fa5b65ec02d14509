"""Benchmark the simulated ArUco camera and tracker: render, detect + pose + BD per frame, and the
pose error against ground truth by distance (default geometry: 640x480, f = 600 px, 5 cm markers).

    python tools/bench_aruco.py [--frames 60]

No LCM, no processes: a few seconds.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from gentlegrasp.arm import ur5
from gentlegrasp.handover import geometry as ho
from gentlegrasp.handover.tracker import Tracker
from gentlegrasp.sim.aruco_render import MarkerRenderer
from gentlegrasp.system.hostinfo import cpu_model
from gentlegrasp.vision.aruco import OPENCV_THRESHOLD_WINDOWS, CameraModel, parse_threshold_windows

ROOT = Path(__file__).resolve().parent.parent


def facing(rng: np.random.Generator, z: float, tilt_deg: float) -> np.ndarray:
    t = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.15, 0.15) * z, z])
    axis = rng.normal(size=3)
    axis[2] = 0
    axis /= np.linalg.norm(axis)
    R = (ur5.rotvec_to_matrix(axis * math.radians(tilt_deg)) @ ur5.rotvec_to_matrix([math.pi, 0, 0])
         @ ur5.rotvec_to_matrix([0, 0, rng.uniform(-math.pi, math.pi)]))
    return ur5.transform(R, t)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--supersample", type=int, default=3, help="the renderer's supersampling (the sim profile uses 2)")
    ap.add_argument("--threshold-windows", type=parse_threshold_windows, default=OPENCV_THRESHOLD_WINDOWS,
                    metavar="N|MIN,MAX,STEP", help="the detector's adaptive threshold windows (the sim profile uses 7)")
    args = ap.parse_args()
    cam = CameraModel()
    r = MarkerRenderer(cam, supersample=args.supersample, noise_sigma=2.0, seed=0)
    tr = Tracker(cam.K, cam.dist, threshold_windows=args.threshold_windows)
    side = tr.length  # markers as large as the tracker expects them
    rng = np.random.default_rng(0)
    render_ms, proc_ms = [], []
    for k in range(args.frames):
        z = rng.uniform(0.8, 1.1)
        T_a = facing(rng, z, 25)
        T_a[0, 3] = -0.12
        T_c = facing(rng, z, 25)
        T_c[0, 3] = 0.12
        t0 = time.perf_counter()
        img = r.render([(ho.MARKER_A_ID, T_a, side), (ho.MARKER_C_ID, T_c, side)])
        t1 = time.perf_counter()
        tr.filter.reset()
        tr.process(img, 1_000_000 + k, now=1_000_000 + k)
        t2 = time.perf_counter()
        render_ms.append(1e3 * (t1 - t0))
        proc_ms.append(1e3 * (t2 - t1))
    print(f"render 640x480 (x{args.supersample} supersampled, 2 markers): "
          f"median {statistics.median(render_ms):.1f} ms, max {max(render_ms):.1f} ms")
    print(f"threshold windows (min, max, step) {args.threshold_windows}")
    print(f"tracker.process (detect + 2 poses + BD + filter): median {statistics.median(proc_ms):.1f} ms, "
          f"max {max(proc_ms):.1f} ms")
    print(f"pose error of one {side * 100:g} cm marker, tilt 15-45 deg, noise sigma 2 (translation mm / rotation deg):")
    for lo, hi in ((0.3, 0.5), (0.5, 0.7), (0.7, 0.9), (0.9, 1.1), (1.1, 1.5), (1.5, 2.0)):
        te, re = [], []
        for _ in range(40):
            T = facing(rng, rng.uniform(lo, hi), rng.uniform(15, 45))
            found = tr.detect(r.render([(1, T, side)]))
            if not found:
                continue
            T_est = found[0][2]
            te.append(1e3 * np.linalg.norm(T_est[:3, 3] - T[:3, 3]))
            re.append(ho.rotation_error_deg(T_est[:3, :3], T[:3, :3]))
        print(f"  {lo:.1f}-{hi:.1f} m: detected {len(te)}/40, translation median {statistics.median(te):.1f} "
              f"p95 {np.percentile(te, 95):.1f} max {max(te):.1f} mm; rotation median {statistics.median(re):.2f} "
              f"max {max(re):.2f} deg")
    print(f"machine: {os.cpu_count()} cpus, {cpu_model()}, load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
