"""Tactile benchmarks: SSIM against scikit-image, the TacTip renderer, sensor processes' CPU and rate.

    tools/netns.sh python tools/bench_tactile.py            # everything (~40 s)
    python tools/bench_tactile.py --only ssim,render        # no processes, no netns needed
    python tools/bench_tactile.py --calibrate               # Delta vs indentation table

SSIM: the same TacTip-like frame pairs for both implementations at each size; ms per frame is the
median over repetitions, the ratio is skimage / ours, the difference the largest over the pairs.
Processes: simulated sensors (procs/tactile_sensor.py --source sim) on a private LCM URL, fed SIM_CONTACT
at 100 Hz (every finger pressing 0..2 mm and back, 0.5 Hz); CPU from /proc/<pid>/stat over a 4 s window
after a 3 s warm-up; the rate from the capture utimes received in the window.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from gentlegrasp.sim.camera import sim_preprocess_config, sim_sensor_config
from gentlegrasp.sim.tactip import Contact, TacTipConfig, TacTipRenderer
from gentlegrasp.system.hostinfo import cpu_model
from gentlegrasp.tactile.ssim import Deformation, ssim
from gentlegrasp.vision.camera import Preprocess, PreprocessConfig

ROOT = Path(__file__).resolve().parent.parent

SIZES = ((256, 256), (640, 480), (1920, 1080))


def _timeit(fn, reps: int) -> float:
    """Median seconds per call."""
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def frame_pairs(width: int, height: int, n: int = 3, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(frame, reference) pairs of rendered TacTip images at this size: touched vs untouched."""
    rng = np.random.default_rng(seed)
    if (width, height) == (256, 256):
        tip = TacTipConfig()
        pp = Preprocess(sim_preprocess_config(tip, size=256))
    else:  # the raw frame of a camera of this size, no resize
        tip = TacTipConfig().for_native(width, height)
        pp = Preprocess(PreprocessConfig(size=None))
    r = TacTipRenderer(tip)
    ref = pp(r.render(Contact(), rng))
    return [(pp(r.render(Contact(0.4 + 1.2 * i, 0.2 * i, -0.1 * i), rng)), ref) for i in range(n)]


def baseline_ssim(a: np.ndarray, b: np.ndarray) -> float:
    """The baseline: skimage's formula with cv2.boxFilter in float64, nothing cached or reused."""
    import cv2

    x, y = a.astype(np.float64), b.astype(np.float64)
    k = (7, 7)
    ux, uy = cv2.boxFilter(x, -1, k), cv2.boxFilter(y, -1, k)
    uxx, uyy, uxy = cv2.boxFilter(x * x, -1, k), cv2.boxFilter(y * y, -1, k), cv2.boxFilter(x * y, -1, k)
    cn = 49 / 48
    vx, vy, vxy = cn * (uxx - ux * ux), cn * (uyy - uy * uy), cn * (uxy - ux * uy)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    s = (2 * ux * uy + c1) * (2 * vxy + c2) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return float(s[3:-3, 3:-3].mean())


def bench_ssim() -> list[dict]:
    """Interleaved: each round times skimage once and every backend three times, so all see the same load."""
    from skimage.metrics import structural_similarity

    from gentlegrasp.tactile.ssim import available_backends

    rows = []
    for w, h in SIZES:
        pairs = frame_pairs(w, h)
        big = w * h > 1e6
        a, b = pairs[0]
        backends = available_backends()
        ds = {be: Deformation(b, be) for be in backends}
        diff = {be: max(abs(ssim(x, y, be) - structural_similarity(x, y, data_range=255)) for x, y in pairs)
                for be in backends}
        t_sk: list[float] = []
        t_us: dict[str, list[float]] = {be: [] for be in backends}
        t_once: dict[str, list[float]] = {be: [] for be in backends}
        t_base: list[float] = []
        base_diff = max(abs(baseline_ssim(x, y) - structural_similarity(x, y, data_range=255)) for x, y in pairs)
        for _ in range(5 if big else 30):
            t = time.perf_counter()
            structural_similarity(a, b, data_range=255)
            t_sk.append(time.perf_counter() - t)
            t = time.perf_counter()
            baseline_ssim(a, b)
            t_base.append(time.perf_counter() - t)
            for be, d in ds.items():
                for _ in range(3):
                    t = time.perf_counter()
                    d.ssim(a)
                    t_us[be].append(time.perf_counter() - t)
                t = time.perf_counter()
                ssim(a, b, be)
                t_once[be].append(time.perf_counter() - t)
        sk = statistics.median(t_sk)
        base = statistics.median(t_base)
        rows.append(dict(size=f"{w}x{h}", backend="baseline: cv2 float64", skimage_ms=sk * 1e3, ours_ms=base * 1e3,
                         ratio=sk / base, oneshot_ms=base * 1e3, max_diff=base_diff))
        for be in backends:
            us = statistics.median(t_us[be])
            rows.append(dict(size=f"{w}x{h}", backend=be, skimage_ms=sk * 1e3, ours_ms=us * 1e3, ratio=sk / us,
                             oneshot_ms=statistics.median(t_once[be]) * 1e3, max_diff=diff[be]))
    return rows


def bench_render() -> list[dict]:
    rows = []
    for rings in (8, 10):
        tip = TacTipConfig(rings=rings)
        r = TacTipRenderer(tip)
        pp = Preprocess(sim_preprocess_config(tip))
        rng = np.random.default_rng(1)
        # touched: the contact changes every frame (as SIM_CONTACT does), so the pins are drawn each time;
        # untouched: the same contact, so the renderer reuses its drawn pins (only light and noise are new)
        cs = [Contact(1.5, 0.2, -0.1, 0.3, 0.0), Contact(1.5, 0.2, -0.1, 0.3, 0.001)]
        it = iter(range(1 << 30))
        t_r = _timeit(lambda r=r, rng=rng, cs=cs, it=it: r.render(cs[next(it) % 2], rng), 100)
        t_rp = _timeit(lambda r=r, pp=pp, rng=rng, cs=cs, it=it: pp(r.render(cs[next(it) % 2], rng)), 100)
        t_u = _timeit(lambda r=r, rng=rng: r.render(Contact(), rng), 100)
        rows.append(dict(pins=tip.n_pins, native=f"{tip.native_size[0]}x{tip.native_size[1]}",
                         render_ms=t_r * 1e3, render_preprocess_ms=t_rp * 1e3, untouched_render_ms=t_u * 1e3))
        # as the sensor process runs: rendered at the sensor image's size (sim_sensor_config), then SSIM
        small, spp = sim_sensor_config(tip)
        rs, pps = TacTipRenderer(small), Preprocess(spp)
        d = Deformation(pps(rs.render(Contact(), rng)))
        frame = lambda rs=rs, pps=pps, d=d, rng=rng, cs=cs, it=it: d(pps(rs.render(cs[next(it) % 2], rng)))  # noqa: E731
        rows[-1]["sensor_frame_ms"] = _timeit(frame, 100) * 1e3
        rows[-1]["sensor_frame_cold_ms"] = _cpu_per_call(frame, 60, gap_s=1 / 30) * 1e3
    return rows


def _cpu_per_call(fn, n: int, gap_s: float) -> float:
    """CPU seconds per call when the process sleeps gap_s between calls (as a 30 Hz sensor does): the
    caches are cold at every call."""
    fn()
    total = 0.0
    for _ in range(n):
        time.sleep(gap_s)
        t = time.process_time()
        fn()
        total += time.process_time() - t
    return total / n


# -- processes ---------------------------------------------------------------------------------------

def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_processes(fingers: list[str], warmup_s: float = 3.0, window_s: float = 4.0) -> list[dict]:
    """Run simulated sensors for these fingers; CPU % each and achieved rate over the window."""
    import gentlegrasp_msgs as msgs
    from gentlegrasp.comms import channels
    from gentlegrasp.comms.bus import Bus

    url = f"udpm://239.255.76.67:{21000 + os.getpid() % 5000}?ttl=0"
    env = dict(os.environ, LCM_DEFAULT_URL=url, PYTHONUNBUFFERED="1")
    procs = {f: subprocess.Popen([sys.executable, "-m", "procs.tactile_sensor", "--finger", f,
                                  "--seed", "1", "--log-level", "WARNING"], env=env, cwd=ROOT,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for f in fingers}
    bus = Bus(url)
    got: dict[str, list[int]] = {f: [] for f in fingers}
    measuring = [False]

    def on_state(msg, ch, _recv):
        if measuring[0]:
            got[channels.FINGERS[msg.finger]].append(msg.utime)

    bus.subscribe("TACTILE_(THUMB|INDEX|MIDDLE|RING|LITTLE)", msgs.tactile_state_t, on_state, queue=500)
    contact = msgs.sim_contact_t()
    contact.fingers = [msgs.sim_finger_contact_t() for _ in range(5)]

    def run_for(seconds: float) -> None:
        """Handle the bus and play the world's part: SIM_CONTACT at 100 Hz, fingers pressing 0..2 mm at 0.5 Hz."""
        end = time.monotonic() + seconds
        next_pub = time.monotonic()
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_pub:
                next_pub += 0.01
                depth = 1.0 - math.cos(math.pi * now)
                for f in contact.fingers:
                    f.in_contact, f.indentation_mm, f.force_n = depth > 0.01, depth, 0.4 * depth**1.5
                contact.utime = int(time.time() * 1e6)
                bus.publish(channels.SIM_CONTACT, contact)
            bus.handle(max(0.0, next_pub - time.monotonic()))

    try:
        run_for(warmup_s)
        cpu0 = {f: _cpu_s(p.pid) for f, p in procs.items()}
        t0 = time.monotonic()
        measuring[0] = True
        run_for(window_s)
        measuring[0] = False
        elapsed = time.monotonic() - t0
        cpu1 = {f: _cpu_s(p.pid) for f, p in procs.items()}
    finally:
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        bus.close()
    rows = []
    for f in fingers:
        ut = got[f]
        rate = (len(ut) - 1) / ((ut[-1] - ut[0]) * 1e-6) if len(ut) > 2 else 0.0
        rows.append(dict(finger=f, cpu_percent=100 * (cpu1[f] - cpu0[f]) / elapsed, rate_hz=rate, frames=len(ut)))
    return rows


# -- calibration ---------------------------------------------------------------------------------------

CAL_POINTS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 2.75,
              3.0, 3.5, 4.0, 5.0, 6.0)


def calibration_table(points=CAL_POINTS, frames: int = 8, seed: int = 7, x: float = 0.0, y: float = 0.0,
                      config: TacTipConfig | None = None) -> list[tuple[float, float, float]]:
    """(indentation mm, mean Delta, sd) for the sensor as the process runs it: reference = mean of 5 frames."""
    tip = config or TacTipConfig()
    r = TacTipRenderer(tip)
    pp = Preprocess(sim_preprocess_config(tip))
    rng = np.random.default_rng(seed)
    frames0 = [pp(r.render(Contact(), rng)) for _ in range(5)]
    ref = np.rint(np.mean(np.stack(frames0), axis=0, dtype=np.float32)).astype(np.uint8)
    d = Deformation(ref)
    out = []
    for p in points:
        vals = [d(pp(r.render(Contact(p, x, y), rng))) for _ in range(frames)]
        out.append((p, float(np.mean(vals)), float(np.std(vals))))
    return out


def _table(rows: list[dict]) -> str:
    keys = list(rows[0])
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) and abs(v) < 1e-3 else (f"{v:.2f}" if isinstance(v, float) else str(v))  # noqa: E501, E731
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="ssim,render,process,processes",
                    help="comma list of: ssim, render, process (one sensor), processes (five)")
    ap.add_argument("--calibrate", action="store_true", help="print the Delta-indentation table and exit")
    args = ap.parse_args(argv)
    if args.calibrate:
        from gentlegrasp.sim.tactip import skin_force_n

        print("| indentation (mm) | force (N) | Delta mean | Delta sd |\n|---|---|---|---|")
        for p, m, s in calibration_table():
            print(f"| {p:.2f} | {skin_force_n(p):.3f} | {m:.4f} | {s:.4f} |")
        return 0
    parts = set(args.only.split(","))
    print(f"machine: {os.cpu_count()} cores, {cpu_model()}; load average {os.getloadavg()[0]:.2f} at start")
    if "ssim" in parts:
        print("\n## SSIM (median ms per frame; ours = Deformation with the reference's statistics cached,"
              " oneshot = ssim(image, reference))\n")
        print(_table(bench_ssim()))
    if "render" in parts:
        print("\n## TacTip renderer (ms per frame)\n")
        print(_table(bench_render()))
    if parts & {"process", "processes"} and os.environ.get("GG_IN_NETNS") != "1":
        print("\nprocess benchmarks open LCM: run this under tools/netns.sh", file=sys.stderr)
        return 2
    if "process" in parts:
        print("\n## One simulated sensor process at 30 Hz\n")
        print(_table(bench_processes(["index"])))
    if "processes" in parts:
        from gentlegrasp.comms.channels import FINGERS

        print("\n## Five simulated sensor processes at 30 Hz\n")
        rows = bench_processes(list(FINGERS))
        print(_table(rows))
        print(f"\ntotal CPU {sum(r['cpu_percent'] for r in rows):.1f} % of one core")
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 0



if __name__ == "__main__":
    sys.exit(main())
