"""Assemble docs/performance.md from the per-area figure files docs/perf-*.md (each written by its
benchmark's owner, with the machine and the command that produced it).

Usage: python tools/perf_doc.py      (rewrites docs/performance.md)
"""

from __future__ import annotations

from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs"
ORDER = ["tactile", "softhand", "controller", "physics", "arm", "logging", "system", "experiments"]

HEADER = """# Performance

Every figure here was measured by a command in `tools/` on the machine named beside it (this
project's development and CI machine: a 2-core Intel Xeon VM, 24 GiB, Python 3.11, no GPU, usually
shared with other work while measured, so tails are pessimistic). Each section below is kept by the
owner of that area in `docs/perf-<area>.md`; this file is assembled from them by
`python tools/perf_doc.py`. Re-run a section's command to refresh it.

| area | benchmark command |
|---|---|
| tactile (SSIM, renderer, sensor CPU) | `tools/netns.sh python tools/bench_tactile.py` |
| SoftHand serial link | `tools/netns.sh python tools/bench_serial.py` |
| grasp controller loop, latency | `tools/netns.sh python tools/bench_controller.py --priority 50 [--with-system]` |
| physics step cost | `python tools/bench_physics.py` |
| UR emulator, ArUco | `tools/netns.sh python tools/bench_ur_emulator.py --sim-arm`, `python tools/bench_aruco.py` |
| logger, replay | `tools/netns.sh python tools/bench_logger.py all --seconds 10 --both` |
| experiments (batch speed) | `python tools/experiment.py exp1 --trials 5 --mode batch --jobs 2 --out out/exp1` |
| the whole simulated system | `tools/netns.sh python tools/bench_system.py --seconds 40` |
| real-time scheduling (RT throttling) | `python tools/rt_probe.py --seconds 60` |

"""


def main() -> None:
    parts = [HEADER]
    def rank(p: Path) -> tuple[int, str]:
        area = p.stem[len("perf-"):]
        return (ORDER.index(area) if area in ORDER else 99, p.name)

    files = sorted(DOCS.glob("perf-*.md"), key=rank)
    for f in files:
        text = f.read_text().strip()
        lines = text.splitlines()
        if lines and lines[0].startswith("# "):
            lines[0] = "#" + lines[0]  # one level down
        parts.append("\n".join(line if not line.startswith("## ") else "#" + line for line in lines))
        parts.append(f"\n*(from `docs/{f.name}`)*\n")
    (DOCS / "performance.md").write_text("\n".join(parts) + "\n")
    print(f"docs/performance.md: {len(files)} sections")


if __name__ == "__main__":
    main()
