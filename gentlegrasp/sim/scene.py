"""The handover scene and the simulated operator: where the markers are, and what the person does.

Pure (no bus, no clock): the live world process and the batch runner step it with simulated time.
Frames follow docs/handover.md: the robot base frame is the world frame; marker A sits on the
wrist so that the TCP (point B) is at (0, dy_AB, dz_AB) in A's frame; the glove marker C is on the
back of the operator's hand with the palm point D at (0, 0, dz_CD) in C's frame. Both markers face
the camera (their z axis along base -y) when the hand is palm up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gentlegrasp.handover import geometry as hg

# Marker axes in the base frame when facing the camera: x along +x, y (printed top) up, z towards -y.
R_FACING = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

WAITING, REACHING, OFFERING, PLACED, RETRACTING, GONE = range(6)
OPERATOR_PHASES = {WAITING: "waiting", REACHING: "reaching", OFFERING: "offering", PLACED: "placed",
                   RETRACTING: "retracting", GONE: "gone"}


def pose_matrix(position, rotation=None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if rotation is None else rotation
    T[:3, 3] = position
    return T


@dataclass(frozen=True)
class SceneConfig:
    """Scene geometry (metres, robot base frame) and the operator's timing; all assumed."""

    T_base_camera: np.ndarray = field(default_factory=lambda: hg.DEFAULT_T_BASE_CAMERA.copy())
    dy_ab: float = hg.DY_AB
    dz_ab: float = hg.DZ_AB
    dz_cd: float = hg.DZ_CD
    palm_rest: tuple[float, float, float] = (0.70, 0.25, 0.22)  # the operator's palm point D at rest
    palm_handover: tuple[float, float, float] = (0.55, 0.10, 0.30)  # D when offering the object
    approach_offset: tuple[float, float, float] = (0.0, 0.0, -0.08)  # where the robot's TCP stops, from D
    start_delay_s: float = 0.3
    reach_time_s: float = 1.2
    arrive_tolerance_m: float = 0.03  # the robot hand is "here" within this of where it should stop
    arrive_speed_m_s: float = 0.01  # ... and slower than this
    arrive_hold_s: float = 0.3
    hold_confirm_s: float = 0.5  # grasp must hold this long before the operator lets go
    let_go_timeout_s: float = 12.0  # the operator gives up holding on
    retract_time_s: float = 1.0


def _smooth(s: float) -> float:
    s = min(1.0, max(0.0, s))
    return s * s * (3 - 2 * s)


@dataclass
class Operator:
    """The person: reaches to the handover pose, places the object when the robot hand has arrived,
    and lets go once the grasp holds. Reads only what a person could see: where the hand is."""

    cfg: SceneConfig = field(default_factory=SceneConfig)
    phase: int = WAITING
    t: float = 0.0
    phase_t: float = 0.0
    _arrived_for: float = 0.0
    _held_for: float = 0.0
    palm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.palm = np.asarray(self.cfg.palm_rest, float).copy()

    def _go(self, phase: int) -> None:
        self.phase, self.phase_t = phase, self.t

    @property
    def handover_stop(self) -> np.ndarray:
        """Where the robot's TCP should stop to take the object."""
        return np.asarray(self.cfg.palm_handover) + np.asarray(self.cfg.approach_offset)

    def step(self, dt: float, tcp_position: np.ndarray, tcp_speed: float, grasp_holds: bool) -> str:
        """Advance; returns 'place' when the object goes into the robot hand now, else ''."""
        c = self.cfg
        self.t += dt
        since = self.t - self.phase_t
        rest, offer = np.asarray(c.palm_rest), np.asarray(c.palm_handover)
        if self.phase == WAITING and self.t >= c.start_delay_s:
            self._go(REACHING)
        elif self.phase == REACHING:
            self.palm = rest + (offer - rest) * _smooth(since / c.reach_time_s)
            if since >= c.reach_time_s:
                self._go(OFFERING)
        elif self.phase == OFFERING:
            near = np.linalg.norm(np.asarray(tcp_position) - self.handover_stop) < c.arrive_tolerance_m
            self._arrived_for = self._arrived_for + dt if near and tcp_speed < c.arrive_speed_m_s else 0.0
            if self._arrived_for >= c.arrive_hold_s:
                self._go(PLACED)
                return "place"
        elif self.phase == PLACED:
            self._held_for = self._held_for + dt if grasp_holds else 0.0
            if self._held_for >= c.hold_confirm_s or since > c.let_go_timeout_s:
                self._go(RETRACTING)
        elif self.phase == RETRACTING:
            self.palm = offer + (rest - offer) * _smooth(since / c.retract_time_s)
            if since >= c.retract_time_s:
                self._go(GONE)
        return ""

    def marker_c_base(self) -> np.ndarray:
        """T_base_C: the glove marker, facing the camera, with D at (0, 0, dz_cd) in its frame."""
        return _marker_for_point(pose_matrix(self.palm, R_FACING), (0.0, 0.0, self.cfg.dz_cd))


@dataclass
class NextOffer:
    """When the next operator brings the next object: wait_s after a handover ends, once per end.

    Driven by the executive's HANDOVER_STATUS, which repeats DONE (or ABORTED) until the next handover
    starts: offering on every repeat would reset the operator while the arm is on its way to them, and
    no object would be placed. wait_s <= 0: never offer."""

    wait_s: float
    _was_ended: bool = False
    _ended_at: float | None = None

    def on_status(self, ended: bool, now: float) -> None:
        if ended and not self._was_ended and self._ended_at is None:
            self._ended_at = now
        self._was_ended = ended

    def due(self, now: float) -> bool:
        """True once, wait_s after an end; then not again until the next end."""
        if self._ended_at is None or self.wait_s <= 0 or now - self._ended_at <= self.wait_s:
            return False
        self._ended_at = None
        return True


def _marker_for_point(T_point: np.ndarray, offset: tuple[float, float, float]) -> np.ndarray:
    """handover.marker_for_point without its input validation: this runs at the marker rate in the
    world's real-time loop on transforms built here (test_scene checks the two agree)."""
    T = T_point.copy()
    T[:3, 3] -= T_point[:3, :3] @ np.asarray(offset)
    return T


def marker_a_base(tcp_T: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    """T_base_A: the wrist marker, rigidly on the hand, facing the camera when palm up."""
    T = tcp_T.copy()
    T[:3, :3] = tcp_T[:3, :3] @ R_FACING
    return _marker_for_point(T, (0.0, cfg.dy_ab, cfg.dz_ab))


def markers_in_camera(tcp_T: np.ndarray, operator: Operator) -> tuple[np.ndarray, np.ndarray]:
    """(T_camera_A, T_camera_C) for the simulated camera."""
    cfg = operator.cfg
    R, p = cfg.T_base_camera[:3, :3], cfg.T_base_camera[:3, 3]
    camera_T_base = np.eye(4)
    camera_T_base[:3, :3] = R.T
    camera_T_base[:3, 3] = -R.T @ p
    return camera_T_base @ marker_a_base(tcp_T, cfg), camera_T_base @ operator.marker_c_base()
