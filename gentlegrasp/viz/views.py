"""Foxglove views of the bus: the cell as a 3D scene, the fingertips as images, the control loop as plots.

Pure (no bus, no clock, no Foxglove package): `Views.feed(channel, msg, t_ns)` takes decoded LCM
messages in arrival order and returns the derived messages as plain JSON objects in Foxglove's
well-known schemas (foxglove.FrameTransforms, SceneUpdate, CompressedImage, ImageAnnotations, Log)
or in this project's plot schemas. The live bridge (tools/foxglove_bridge.py) publishes them over
Foxglove's WebSocket protocol and the logger writes them into the MCAP log (JSON encoding,
jsonschema schemas), so a live session and a recorded log show the same scene and plots with the
same layout (docs/foxglove-layout.json). docs/foxglove.md lists every topic.

Rates are bounded per view: a 1 kHz channel becomes a 50 Hz plot, the transforms 20 Hz, the scene
5 Hz (the bridge: 100, 30 and 10 Hz), so the views cost a bounded share of any traffic. They are decided on
t_ns, the message's own time (its utime, as the logger's publish_time; the receive time only for a
message without one): messages that arrive in bursts still give evenly spaced samples, and a log and
a live session give the same views. A time more than a second before the last one (a sender's clock
stepped back) restarts the spacing instead of silencing a view.
`Views.wants(channel, t_ns)` says whether a message would produce or change anything, so that a
caller decodes only those.

Frames: `base` (robot base = world), `camera` (OpenCV optical frame, docs/handover.md), `tcp`
(the arm's TCP from ARM_STATE; SIM_ARM when no ARM_STATE has arrived), `finger_<name>` (each finger
hinged on the palm, turned by the hand's closure), `marker_A` / `marker_C` (as the tracker saw them),
`object` (the simulated object). The hand drawn is schematic: a palm and five fingers whose bend
follows the motor position.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.arm.ur5 import pose_to_matrix
from gentlegrasp.comms import channels as ch
from gentlegrasp.grasp.control import MODE_NAMES, REF_MAX_TICKS, SAFETY_NAMES
from gentlegrasp.hand.safety import HandSafetyConfig
from gentlegrasp.handover import geometry as ho
from gentlegrasp.handover.executive import ExecutiveConfig
from gentlegrasp.node.runtime import STATE_NAMES

# -- topics ------------------------------------------------------------------------------------
TF = "/viz/tf"
SCENE = "/viz/scene"
GRASP = "/viz/grasp"
HAND = "/viz/hand"
HANDOVER = "/viz/handover"
HEALTH = "/viz/health"
LOG = "/viz/log"


def tactile_image_topic(finger: str) -> str:
    return f"/viz/tactile/{finger}/image"


def tactile_annotation_topic(finger: str) -> str:
    return f"/viz/tactile/{finger}/annotations"


# -- JSON schemas --------------------------------------------------------------------------------
# Foxglove recognises a well-known schema by its name (foxglove.X); the JSON Schemas below describe
# the fields this module writes, with Foxglove's field names (tests check them against the
# foxglove-sdk's own message types).

NUM: dict[str, Any] = {"type": "number"}
INT: dict[str, Any] = {"type": "integer"}
STR: dict[str, Any] = {"type": "string"}
BOOL: dict[str, Any] = {"type": "boolean"}
BYTES: dict[str, Any] = {"type": "string", "contentEncoding": "base64"}


def _obj(title: str, description: str = "", **props: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"title": title, "type": "object", "properties": props}
    if description:
        out["description"] = description
    return out


def _arr(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(title: str, **values: int) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": k, "const": v} for k, v in values.items()]}


NSEC: dict[str, Any] = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
TIME = _obj("time", sec={"type": "integer", "minimum": 0}, nsec=NSEC)
DURATION = _obj("duration", sec=INT, nsec=NSEC)
VECTOR3 = _obj("foxglove.Vector3", x=NUM, y=NUM, z=NUM)
POINT2 = _obj("foxglove.Point2", x=NUM, y=NUM)
POINT3 = _obj("foxglove.Point3", x=NUM, y=NUM, z=NUM)
QUATERNION = _obj("foxglove.Quaternion", x=NUM, y=NUM, z=NUM, w=NUM)
POSE = _obj("foxglove.Pose", position=VECTOR3, orientation=QUATERNION)
COLOR = _obj("foxglove.Color", r=NUM, g=NUM, b=NUM, a=NUM)
KEY_VALUE = _obj("foxglove.KeyValuePair", key=STR, value=STR)
FRAME_TRANSFORM = _obj("foxglove.FrameTransform", "A transform between two reference frames in 3D space",
                       timestamp=TIME, parent_frame_id=STR, child_frame_id=STR, translation=VECTOR3,
                       rotation=QUATERNION)
FRAME_TRANSFORMS = _obj("foxglove.FrameTransforms", "An array of FrameTransform messages",
                        transforms=_arr(FRAME_TRANSFORM))
CUBE = _obj("foxglove.CubePrimitive", pose=POSE, size=VECTOR3, color=COLOR)
SPHERE = _obj("foxglove.SpherePrimitive", pose=POSE, size=VECTOR3, color=COLOR)
CYLINDER = _obj("foxglove.CylinderPrimitive", pose=POSE, size=VECTOR3, bottom_scale=NUM, top_scale=NUM, color=COLOR)
ARROW = _obj("foxglove.ArrowPrimitive", pose=POSE, shaft_length=NUM, shaft_diameter=NUM, head_length=NUM,
             head_diameter=NUM, color=COLOR)
LINE = _obj("foxglove.LinePrimitive", type=_enum("foxglove.LinePrimitiveLineType", LINE_STRIP=0, LINE_LOOP=1,
                                                 LINE_LIST=2),
            pose=POSE, thickness=NUM, scale_invariant=BOOL, points=_arr(POINT3), color=COLOR, colors=_arr(COLOR),
            indices=_arr(INT))
TEXT = _obj("foxglove.TextPrimitive", pose=POSE, billboard=BOOL, font_size=NUM, scale_invariant=BOOL, color=COLOR,
            text=STR)
ENTITY = _obj("foxglove.SceneEntity", timestamp=TIME, frame_id=STR, id=STR, lifetime=DURATION, frame_locked=BOOL,
              metadata=_arr(KEY_VALUE), arrows=_arr(ARROW), cubes=_arr(CUBE), spheres=_arr(SPHERE),
              cylinders=_arr(CYLINDER), lines=_arr(LINE), texts=_arr(TEXT))
DELETION = _obj("foxglove.SceneEntityDeletion", timestamp=TIME,
                type=_enum("foxglove.SceneEntityDeletionType", MATCHING_ID=0, ALL=1), id=STR)
SCENE_UPDATE = _obj("foxglove.SceneUpdate", "An update to the entities displayed in a 3D scene",
                    deletions=_arr(DELETION), entities=_arr(ENTITY))
COMPRESSED_IMAGE = _obj("foxglove.CompressedImage", "A compressed image", timestamp=TIME, frame_id=STR, data=BYTES,
                        format=STR)
TEXT_ANNOTATION = _obj("foxglove.TextAnnotation", timestamp=TIME, position=POINT2, text=STR, font_size=NUM,
                       text_color=COLOR, background_color=COLOR)
IMAGE_ANNOTATIONS = _obj("foxglove.ImageAnnotations", "Array of annotations for a 2D image",
                         texts=_arr(TEXT_ANNOTATION))
LOG_LEVEL = _enum("foxglove.LogLevel", UNKNOWN=0, DEBUG=1, INFO=2, WARNING=3, ERROR=4, FATAL=5)
LOG_MSG = _obj("foxglove.Log", "A log message", timestamp=TIME, level=LOG_LEVEL, message=STR, name=STR, file=STR,
               line=INT)

GRASP_PLOT = _obj(
    "gentlegrasp.viz.grasp", "The grasp controller, decimated from GRASP_STATE (1 kHz)",
    timestamp=TIME, mu=NUM, setpoint=NUM, error=NUM, command=NUM, position=NUM,
    deformation=_arr(NUM), stable=BOOL, epsilon=INT, mode=INT, mode_name=STR, safety=INT, safety_name=STR,
    settle_time_s=NUM,
)
HAND_PLOT = _obj(
    "gentlegrasp.viz.hand", "The SoftHand driver, decimated from HAND_STATE: motor current against its limits",
    timestamp=TIME, current_ma=NUM, warning_ma=NUM, hard_limit_ma=NUM, position=NUM, reference=NUM,
    current_level=INT, command_fresh=BOOL,
)
HANDOVER_PLOT = _obj(
    "gentlegrasp.viz.handover", "The executive's handover phase (HANDOVER_STATUS)",
    timestamp=TIME, trial=INT, phase=INT, phase_name=STR, outcome=INT, detail=STR,
)
PROCESS_ROW = _obj(
    "gentlegrasp.viz.process", name=STR, state=STR, heartbeat=STR, detail=STR, pid=INT, restarts=INT,
    heartbeat_age_s=NUM, cpu_percent=NUM, rss_mb=NUM, errors=INT,
)
HEALTH_TABLE = _obj(
    "gentlegrasp.viz.health", "Every supervised process: PROCESS_TABLE with each one's latest HEARTBEAT",
    timestamp=TIME, host=STR, profile=STR, processes=_arr(PROCESS_ROW),
)

SCHEMAS: dict[str, dict[str, Any]] = {
    s["title"]: s for s in (FRAME_TRANSFORMS, SCENE_UPDATE, COMPRESSED_IMAGE, IMAGE_ANNOTATIONS, LOG_MSG,
                            GRASP_PLOT, HAND_PLOT, HANDOVER_PLOT, HEALTH_TABLE)
}


def topics() -> dict[str, str]:
    """Every view topic and its schema name."""
    out = {TF: FRAME_TRANSFORMS["title"], SCENE: SCENE_UPDATE["title"], GRASP: GRASP_PLOT["title"],
           HAND: HAND_PLOT["title"], HANDOVER: HANDOVER_PLOT["title"], HEALTH: HEALTH_TABLE["title"],
           LOG: LOG_MSG["title"]}
    for f in ch.FINGERS:
        out[tactile_image_topic(f)] = COMPRESSED_IMAGE["title"]
        out[tactile_annotation_topic(f)] = IMAGE_ANNOTATIONS["title"]
    return out


# -- small geometry helpers ------------------------------------------------------------------------


def time_of(utime: int) -> dict[str, int]:
    utime = max(0, int(utime))
    return {"sec": utime // 1_000_000, "nsec": (utime % 1_000_000) * 1000}


def vec(v: Iterable[float]) -> dict[str, float]:
    """Metres to 0.1 mm: more digits only make the JSON longer."""
    x, y, z = (round(float(a), 4) for a in v)
    return {"x": x, "y": y, "z": z}


def quat_of(R: np.ndarray) -> dict[str, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    m = np.asarray(R, dtype=float)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    return {"x": round(x / n, 6), "y": round(y / n, 6), "z": round(z / n, 6), "w": round(w / n, 6)}


IDENTITY_Q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def pose(position: Iterable[float] = (0.0, 0.0, 0.0), R: np.ndarray | None = None) -> dict[str, Any]:
    return {"position": vec(position), "orientation": IDENTITY_Q if R is None else quat_of(R)}


def color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": round(float(r), 3), "g": round(float(g), 3), "b": round(float(b), 3), "a": round(float(a), 3)}


def rot_x_to(d: Iterable[float]) -> np.ndarray:
    """A rotation taking +x onto the direction d (Foxglove arrows point along +x)."""
    dx, dy, dz = (float(a) for a in d)
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n < 1e-12:
        return np.eye(3)
    x = (dx / n, dy / n, dz / n)
    h = (0.0, 0.0, 1.0) if abs(x[2]) < 0.9 else (0.0, 1.0, 0.0)
    y = (h[1] * x[2] - h[2] * x[1], h[2] * x[0] - h[0] * x[2], h[0] * x[1] - h[1] * x[0])
    ny = math.sqrt(y[0] ** 2 + y[1] ** 2 + y[2] ** 2)
    y = (y[0] / ny, y[1] / ny, y[2] / ny)
    z = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
    return np.array([[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _finite(v: float) -> float:
    return float(v) if math.isfinite(v) else 0.0


def transform(parent: str, child: str, utime: int, T: np.ndarray) -> dict[str, Any]:
    T = np.asarray(T, dtype=float)
    return {"timestamp": time_of(utime), "parent_frame_id": parent, "child_frame_id": child,
            "translation": vec(T[:3, 3]), "rotation": quat_of(T[:3, :3])}


def deformation_color(delta: float, contact: bool) -> dict[str, float]:
    """White (no deformation) to red (Δ = 0.2 and more); contact is fully opaque."""
    s = min(1.0, max(0.0, delta / 0.2))
    return color(1.0, 1.0 - 0.85 * s, 1.0 - 0.85 * s, 1.0 if contact else 0.8)


OBJECT_STATES = {getattr(msgs.sim_object_t, n): n.lower() for n in
                 ("ON_OPERATOR", "IN_HAND", "SLIPPING", "FALLING", "DROPPED", "DEPOSITED", "ON_TABLE")}
OBJECT_COLORS = {
    msgs.sim_object_t.ON_OPERATOR: color(0.95, 0.75, 0.2), msgs.sim_object_t.IN_HAND: color(0.2, 0.8, 0.3),
    msgs.sim_object_t.SLIPPING: color(1.0, 0.55, 0.0), msgs.sim_object_t.FALLING: color(0.9, 0.1, 0.1),
    msgs.sim_object_t.DROPPED: color(0.9, 0.1, 0.1), msgs.sim_object_t.DEPOSITED: color(0.2, 0.4, 0.95),
    msgs.sim_object_t.ON_TABLE: color(0.6, 0.6, 0.6),
}
LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4}


# -- configuration -------------------------------------------------------------------------------


@dataclass(frozen=True)
class VizConfig:
    """What the views draw and how often. Geometry defaults are the system's own (handover frames,
    the executive's bin, the hand driver's current limits); the bin's size is the simulated world's."""

    T_base_camera: np.ndarray = field(default_factory=lambda: ho.DEFAULT_T_BASE_CAMERA.copy())
    dy_ab: float = ho.DY_AB
    dz_ab: float = ho.DZ_AB
    dz_cd: float = ho.DZ_CD
    marker_a_id: int = ho.MARKER_A_ID
    marker_c_id: int = ho.MARKER_C_ID
    marker_length_m: float = 0.08
    bin_center_xy: tuple[float, float] = (ExecutiveConfig().bin[0], ExecutiveConfig().bin[1])
    bin_size_m: tuple[float, float, float] = (0.30, 0.30, 0.12)
    warning_current_ma: float = HandSafetyConfig().warn_current_ma
    hard_current_ma: float = HandSafetyConfig().hard_current_ma
    tf_hz: float = 10.0  # Foxglove interpolates between transforms
    scene_hz: float = 5.0
    plot_hz: float = 20.0  # GRASP_STATE and HAND_STATE (the bridge: 100); a settle takes 1-3 s
    tactile_hz: float = 10.0  # per finger: Δ annotations
    image_hz: float = 1.0  # per finger: preview images (they arrive at 2 Hz; in a log each costs ~10 kB)
    marker_timeout_s: float = 0.5  # a marker not seen for this long leaves the scene


@dataclass
class _Finger:
    delta: float = 0.0
    contact: bool = False
    utime: int = 0
    next_ns: int = 0


class Views:
    """Derives the Foxglove views from decoded bus messages (see the module docstring). Not thread-safe:
    one thread feeds it."""

    # channels that feed a view: everything else is not even decoded
    INPUTS = frozenset({
        ch.ARM_STATE, ch.SIM_ARM, ch.HAND_STATE, ch.GRASP_STATE, ch.ARUCO_MARKERS, ch.HANDOVER_TARGET,
        ch.SIM_MARKERS, ch.SIM_OBJECT, ch.SIM_EVENT, ch.HANDOVER_STATUS, ch.HEARTBEAT, ch.PROCESS_TABLE,
        ch.ESTOP, *ch.TACTILE_CHANNELS, *(ch.preview_channel(f) for f in ch.FINGERS),
    })

    def __init__(self, cfg: VizConfig | None = None) -> None:
        self.cfg = cfg or VizConfig()
        c = self.cfg
        self._tf_period = int(1e9 / c.tf_hz)
        self._scene_period = int(1e9 / c.scene_hz)
        self._plot_period = int(1e9 / c.plot_hz)
        self._tactile_period = int(1e9 / c.tactile_hz)
        self._image_period = int(1e9 / c.image_hz)
        self._next: dict[str, int] = {}  # view/channel -> earliest message time of its next output
        self._tcp_pose: tuple[tuple[float, ...], int] | None = None  # (x y z rx ry rz, utime), as received
        self._tcp_cache: tuple[tuple[float, ...], np.ndarray] | None = None
        self._tcp_from_arm_state = False
        self._closure = 0.0  # 0 open .. 1 closed
        self._hand_utime = 0
        self._fingers = [_Finger() for _ in ch.FINGERS]
        self._markers: dict[str, tuple[np.ndarray, int, int]] = {}  # A/C -> (T_camera_marker, utime, t_ns)
        self._target: msgs.handover_target_t | None = None
        self._palm_src: tuple[Any, int] | None = None
        self._object: msgs.sim_object_t | None = None
        self._phase = ""
        self._estop: bool | None = None
        self._mu: tuple[float, float] | None = None
        self._hb_state: dict[str, int] = {}
        self._heartbeats: dict[str, msgs.heartbeat_t] = {}
        self._scene_utime = 0
        self._channel = ""
        self.emitted = 0

    # -- which messages matter ------------------------------------------------------------------
    def wants(self, channel: str, t_ns: int) -> bool:
        """Whether feeding this message now would produce or change a view (cheap: no decoding)."""
        if channel not in self.INPUTS:
            return False
        if channel in (ch.GRASP_STATE, ch.HAND_STATE):
            nxt = self._next.get(channel, 0)
            return t_ns >= nxt or t_ns < nxt - _BACKSTEP_NS
        if channel == ch.SIM_ARM:
            return not self._tcp_from_arm_state
        i = _TACTILE_INDEX.get(channel)
        if i is not None:  # 30 Hz per finger: only as often as its Δ is shown
            nxt = self._fingers[i].next_ns
            return t_ns >= nxt or t_ns < nxt - _BACKSTEP_NS
        return True

    def _due(self, key: str, t_ns: int, period: int) -> bool:
        nxt = self._next.get(key, 0)
        if nxt - _BACKSTEP_NS <= t_ns < nxt:
            return False
        self._next[key] = t_ns + period
        return True

    # -- feeding --------------------------------------------------------------------------------
    def feed(self, channel: str, msg: Any, t_ns: int) -> list[tuple[str, dict[str, Any]]]:
        """(topic, JSON object) of every view this message produces; t_ns is the message's time (module
        docstring)."""
        out: list[tuple[str, dict[str, Any]]] = []
        self._channel = channel
        handler = self._HANDLERS.get(channel)
        if handler is None:
            if channel.startswith("TACTILE_PREVIEW_"):
                self._preview(msg, t_ns, out)
            elif channel in ch.TACTILE_CHANNELS:
                self._tactile(msg, t_ns, out)
            else:
                return out
        else:
            handler(self, msg, t_ns, out)
        if channel in _SCENE_INPUTS and self._due("scene", t_ns, self._scene_period):
            self._scene_utime = max(self._scene_utime, msg_utime(msg))  # a scene replaces every older one
            out.append((SCENE, self.scene(self._scene_utime)))
        if channel in _TF_INPUTS and self._due("tf", t_ns, self._tf_period):
            out.append((TF, self.transforms(msg_utime(msg))))
        self.emitted += len(out)
        return out

    def _arm(self, msg: Any, t_ns: int, out: list) -> None:
        self._tcp_pose = (tuple(msg.tcp_pose), msg.utime)
        self._tcp_from_arm_state = True

    def _sim_arm(self, msg: Any, t_ns: int, out: list) -> None:
        if not self._tcp_from_arm_state:
            self._tcp_pose = (tuple(msg.tcp_pose), msg.utime)

    @property
    def _tcp(self) -> tuple[np.ndarray, int] | None:
        """base -> tcp and its utime, converted only when a view needs it (ARM_STATE comes at 100 Hz)."""
        if self._tcp_pose is None:
            return None
        p, u = self._tcp_pose
        if self._tcp_cache is None or self._tcp_cache[0] is not p:
            self._tcp_cache = (p, pose_to_matrix(p))
        return self._tcp_cache[1], u

    def _hand(self, msg: msgs.hand_state_t, t_ns: int, out: list) -> None:
        if not self._due(ch.HAND_STATE, t_ns, self._plot_period):
            return
        self._closure = min(1.0, max(0.0, msg.position[0] / REF_MAX_TICKS))
        self._hand_utime = msg.utime
        out.append((HAND, {
            "timestamp": time_of(msg.utime), "current_ma": float(msg.current_ma[0]),
            "warning_ma": float(self.cfg.warning_current_ma), "hard_limit_ma": float(self.cfg.hard_current_ma),
            "position": float(msg.position[0]), "reference": float(msg.reference),
            "current_level": int(msg.current_level), "command_fresh": bool(msg.command_fresh),
        }))

    def _grasp(self, msg: msgs.grasp_state_t, t_ns: int, out: list) -> None:
        if not self._due(ch.GRASP_STATE, t_ns, self._plot_period):
            return
        self._mu = (_finite(msg.mu), _finite(msg.setpoint))
        out.append((GRASP, {
            "timestamp": time_of(msg.utime), "mu": _finite(msg.mu), "setpoint": _finite(msg.setpoint),
            "error": _finite(msg.error), "command": _finite(msg.command), "position": _finite(msg.position),
            "deformation": [_finite(d) for d in msg.deformation], "stable": bool(msg.stable),
            "epsilon": int(msg.epsilon), "mode": int(msg.mode), "mode_name": MODE_NAMES.get(msg.mode, str(msg.mode)),
            "safety": int(msg.safety), "safety_name": SAFETY_NAMES.get(msg.safety, str(msg.safety)),
            "settle_time_s": _finite(msg.settle_time_s),
        }))

    def _tactile(self, msg: msgs.tactile_state_t, t_ns: int, out: list) -> None:
        if not 0 <= msg.finger < len(ch.FINGERS) or ch.tactile_channel(msg.finger) != self._channel:
            return
        f = self._fingers[msg.finger]
        f.delta, f.contact, f.utime = _finite(msg.deformation), bool(msg.contact), msg.utime
        if not f.next_ns - _BACKSTEP_NS <= t_ns < f.next_ns:
            f.next_ns = t_ns + self._tactile_period
            out.append((tactile_annotation_topic(ch.FINGERS[msg.finger]), self._annotation(msg.finger, msg.utime)))

    def _annotation(self, i: int, utime: int) -> dict[str, Any]:
        f = self._fingers[i]
        text = f"Δ = {f.delta:.3f}" + ("  contact" if f.contact else "")
        return {"texts": [{
            "timestamp": time_of(utime), "position": {"x": 4.0, "y": 4.0}, "text": text, "font_size": 12.0,
            "text_color": color(1, 0.2, 0.2) if f.contact else color(1, 1, 1),
            "background_color": color(0, 0, 0, 0.6),
        }]}

    def _preview(self, msg: msgs.tactile_preview_t, t_ns: int, out: list) -> None:
        if not 0 <= msg.finger < len(ch.FINGERS):
            return
        name = ch.FINGERS[msg.finger]
        if not self._due(f"image_{name}", t_ns, self._image_period):
            return
        out.append((tactile_image_topic(name), {
            "timestamp": time_of(msg.utime), "frame_id": f"tactile_{name}",
            "data": base64.b64encode(bytes(msg.data)).decode("ascii"), "format": "png",
        }))
        out.append((tactile_annotation_topic(name), self._annotation(msg.finger, msg.utime)))

    def _aruco(self, msg: msgs.aruco_markers_t, t_ns: int, out: list) -> None:
        names = {self.cfg.marker_a_id: "A", self.cfg.marker_c_id: "C"}
        for m in msg.markers[:msg.num_markers]:
            name = names.get(m.id)
            if name is not None:
                self._markers[name] = (np.asarray(m.T_camera_marker, dtype=float).reshape(4, 4), msg.utime, t_ns)

    def _target_msg(self, msg: msgs.handover_target_t, t_ns: int, out: list) -> None:
        self._target = msg

    def _sim_markers(self, msg: msgs.sim_markers_t, t_ns: int, out: list) -> None:
        self._palm_src = (msg.T_camera_c, msg.utime)

    @property
    def _palm(self) -> tuple[np.ndarray, int] | None:
        """The operator's palm point D in the base frame, from the glove marker's true pose (SIM_MARKERS):
        handover.palm_point, without its input checks (ground truth, and 60 Hz)."""
        if self._palm_src is None:
            return None
        T, u = self._palm_src
        dz = self.cfg.dz_cd  # D = C + dz * (C's z axis), the third column of T_camera_c
        d_cam = np.array([T[3] + T[2] * dz, T[7] + T[6] * dz, T[11] + T[10] * dz, 1.0])
        return (self.cfg.T_base_camera @ d_cam)[:3], u

    def _sim_object(self, msg: msgs.sim_object_t, t_ns: int, out: list) -> None:
        self._object = msg

    def _log(self, out: list, utime: int, level: str, name: str, text: str) -> None:
        out.append((LOG, {"timestamp": time_of(utime), "level": LEVELS[level], "message": text, "name": name,
                          "file": "", "line": 0}))

    def _sim_event(self, msg: msgs.sim_event_t, t_ns: int, out: list) -> None:
        level = "warning" if msg.kind in ("dropped", "slip") else "info"
        self._log(out, msg.utime, level, "sim_world", f"{msg.kind}: {msg.detail}".rstrip(": "))

    def _estop_msg(self, msg: msgs.estop_t, t_ns: int, out: list) -> None:
        if msg.engaged != self._estop:
            self._estop = bool(msg.engaged)
            what = "ESTOP engaged" if msg.engaged else "ESTOP released"
            self._log(out, msg.utime, "error" if msg.engaged else "info", msg.source or "estop",
                      f"{what}: {msg.reason}".rstrip(": "))

    def _status(self, msg: msgs.handover_status_t, t_ns: int, out: list) -> None:
        out.append((HANDOVER, {"timestamp": time_of(msg.utime), "trial": int(msg.trial), "phase": int(msg.phase),
                               "phase_name": msg.phase_name, "outcome": int(msg.outcome), "detail": msg.detail}))
        if msg.phase_name != self._phase:
            self._phase = msg.phase_name
            level = "error" if msg.phase == msgs.handover_status_t.ABORTED else "info"
            self._log(out, msg.utime, level, "executive", f"handover: {msg.phase_name} {msg.detail}".rstrip())

    def _heartbeat(self, msg: msgs.heartbeat_t, t_ns: int, out: list) -> None:
        self._heartbeats[msg.name] = msg
        old = self._hb_state.get(msg.name)
        if old != msg.state:
            self._hb_state[msg.name] = msg.state
            if old is not None or msg.state in (msgs.heartbeat_t.DEGRADED, msgs.heartbeat_t.FAULT):
                level = {msgs.heartbeat_t.DEGRADED: "warning", msgs.heartbeat_t.FAULT: "error"}.get(msg.state, "info")
                state = STATE_NAMES.get(msg.state, str(msg.state))
                self._log(out, msg.utime, level, msg.name, f"{msg.name}: {state} {msg.detail}".rstrip())

    def _table(self, msg: msgs.process_table_t, t_ns: int, out: list) -> None:
        rows = []
        for p in msg.processes[:msg.num_processes]:
            hb = self._heartbeats.get(p.name)
            rows.append({
                "name": p.name, "state": p.state,
                "heartbeat": STATE_NAMES.get(hb.state, str(hb.state)) if hb else "",
                "detail": hb.detail if hb else "", "pid": int(p.pid), "restarts": int(p.restarts),
                "heartbeat_age_s": _finite(p.heartbeat_age_s), "cpu_percent": _finite(p.cpu_percent),
                "rss_mb": round(p.rss_bytes / 1e6, 1), "errors": int(hb.errors) if hb else 0,
            })
        out.append((HEALTH, {"timestamp": time_of(msg.utime), "host": msg.host, "profile": msg.profile,
                             "processes": rows}))

    _HANDLERS: dict[str, Any] = {
        ch.ARM_STATE: _arm, ch.SIM_ARM: _sim_arm, ch.HAND_STATE: _hand, ch.GRASP_STATE: _grasp,
        ch.ARUCO_MARKERS: _aruco, ch.HANDOVER_TARGET: _target_msg, ch.SIM_MARKERS: _sim_markers,
        ch.SIM_OBJECT: _sim_object, ch.SIM_EVENT: _sim_event, ch.ESTOP: _estop_msg, ch.HANDOVER_STATUS: _status,
        ch.HEARTBEAT: _heartbeat, ch.PROCESS_TABLE: _table,
    }

    # -- the views --------------------------------------------------------------------------------
    def finger_transform(self, i: int) -> np.ndarray:
        """tcp -> finger_<i>: the hinge on the palm's edge, turned by the closure (schematic hand: the
        fingers point along tcp +x, the palm normal is tcp +z, the thumb sits on the -y side)."""
        T = np.eye(4)
        if i == 0:
            T[:3, 3] = (0.0, -0.055, 0.0)
            T[:3, :3] = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ _rot_y(-1.2 * self._closure)
        else:
            T[:3, 3] = (0.05, -0.03 + 0.02 * (i - 1), 0.0)
            T[:3, :3] = _rot_y(-1.4 * self._closure)
        return T

    def transforms(self, utime: int) -> dict[str, Any]:
        """base -> camera, base -> tcp, tcp -> finger_*, camera -> marker_A/C (while seen), base -> object."""
        tfs = [transform("base", "camera", utime, self.cfg.T_base_camera)]
        if self._tcp is not None:
            T, u = self._tcp
            tfs.append(transform("base", "tcp", u, T))
            hu = self._hand_utime or u
            tfs += [transform("tcp", f"finger_{f}", hu, self.finger_transform(i)) for i, f in enumerate(ch.FINGERS)]
        for name, (T, u, _t) in sorted(self._markers.items()):
            tfs.append(transform("camera", f"marker_{name}", u, T))
        if self._object is not None:
            o = self._object
            w, x, y, z = (float(a) for a in o.quaternion)
            n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
            tfs.append({"timestamp": time_of(o.utime), "parent_frame_id": "base", "child_frame_id": "object",
                        "translation": vec(o.position),
                        "rotation": {k: round(v / n, 6) for k, v in (("x", x), ("y", y), ("z", z), ("w", w))}})
        return {"transforms": tfs}

    def scene(self, utime: int) -> dict[str, Any]:
        """The whole scene, replacing the previous one (a deletion of all, then every entity)."""
        c = self.cfg
        ts = time_of(utime)
        ents: list[dict[str, Any]] = []

        def entity(eid: str, frame: str, **prims: Any) -> dict[str, Any]:
            e = {"timestamp": ts, "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
                 "frame_locked": frame != "base", "metadata": []}
            e.update(prims)
            ents.append(e)
            return e

        bx, by = c.bin_center_xy
        sx, sy, sz = c.bin_size_m
        entity("bin", "base", cubes=[{"pose": pose((bx, by, sz / 2)), "size": vec((sx, sy, sz)),
                                      "color": color(0.45, 0.35, 0.25, 0.35)}],
               texts=[_label((bx, by, sz + 0.03), "bin")])
        entity("camera", "camera",
               cubes=[{"pose": pose(), "size": vec((0.06, 0.04, 0.04)), "color": color(0.2, 0.2, 0.2)}],
               arrows=[_arrow((0, 0, 0), np.array([0.0, 0.0, 0.25]), color(0.3, 0.3, 0.9, 0.6), 0.01)],
               texts=[_label((0, -0.05, 0), "camera")])
        now_t = max((t for _T, _u, t in self._markers.values()), default=0)
        L = c.marker_length_m
        for name, (_T, _u, t) in sorted(self._markers.items()):
            if now_t - t > c.marker_timeout_s * 1e9:
                continue
            col = color(0.1, 0.6, 1.0) if name == "A" else color(1.0, 0.3, 0.8)
            entity(f"marker_{name}", f"marker_{name}",
                   cubes=[{"pose": pose(), "size": vec((L, L, 0.004)), "color": col}],
                   arrows=[_arrow((0, 0, 0), np.array([0.0, 0.0, 0.06]), col, 0.005)],
                   texts=[_label((0, L * 0.8, 0), f"marker {name}")])
        if self._tcp is not None:
            T, _u = self._tcp
            b = T[:3, 3]
            tg = self._target
            if tg is not None and any(tg.bd_base):
                bd = np.asarray(tg.bd_base, dtype=float)
                col = color(0.1, 0.85, 0.2) if tg.valid else color(1.0, 0.6, 0.0)
                label = f"BD {np.linalg.norm(bd) * 100:.0f} cm" + ("" if tg.valid else f" ({tg.reason})")
                entity("target_BD", "base", arrows=[_arrow(b, bd, col, 0.012)],
                       spheres=[{"pose": pose(b + bd), "size": vec((0.03, 0.03, 0.03)), "color": col}],
                       texts=[_label(b + bd + np.array([0.0, 0.0, 0.05]), label)])
            entity("hand_palm", "tcp", cubes=[{"pose": pose((0.0, 0.0, -0.015)), "size": vec((0.10, 0.09, 0.03)),
                                               "color": color(0.25, 0.25, 0.28)}],
                   texts=[_label((0.0, 0.0, 0.08), self._hand_label())])
            for i, f in enumerate(ch.FINGERS):
                fi = self._fingers[i]
                length = 0.05 if i == 0 else 0.075
                entity(f"finger_{f}", f"finger_{f}",
                       cubes=[{"pose": pose((length / 2, 0.0, 0.0)), "size": vec((length, 0.016, 0.016)),
                               "color": color(0.35, 0.35, 0.38)}],
                       spheres=[{"pose": pose((length, 0.0, 0.0)), "size": vec((0.02, 0.02, 0.02)),
                                 "color": deformation_color(fi.delta, fi.contact)}])
        if self._palm is not None:
            p, _u = self._palm
            entity("operator_palm", "base",
                   spheres=[{"pose": pose(p), "size": vec((0.07, 0.07, 0.03)), "color": color(0.95, 0.75, 0.6, 0.8)}],
                   texts=[_label(p + np.array([0.0, 0.0, 0.06]), "operator's palm D")])
        if self._object is not None:
            o = self._object
            state = OBJECT_STATES.get(o.state, str(o.state))
            entity("object", "object",
                   spheres=[{"pose": pose(), "size": vec((0.05, 0.05, 0.05)),
                             "color": OBJECT_COLORS.get(o.state, color(0.6, 0.6, 0.6))}],
                   texts=[_label((0.0, 0.0, 0.05), f"{o.name} ({state})")])
        status = self._phase or "no handover status"
        if self._mu is not None:
            status += f"   μ {self._mu[0]:.3f} / {self._mu[1]:.3f}"
        if self._estop:
            status += "   ESTOP"
        entity("status", "base", texts=[_label((0.4, 0.0, 0.75), status, size=14.0)])
        return {"deletions": [{"timestamp": ts, "type": 1, "id": ""}], "entities": ents}

    def _hand_label(self) -> str:
        return f"SoftHand {100 * self._closure:.0f} % closed"


def _label(p: Iterable[float], text: str, size: float = 12.0) -> dict[str, Any]:
    return {"pose": pose(p), "billboard": True, "font_size": size, "scale_invariant": True,
            "color": color(1, 1, 1), "text": text}


def _arrow(tail: Iterable[float], d: np.ndarray, col: dict[str, float], diameter: float) -> dict[str, Any]:
    d = np.asarray(d, dtype=float)
    n = float(np.linalg.norm(d))
    head = min(0.04, 0.3 * n)
    return {"pose": pose(tail, rot_x_to(d)), "shaft_length": max(0.0, n - head), "shaft_diameter": diameter,
            "head_length": head, "head_diameter": 2.5 * diameter, "color": col}


def msg_utime(msg: Any) -> int:
    return int(getattr(msg, "utime", 0) or 0)


_TACTILE_INDEX = {ch.tactile_channel(f): i for i, f in enumerate(ch.FINGERS)}
_BACKSTEP_NS = 1_000_000_000  # a message time this far before a view's next slot restarts its spacing
_SCENE_INPUTS = frozenset({ch.ARM_STATE, ch.SIM_ARM, ch.HAND_STATE, ch.ARUCO_MARKERS, ch.HANDOVER_TARGET,
                           ch.SIM_MARKERS, ch.SIM_OBJECT, ch.HANDOVER_STATUS, ch.ESTOP, *ch.TACTILE_CHANNELS})
_TF_INPUTS = frozenset({ch.ARM_STATE, ch.SIM_ARM, ch.HAND_STATE, ch.ARUCO_MARKERS, ch.SIM_OBJECT})
