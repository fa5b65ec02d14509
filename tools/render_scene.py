#!/usr/bin/env python3
"""Draw what the Foxglove bridge shows, from a log: the 3D scene, the fingertips and the control plots.

    python tools/render_scene.py LOG [--at S] [--out docs/figures/scene.png]

LOG is any MCAP log with the raw channels (a recorded run, or tests/fixtures/handover_scene.mcap).
The log's messages go through gentlegrasp.viz.views.Views exactly as in the bridge and the logger; the
scene and transforms at --at seconds after the first message (default: the last) are drawn with
matplotlib, with the five fingertip previews and their Δ, and μ / setpoint / command / position and
the motor current against its 350 mA line over the whole log. Prints the scene's entity ids.
"""

from __future__ import annotations

import argparse
import base64
import io
import sys
from pathlib import Path

import numpy as np

from gentlegrasp.comms import channels as ch
from gentlegrasp.logs import iter_messages
from gentlegrasp.viz import views as viz


def quat_matrix(q: dict) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix(p: dict) -> np.ndarray:
    """A foxglove.Pose (or a transform's translation + rotation) as a 4x4 matrix."""
    T = np.eye(4)
    pos, rot = (p["position"], p["orientation"]) if "position" in p else (p["translation"], p["rotation"])
    T[:3, :3] = quat_matrix(rot)
    T[:3, 3] = (pos["x"], pos["y"], pos["z"])
    return T


class Frames:
    """base <- ... <- frame, from the views' FrameTransforms."""

    def __init__(self, transforms: dict) -> None:
        self.parent = {t["child_frame_id"]: (t["parent_frame_id"], matrix(t)) for t in transforms["transforms"]}

    def to_base(self, frame: str) -> np.ndarray | None:
        T = np.eye(4)
        for _ in range(10):
            if frame == "base":
                return T
            if frame not in self.parent:
                return None
            frame, P = self.parent[frame]
            T = P @ T
        return None


def collect(path: Path, at_s: float | None):
    views = viz.Views()
    latest: dict[str, dict] = {}
    previews: dict[str, tuple[dict, dict | None]] = {}
    plots: dict[str, list] = {viz.GRASP: [], viz.HAND: []}
    t0 = None
    for m in iter_messages(path):
        t0 = m.log_time_ns if t0 is None else t0
        t = (m.log_time_ns - t0) * 1e-9
        if m.msg is None or not views.wants(m.channel, m.publish_time_ns):
            continue
        for topic, obj in views.feed(m.channel, m.msg, m.publish_time_ns):
            if topic in plots:
                plots[topic].append((t, obj))
            if at_s is not None and t > at_s:
                continue
            latest[topic] = obj
            if topic.endswith("/image"):
                previews[topic.split("/")[3]] = (obj, None)
    for f in list(previews):
        previews[f] = (previews[f][0], latest.get(viz.tactile_annotation_topic(f)))
    return latest, previews, plots


def draw_box(ax, T: np.ndarray, size: dict, color: dict) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    sx, sy, sz = size["x"] / 2, size["y"] / 2, size["z"] / 2
    c = np.array([[x, y, z, 1.0] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]) @ T.T
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    rgba = (color["r"], color["g"], color["b"], max(0.15, color["a"]))
    ax.add_collection3d(Poly3DCollection([[c[i, :3] for i in f] for f in faces], facecolor=rgba,
                                         edgecolor=(0.1, 0.1, 0.1, 0.4), linewidth=0.4))


def draw_scene(ax, scene: dict, frames: Frames, labels: tuple[np.ndarray, np.ndarray] | None = None) -> list[str]:
    """Every entity whose frame is known; texts only inside the box labels = (low, high) (matplotlib does
    not clip 3D text to the axes)."""
    drawn = []
    for e in scene["entities"]:
        F = frames.to_base(e["frame_id"])
        if F is None:
            continue
        drawn.append(e["id"])
        for cube in e.get("cubes", []):
            draw_box(ax, F @ matrix(cube["pose"]), cube["size"], cube["color"])
        for sph in e.get("spheres", []):
            p = (F @ matrix(sph["pose"]))[:3, 3]
            c = sph["color"]
            ax.scatter(*p, s=2500 * sph["size"]["x"], color=(c["r"], c["g"], c["b"]), edgecolor="k", linewidth=0.4,
                       depthshade=False)
        for a in e.get("arrows", []):
            T = F @ matrix(a["pose"])
            n = a["shaft_length"] + a["head_length"]
            d = T[:3, 0] * n
            c = a["color"]
            ax.quiver(*T[:3, 3], *d, color=(c["r"], c["g"], c["b"]), linewidth=1.5,
                      arrow_length_ratio=min(0.5, a["head_length"] / max(n, 1e-6)))
        for tx in e.get("texts", []) if labels is not None else []:
            p = (F @ matrix(tx["pose"]))[:3, 3]
            if np.any(p < labels[0]) or np.any(p > labels[1]) or e["id"] == "status":
                continue
            ax.text(*p, tx["text"], fontsize=7 if e["id"] != "status" else 8, color="k")
    return drawn


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path)
    ap.add_argument("--at", type=float, default=None, help="seconds after the first message (default: the end)")
    ap.add_argument("--out", type=Path, default=Path("docs/figures/scene.png"))
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    latest, previews, plots = collect(args.log, args.at)
    if viz.SCENE not in latest or viz.TF not in latest:
        print(f"render_scene: {args.log} has no scene (no ARM_STATE / HAND_STATE / markers?)", file=sys.stderr)
        return 1
    fig = plt.figure(figsize=(13, 10))
    gs = fig.add_gridspec(3, 5, height_ratios=[3.4, 1.0, 1.4], hspace=0.3, wspace=0.45)
    frames = Frames(latest[viz.TF])
    ax = fig.add_subplot(gs[0, :3], projection="3d")
    drawn = draw_scene(ax, latest[viz.SCENE], frames)
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(-1.05, 0.35)
    ax.set_zlim(0.0, 0.8)
    ax.set_box_aspect((1.0, 1.4, 0.8))
    ax.view_init(elev=24, azim=-50)
    ax.set_title("/viz/scene, /viz/tf: the cell (robot base frame, m)", fontsize=10)
    tcp = frames.to_base("tcp")
    az = fig.add_subplot(gs[0, 3:], projection="3d")
    c = tcp[:3, 3] if tcp is not None else np.array([0.5, 0.0, 0.3])
    lo, hi = c - np.array([0.15, 0.15, 0.1]), c + np.array([0.15, 0.15, 0.2])
    draw_scene(az, latest[viz.SCENE], frames, labels=(lo, hi))
    az.set_xlim(lo[0], hi[0])
    az.set_ylim(lo[1], hi[1])
    az.set_zlim(lo[2], hi[2])
    az.set_box_aspect((1.0, 1.0, 1.0))
    az.view_init(elev=18, azim=-60)
    az.set_title("the handover: hand, markers A and C, BD, palm, object", fontsize=10)
    for a3 in (ax, az):
        a3.tick_params(labelsize=7)
    import matplotlib.image as mpimg

    for i, f in enumerate(ch.FINGERS):
        a = fig.add_subplot(gs[1, i])
        a.axis("off")
        if f in previews:
            img, ann = previews[f]
            a.imshow(mpimg.imread(io.BytesIO(base64.b64decode(img["data"])), format="png"), cmap="gray")
            label = ann["texts"][0]["text"] if ann else ""
            a.set_title(f"{f}  {label}", fontsize=8)
    ag = fig.add_subplot(gs[2, :3])
    g = plots[viz.GRASP]
    if g:
        t = [p[0] for p in g]
        ag.plot(t, [p[1]["mu"] for p in g], label="μ")
        ag.plot(t, [p[1]["setpoint"] for p in g], "--", label="setpoint")
        ag.set_ylabel("μ (mean Δ)")
        ag2 = ag.twinx()
        ag2.plot(t, [p[1]["command"] for p in g], color="tab:green", lw=0.8, label="command (ticks)")
        ag2.plot(t, [p[1]["position"] for p in g], color="tab:red", lw=0.8, label="position (ticks)")
        ag.legend(loc="upper left", fontsize=7)
        ag2.legend(loc="lower right", fontsize=7)
    ag.set_xlabel("s (log time)")
    ag.set_title("/viz/grasp", fontsize=9)
    ah = fig.add_subplot(gs[2, 3:])
    h = plots[viz.HAND]
    if h:
        t = [p[0] for p in h]
        ah.plot(t, [p[1]["current_ma"] for p in h], label="motor current")
        ah.axhline(h[0][1]["warning_ma"], color="tab:orange", ls="--", label=f"{h[0][1]['warning_ma']:.0f} mA")
        ah.set_ylabel("mA")
        ah.yaxis.tick_right()
        ah.yaxis.set_label_position("right")
        ah.legend(fontsize=7)
    ah.set_xlabel("s (log time)")
    ah.set_title("/viz/hand", fontsize=9)
    fig.suptitle(f"What the Foxglove bridge shows: {args.log.name}", fontsize=11)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110, bbox_inches="tight")
    print("entities:", " ".join(drawn))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
