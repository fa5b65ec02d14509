"""The paper's two experiments as batch trials on a simulated clock: pure, no bus, no wall clock.

Everything that decides a trial's outcome is the project's own model, reused as is: the world
(`gentlegrasp.sim.world`: plant + contact + load model), the grasp controller
(`gentlegrasp.grasp.control`), the hand driver's safety rule (`gentlegrasp.hand.safety`), the TacTip
renderer + preprocessing + SSIM sensor logic (`gentlegrasp.sim.tactip`, `camera`, `tactile`), the
handover executive (`gentlegrasp.handover.executive`), the UR5 Cartesian motion profile (`gentlegrasp.arm.ur5`)
and the operator (`gentlegrasp.sim.scene`). This module only wires them in lockstep, with the
rates and delays of the live system (docs/experiments.md):

* world, hand link and controller at 1 kHz; the hand driver decides the reference from the newest
  measurement and the command the controller computed one cycle earlier;
* each fingertip camera at 30 Hz with its own seeded phase; a frame renders the contact state the
  world published last (SIM_CONTACT, 200 Hz), its reading reaches the controller `latency_s` after
  capture, stamped with the capture time (as tactile_state_t.utime);
* the executive at 100 Hz (the sim profile), BD from the scene truth at 30 Hz (vision skipped in batch);
* the arm follows `ur5.CartesianTrajectory` or `ur5.JointTrajectory` (what the emulated controller's
  moveL and moveJ run) and the world gets its pose, speed and linear acceleration (as from SIM_ARM).

Seeds: a trial seed S gives the world seed S * 1000 + 1, which is what the live world process
(procs/sim_world.py) uses for its first trial with `--seed S`, so the same (object, S) places the
object the same way in batch and live. Camera noise and frame phases come from their own streams of S.

Metrics (`grasp_metrics`) are computed the same way from a batch trace and from a live log
(tools/experiment.py reads GRASP_STATE / HAND_STATE / SIM_EVENT from the MCAP).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.arm.ur5 import HOME_Q, CartesianTrajectory, JointTrajectory, matrix_to_pose, pose_to_matrix
from gentlegrasp.arm.ur5 import fk as ur5_fk
from gentlegrasp.arm.ur5 import ik as ur5_ik
from gentlegrasp.arm.ur5 import jacobian as ur5_jacobian
from gentlegrasp.comms.channels import N_FINGERS
from gentlegrasp.grasp.control import GRASP, OPEN, ControlInputs, ControllerConfig, ControlOutput, GraspController
from gentlegrasp.grasp.slip import ShearInput, SlipConfig, SlipController
from gentlegrasp.hand.safety import HandSafety, HandSafetyConfig
from gentlegrasp.handover.executive import Executive, ExecutiveConfig, Grasp, Inputs, Move, MoveJ, Stop
from gentlegrasp.sim.camera import SimulatedCamera, sim_preprocess_config
from gentlegrasp.sim.model import SensorPath, sim_model, with_settings
from gentlegrasp.sim.objects import ObjectSpec
from gentlegrasp.sim.scene import PLACED, Operator, SceneConfig
from gentlegrasp.sim.tactip import NO_CONTACT, Contact, TacTipConfig, TacTipRenderer
from gentlegrasp.sim.world import DEPOSITED, DROPPED, FALLING, STATE_NAMES, HandMotion, World
from gentlegrasp.tactile.sensor import TactileSensor
from gentlegrasp.tactile.shear import NO_SHEAR, ShearConfig, ShearReading, ShearSensor
from gentlegrasp.vision.camera import Preprocess

EPOCH_US = 1_000_000_000  # simulated utime of t = 0 (utime 0 means "never" to the controller)
PH = msgs.handover_status_t
EXEC_PHASES = {
    PH.IDLE: "idle", PH.APPROACH: "approach", PH.WAIT_OBJECT: "wait_object", PH.GRASP: "grasp",
    PH.CARRY: "carry", PH.RELEASE: "release", PH.RETURN: "return", PH.DONE: "done", PH.ABORTED: "aborted",
}


CONTROLLERS = ("paper", "slip")  # gentlegrasp.grasp.control.GraspController, gentlegrasp.grasp.slip.SlipController


def world_seed(trial_seed: int) -> int:
    """The world seed the live world process uses for its first trial with --seed trial_seed."""
    return int(trial_seed) * 1000 + 1


def trial_seed(base: int, object_id: int, trial: int) -> int:
    """One seed per (base, object, trial), the value passed to launch.py as --set seed=..."""
    return int(base) * 100_000 + int(object_id) * 100 + int(trial)


# ----------------------------------------------------------------------------- configuration ----
@dataclass(frozen=True)
class TactileConfig:
    """The five simulated fingertip sensors as the live sensor processes run them."""

    rate_hz: float = 30.0  # camera frame rate (paper: 30 fps)
    contact_rate_hz: float = 200.0  # how often the world publishes the contact state (SIM_CONTACT)
    # capture stamp -> controller, mean; None = the model's sensor path (gentlegrasp.sim.model.SensorPath:
    # 4 ms in the ideal model, the live pipeline's render + preprocess + SSIM + LCM)
    latency_s: float | None = None
    image_size: int = 256  # sensor image side (the calibration belongs to 256)
    rings: int = 8
    # An untouched tip renders the same clean image every frame; only the camera noise differs. Its
    # Delta is drawn from this many real noisy renders per finger and trial (0 = render every frame).
    untouched_bank: int = 8
    # the pins' displacement field from the same frames (gentlegrasp.tactile.shear); None = not measured
    shear: ShearConfig | None = field(default_factory=ShearConfig)


@dataclass(frozen=True)
class TrialConfig:
    dt_s: float = 0.001  # lockstep: world, hand link and controller
    model: str = "ideal"  # gentlegrasp.sim.model.MODELS: the physics and the sensor path
    # parameters of that model changed for a sensitivity study (gentlegrasp.sim.model.with_settings)
    model_settings: tuple[tuple[str, str], ...] = ()
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    grasp: str = "paper"  # CONTROLLERS: the paper's controller, or the slip-aware one around it
    slip: SlipConfig = field(default_factory=SlipConfig)  # the slip-aware layer's settings
    hand_safety: HandSafetyConfig = field(default_factory=HandSafetyConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    # Experiment 1
    grasp_delay_s: float = 0.5  # object placed at t = 0, GRASP requested this much later
    hold_s: float = 3.0  # after the controller reports stable, keep grasping this long
    exp1_timeout_s: float = 12.0  # from the GRASP request: not stable by then = not settled
    # Experiment 2
    executive: ExecutiveConfig = field(default_factory=ExecutiveConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    executive_rate_hz: float = 100.0  # procs/executive.py --rate in profiles/sim.toml
    object_rate_hz: float = 50.0  # the world process updates what the operator feels (grip holds) at this rate
    tracker_rate_hz: float = 30.0  # aruco_tracker frames per second
    tracker_latency_s: float = 0.010  # render + detect + BD (docs/perf-arm.md: ~9 ms)
    exp2_timeout_s: float = 60.0
    land_wait_s: float = 2.0  # after the executive is done, wait this long for a falling object
    # Traces (figures): keep every n-th cycle; 0 = no trace
    trace_every: int = 0


def trial_config(model: str, controller: str, sets: list[str] | tuple[str, ...] = (), hold_s: float | None = None,
                 latency_ms: float | None = None) -> TrialConfig:
    """A batch trial's configuration as a command line gives it: the model, the controller, PART.FIELD=VALUE
    settings (the model's plant.* / world.* / sensor.*, or controller.*), the Exp. 1 hold and the tactile
    latency. A bad setting is a ValueError (ConfigError for the controller's) naming it."""
    model_sets: dict[str, str] = {}
    controller_sets: dict[str, str] = {}
    for item in sets:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"{item!r}: expected PART.FIELD=VALUE")
        key = key.strip()
        if key.startswith("controller."):
            controller_sets[key.removeprefix("controller.")] = value
        else:
            model_sets[key] = value
    with_settings(sim_model(model), model_sets)
    cfg = TrialConfig(model=model, grasp=controller, controller=controller_settings(controller_sets),
                      model_settings=tuple(model_sets.items()))
    if latency_ms is not None:
        cfg = replace(cfg, tactile=replace(cfg.tactile, latency_s=latency_ms / 1000.0))
    if hold_s is not None:
        cfg = replace(cfg, hold_s=hold_s)
    return cfg


def controller_settings(sets: dict[str, str]) -> ControllerConfig:
    """ControllerConfig with controller.* settings applied (each value a number, estop_action a word)."""
    base = ControllerConfig()
    kw: dict[str, float | str] = {}
    for name, text in sets.items():
        try:  # an unknown name is left to with_overrides, which names it
            kw[name] = text.strip() if isinstance(getattr(base, name, None), str) else float(text)
        except ValueError:
            raise ConfigError(f"controller.{name}: {text!r} is not a number") from None
    return base.with_overrides(**kw)


# ------------------------------------------------------------------------------------ sensors ----
class FingerSensors:
    """Five sensors: camera (renderer + noise), preprocessing, reference, SSIM; 30 Hz, staggered."""

    _renderers: dict[tuple[int, int], tuple[TacTipRenderer, Preprocess]] = {}

    def __init__(self, cfg: TactileConfig, seed: int, t0: float = 0.0, path: SensorPath | None = None) -> None:
        self.cfg = cfg
        path = path or SensorPath()
        self.path = path
        self.latency_s = path.processing_s if cfg.latency_s is None else cfg.latency_s
        key = (cfg.rings, cfg.image_size)
        if key not in FingerSensors._renderers:  # the renderer is a pure function of its config: share it
            tip = TacTipConfig(rings=cfg.rings)
            pre = Preprocess(sim_preprocess_config(tip, cfg.image_size))
            FingerSensors._renderers[key] = (TacTipRenderer(tip), pre)
        renderer, pre = FingerSensors._renderers[key]
        phase_rng = np.random.default_rng([seed, 2])
        self.period = 1.0 / cfg.rate_hz
        self.next_t = [t0 + float(p) for p in phase_rng.uniform(0.0, self.period, N_FINGERS)]
        # the sensor path's randomness (its own stream: the ideal path draws nothing from it)
        self.path_rng = np.random.default_rng([seed, 4])
        self.periods = [self.period] * N_FINGERS
        if path.rate_tolerance > 0:
            self.periods = [self.period * (1.0 + float(e)) for e in
                            self.path_rng.uniform(-path.rate_tolerance, path.rate_tolerance, N_FINGERS)]
        if path.processing_sd_s > 0:
            k = (self.latency_s / path.processing_sd_s) ** 2
            self._gamma = (k, self.latency_s / k)
        else:
            self._gamma = None
        self.cams = [SimulatedCamera(renderer, pre, rng=np.random.default_rng([seed, 1, i]))
                     for i in range(N_FINGERS)]
        self.sensors = [TactileSensor() for _ in range(N_FINGERS)]
        self.shear_sensors = [ShearSensor(cfg.shear) for _ in range(N_FINGERS)] if cfg.shear else None
        self.shear: list[ShearReading] = [NO_SHEAR] * N_FINGERS  # newest delivered, as deformation
        self.shear_log: list[tuple[float, int, ShearReading]] = []  # every frame's reading (capture time, finger)
        self.pick = np.random.default_rng([seed, 3])
        self.bank: list[list[float]] = [[] for _ in range(N_FINGERS)]
        self.pending: deque[tuple] = deque()  # (arrival, finger, delta, capture utime, shear reading)
        self._shear_now: ShearReading = NO_SHEAR
        self.deformation = [0.0] * N_FINGERS
        self.utimes = [0] * N_FINGERS
        self.frames = 0
        self.rendered = 0
        # The reference (the sensor's first good frames, the tip untouched), then the untouched bank.
        n_ref = self.sensors[0].config.reference_frames
        for i in range(N_FINGERS):
            for k in range(n_ref + cfg.untouched_bank):
                ts = t0 - (n_ref + cfg.untouched_bank - k) * self.period
                r = self._frame(i, NO_CONTACT, ts)
                if r is not None and k >= n_ref:
                    self.bank[i].append(r)

    def _frame(self, i: int, contact: Contact, t: float) -> float | None:
        utime = EPOCH_US + int(round(t * 1e6))
        frame = self.cams[i].capture(contact, utime)
        self.rendered += 1
        sensor = self.sensors[i]
        reading = sensor.on_frame(frame.image, frame.utime, t)
        if reading is None:
            return None
        if self.shear_sensors is not None:
            self._shear_now = self.shear_sensors[i].on_reading(frame.image, reading.utime, reading.contact,
                                                               sensor.deformation.reference, sensor.reference_utime)
        return float(reading.deformation)

    def _delay(self) -> float:
        """Capture stamp -> controller for one frame."""
        path = self.path
        if self._gamma is None:
            d = self.latency_s
        else:
            d = float(self.path_rng.gamma(*self._gamma))
        if path.poll_period_s > 0:
            d += float(self.path_rng.uniform(0.0, path.poll_period_s))
        return d

    def poll(self, t: float, contacts, history=None) -> None:
        """Capture every frame due by t from the contact state `contacts` (the world's last publication,
        or, with the camera's exposure latency, the one in `history` (time, contacts) that old), and
        deliver the readings that have arrived by t."""
        path = self.path
        for i in range(N_FINGERS):
            if t + 1e-9 >= self.next_t[i]:
                tc = self.next_t[i]
                step = self.periods[i]
                if path.frame_interval_sd_s > 0:
                    step += float(self.path_rng.normal(0.0, path.frame_interval_sd_s))
                self.next_t[i] += max(0.5 * self.period, step)
                if path.drop_probability > 0 and self.path_rng.random() < path.drop_probability:
                    continue
                fc = contacts[i] if history is None else _seen(history, tc - path.exposure_latency_s)[i]
                u = EPOCH_US + int(round(tc * 1e6))
                self._shear_now = NO_SHEAR
                if fc.in_contact or not self.bank[i]:
                    d = self._frame(i, _contact(fc), tc)
                else:
                    bank = self.bank[i]
                    d = bank[int(self.pick.integers(len(bank)))]
                    if self.shear_sensors is not None:
                        self._shear_now = self.shear_sensors[i].idle(u)
                self.frames += 1
                if d is not None:
                    sh = self._shear_now
                    if self.shear_sensors is not None:
                        self.shear_log.append((tc, i, sh))
                    self.pending.append((tc + self._delay(), i, d, u, sh))
        if self._gamma is not None or path.poll_period_s > 0:  # jitter may reorder arrivals
            ready = [x for x in self.pending if x[0] <= t + 1e-9]
            if ready:
                self.pending = deque(x for x in self.pending if x[0] > t + 1e-9)
                for _, i, d, u, sh in sorted(ready, key=lambda x: (x[0], x[1])):
                    if u >= self.utimes[i]:
                        self.deformation[i], self.utimes[i], self.shear[i] = d, u, sh
            return
        while self.pending and self.pending[0][0] <= t + 1e-9:
            _, i, d, u, sh = self.pending.popleft()
            if u >= self.utimes[i]:
                self.deformation[i], self.utimes[i], self.shear[i] = d, u, sh


def _seen(history, t: float):
    """The newest contact state published at or before t (the oldest kept if none is that old)."""
    best = history[0][1]
    for ts, c in history:
        if ts <= t + 1e-9:
            best = c
        else:
            break
    return best


def _contact(fc) -> Contact:
    """What the sensor process renders for a world FingerContact (tactip.Contact.from_msg's rules)."""
    if not fc.in_contact:
        return NO_CONTACT
    return Contact(max(0.0, fc.indentation_mm), max(-1.0, min(1.0, fc.contact_x)), max(-1.0, min(1.0, fc.contact_y)),
                   fc.shear_x, fc.shear_y)


# ---------------------------------------------------------------------------------------- arm ----
class Arm:
    """The emulated UR5's moveL / moveJ / stopL: a Cartesian or a joint trajectory, sampled with the TCP's
    speed and acceleration (a joint move: speed from the Jacobian, acceleration by difference)."""

    def __init__(self, pose) -> None:
        self.T = pose_to_matrix(pose)
        self._pose: np.ndarray | None = None
        self.traj: CartesianTrajectory | JointTrajectory | None = None
        self.t0 = 0.0
        self.speed = np.zeros(6)
        self.accel = np.zeros(3)
        self._motion = HandMotion.from_tcp(pose)
        self._q: np.ndarray | None = ur5_ik(self.T, HOME_Q)  # the joints; None while a moveL runs
        self._q_seed = self._q if self._q is not None else HOME_Q
        self._t_prev = 0.0

    def move(self, t: float, pose, v: float, a: float) -> None:
        self.traj = CartesianTrajectory(self.T, pose_to_matrix(pose), v, a)
        self.t0 = t

    def move_joints(self, t: float, q, v: float, a: float) -> None:
        q0 = self.q
        if q0 is None:  # no joint solution for the present pose (never in the scene's workspace)
            raise ValueError("moveJ from a pose without inverse kinematics")
        self.traj = JointTrajectory(q0, q, v, a)
        self.t0, self._t_prev = t, t

    @property
    def q(self) -> np.ndarray | None:
        """The joint angles (solved once after a moveL, the previous joints as the seed)."""
        if self._q is None and self.traj is None:
            self._q = ur5_ik(self.T, self._q_seed)
        return self._q

    def stop(self, t: float, decel: float) -> None:
        if isinstance(self.traj, JointTrajectory):
            self.traj.stop(t - self.t0, decel)
        elif self.traj is not None:
            self.traj.stop(t - self.t0, decel, decel_rot=decel)

    @property
    def done(self) -> bool:
        return self.traj is None

    def sample(self, t: float) -> None:
        """Advance to t: pose, speed and acceleration of the TCP (unchanged while at rest)."""
        tr = self.traj
        if tr is None:
            return
        tau = t - self.t0
        if isinstance(tr, JointTrajectory):
            q, qd = tr.at(tau)
            self._q = q
            self.T = ur5_fk(q)
            v = ur5_jacobian(q) @ qd
            h = t - self._t_prev
            self.accel = (v[:3] - self.speed[:3]) / h if h > 0 else np.zeros(3)
            self.speed, self._t_prev = v, t
        else:
            if self._q is not None:
                self._q_seed, self._q = self._q, None
            s, sd, sdd = tr.profile.sample(tau)
            self.T = tr.at_s(s)
            self.speed = np.concatenate([sd * tr.dp, sd * (tr.T0[:3, :3] @ tr.rv)])
            self.accel = sdd * tr.dp
        if tau >= tr.duration:
            self.traj = None
            self.speed = np.zeros(6)
            self.accel = np.zeros(3)
        self._pose = None
        # What the live world gets from SIM_ARM: pose, speed, linear acceleration (no angular acceleration;
        # from_tcp would turn the pose's rotation vector back into this same matrix).
        self._motion = HandMotion(position_m=self.T[:3, 3].copy(), rotation=self.T[:3, :3].copy(),
                                  velocity_m_s=self.speed[:3].copy(), accel_m_s2=self.accel.copy())

    @property
    def pose(self) -> np.ndarray:
        """x y z rx ry rz, as getActualTCPPose returns it."""
        if self._pose is None:
            self._pose = matrix_to_pose(self.T)
        return self._pose

    @property
    def position(self) -> np.ndarray:
        return self.T[:3, 3]

    def motion(self) -> HandMotion:
        return self._motion


# ---------------------------------------------------------------------------------------- rig ----
TRACE_FIELDS = ("t", "mu", "d0", "d1", "d2", "d3", "d4", "command", "reference", "position", "current",
                "epsilon", "mode", "stable", "phase", "state", "floor", "load", "slip", "on_object")
# on_object: the world's truth of which tips press on the object (bit i: finger i), as the cameras see it


def _tip_mask(contacts) -> int:
    """The tips pressing on the object, bit i for finger i (the trace's on_object)."""
    return sum(1 << i for i, fc in enumerate(contacts) if fc.on_object)


class Rig:
    """World + hand link + controller + sensors in lockstep; one tick = dt of simulated time."""

    def __init__(self, spec: ObjectSpec, seed: int, cfg: TrialConfig, max_s: float,
                 sensor_seed: int | None = None) -> None:
        self.cfg = cfg
        self.spec = spec
        model = with_settings(sim_model(cfg.model), dict(cfg.model_settings))
        self.model = model
        self.world = World(spec, seed=world_seed(seed), plant_params=model.plant, params=model.world)
        if cfg.grasp not in CONTROLLERS:
            raise ValueError(f"unknown grasp controller {cfg.grasp!r}; known: {', '.join(CONTROLLERS)}")
        self.ctl = GraspController(cfg.controller) if cfg.grasp == "paper" else SlipController(cfg.controller,
                                                                                               cfg.slip)
        self.safety = HandSafety(cfg.hand_safety)
        self.sensors = FingerSensors(cfg.tactile, seed if sensor_seed is None else sensor_seed, path=model.sensor)
        self.t = 0.0
        self.tick = 0
        self.dt = cfg.dt_s
        self.contact_every = max(1, int(round(1.0 / (cfg.tactile.contact_rate_hz * self.dt))))
        self.contacts = self.world.finger_contacts()
        self.on_object = _tip_mask(self.contacts)
        # what the cameras see lags the world by their exposure latency: keep that much of SIM_CONTACT
        self.history: deque | None = None
        if model.sensor.exposure_latency_s > 0:
            keep = int(math.ceil(model.sensor.exposure_latency_s * cfg.tactile.contact_rate_hz)) + 3
            self.history = deque([(0.0, self.contacts)], maxlen=keep)
        self.mode = OPEN
        self.out: ControlOutput | None = None
        self.events: list[tuple[float, str, str]] = []
        self.phase = -1
        n = int(math.ceil(max_s / self.dt)) + 2
        self.rec = np.zeros((n, len(TRACE_FIELDS)), dtype=np.float64)
        self.n = 0

    def step(self, motion: HandMotion | None = None) -> None:
        t, w, p = self.t, self.world, self.world.plant
        now = EPOCH_US + int(round(t * 1e6))
        if self.tick % self.contact_every == 0:
            self.contacts = w.finger_contacts()
            self.on_object = _tip_mask(self.contacts)
            if self.history is not None:
                self.history.append((t, self.contacts))
        # Hand driver: measure, decide the reference from that measurement and the newest command.
        pos = p.encoders()[0]
        cur = p.currents_ma()[0]
        out = self.out
        if out is not None and out.activate and not p.active:
            p.activate(True)
        d = self.safety.decide(pos, cur, out.reference if out is not None and out.initialized else None,
                               0.0 if out is not None else None)
        if p.active:
            p.set_reference(d.reference)
        # Sensors, then the controller (its command goes out on the next cycle).
        s = self.sensors
        s.poll(t, self.contacts, self.history)
        x = ControlInputs(now_utime=now, deformation=tuple(s.deformation), tactile_utimes=tuple(s.utimes),
                          position=pos, hand_utime=now, current_ma=cur, mode=self.mode)
        if isinstance(self.ctl, SlipController):
            shear = tuple(ShearInput(r.utime, r.shear_x, r.shear_y, r.pressed, r.slip) for r in s.shear)
            self.out = out = self.ctl.step(x, shear)
        else:
            self.out = out = self.ctl.step(x)
        r = self.rec[self.n]
        r[0], r[1] = t, out.mu
        r[2:7] = s.deformation
        r[7], r[8], r[9], r[10] = out.command, d.reference, pos, cur
        r[11], r[12], r[13], r[14], r[15] = out.epsilon, self.mode, out.stable, self.phase, w.state
        r[16] = -1.0
        if isinstance(self.ctl, SlipController) and self.ctl.last is not None:
            r[16], r[17] = self.ctl.last.floor, self.ctl.last.load
        r[18] = any(sh.slip for sh in s.shear)
        r[19] = self.on_object
        self.n += 1
        w.step(self.dt, motion)
        for ev in w.pop_events():
            self.events.append((ev.time_s, ev.kind, ev.detail))
        self.tick += 1
        self.t = self.tick * self.dt

    def trace(self) -> dict[str, np.ndarray]:
        rec = self.rec[:self.n]
        return {k: rec[:, j].copy() for j, k in enumerate(TRACE_FIELDS)}


# ------------------------------------------------------------------------------------ metrics ----
@dataclass
class GraspMetrics:
    first_contact_s: float  # from the GRASP request; nan = never
    settle_time_s: float  # first contact -> mu enters the +-band for good (until the window's end); nan = not
    pmc_ma: float  # peak motor current in the window
    overshoot_pct: float  # (max mu after first contact - setpoint) / setpoint, >= 0
    oscillation: int  # band exits after the first entry
    final_mu: float
    in_band_at_end: bool


def grasp_metrics(t: np.ndarray, mu: np.ndarray, eps: np.ndarray, current: np.ndarray, t_start: float,
                  t_end: float, setpoint: float = 0.5, band_frac: float = 0.05) -> GraspMetrics:
    """The paper's measures over one grasp window [t_start, t_end] (the same for batch and live).

    Settle time as the paper defines it: from first contact until the response remains within
    +-band_frac of the setpoint, i.e. the start of the last entry into the band, provided mu is still
    in the band at the window's end."""
    t, mu, eps, current = (np.asarray(a, dtype=float) for a in (t, mu, eps, current))
    m = (t >= t_start) & (t <= t_end)
    t, mu, eps, current = t[m], mu[m], eps[m], current[m]
    nan = float("nan")
    if t.size == 0:
        return GraspMetrics(nan, nan, nan, nan, 0, nan, False)
    pmc = float(np.max(current))
    touch = np.flatnonzero(eps > 0.5)
    if touch.size == 0:
        return GraspMetrics(nan, nan, pmc, nan, 0, float(mu[-1]), False)
    i0 = int(touch[0])
    t_fc = float(t[i0])
    after = mu[i0:]
    band = np.abs(after - setpoint) <= band_frac * setpoint
    overshoot = max(0.0, float(np.max(after)) - setpoint) / setpoint * 100.0
    entries = np.flatnonzero(band[1:] & ~band[:-1]) + 1
    if band[0]:
        entries = np.concatenate([[0], entries])
    exits = np.flatnonzero(~band[1:] & band[:-1]) + 1
    osc = int(np.sum(exits > entries[0])) if entries.size else 0
    settled = bool(band[-1]) and entries.size > 0
    settle = float(t[i0 + int(entries[-1])] - t_fc) if settled else nan
    return GraspMetrics(t_fc - t_start, settle, pmc, overshoot, osc, float(mu[-1]), bool(band[-1]))


def contact_string(flags) -> str:
    """Five flags thumb..little as '1'/'0' (a CSV-friendly "contacts per finger")."""
    return "".join("1" if f else "0" for f in flags)


def slip_starts(events, before_s: float = math.inf) -> int:
    """World slip events that start a slip episode, up to a time (e.g. the release)."""
    return sum(1 for (ts, kind, detail) in events if kind == "slip" and detail.startswith("slipping") and ts < before_s)


@dataclass
class SlipDetection:
    """The sensors' incipient-slip flags against the world's own slip episodes (which no sensor reads)."""

    events: int = 0  # slip episodes over the event threshold while the hand held the object
    detected: int = 0  # ... flagged by a finger in contact within the window around the onset
    latencies_s: list[float] = field(default_factory=list)  # first flag - onset, of the detected ones
    false_alarms: int = 0  # flags raised during steady holding (no slip, hand still)
    steady_s: float = 0.0  # how long the grasp was held steady
    unseen: int = 0  # events with no tip on the object at the onset: no fingertip sensor can feel them
    seen_detected: int = 0  # detected events among the others
    flag_runs: int = 0  # runs of the hand's flag while the object was held (window_s)
    unconfirmed: int = 0  # ... of which no slip episode (of any size) starts near: a flag with no slip
    holding_s: float = 0.0  # window_s's length


def flag_runs(flags: list[float], gap_s: float = 0.2) -> list[tuple[float, float]]:
    """(first, last) capture time of each run of flagged frames (sorted times): flags under gap_s apart
    are one run."""
    runs: list[list[float]] = []
    for tc in flags:
        if runs and tc - runs[-1][1] <= gap_s:
            runs[-1][1] = tc
        else:
            runs.append([tc, tc])
    return [(a, b) for a, b in runs]


def score_slip_detection(shear_log, episodes, window_s: tuple[float, float], steady: list[tuple[float, float]],
                         frames: float = 2.0, lead_s: float = 0.3, period_s: float = 1.0 / 30.0,
                         min_mm: float = 1.0, tip_on_object: Callable[[float], bool] | None = None) -> SlipDetection:
    """Score the flags of `shear_log` ((capture time, finger, ShearReading) per frame).

    An event is a world slip episode of more than min_mm starting inside window_s (the object held,
    before the release). It is detected when some finger's frame captured from lead_s before its onset to
    `frames` frame periods after it raised the slip flag (a flag ahead of the onset is the point of
    *incipient* slip detection). An event is unseen when `tip_on_object(t)` (the world's truth: does any
    tip press on the object at t) says no tip touched the object at its onset. A false alarm is a rising
    edge of the hand's flag (any finger) in a steady interval; flags in one run of frames (gaps under
    0.2 s) count once. A run of flags in window_s is unconfirmed when no slip episode, of any size,
    starts from `frames` frame periods before the run's first flag to lead_s after its last (no slip it
    could have detected): what the flag says without a slip (in the turn, the load changing fast)."""
    res = SlipDetection(steady_s=sum(max(0.0, b - a) for a, b in steady))
    flags = [tc for tc, _i, r in shear_log if r.slip]
    t0, t1 = window_s
    res.holding_s = max(0.0, t1 - t0)
    for ep in episodes:
        if not (t0 <= ep.onset_s < t1) or ep.mm <= min_mm:
            continue
        res.events += 1
        seen = tip_on_object is None or bool(tip_on_object(ep.onset_s))
        res.unseen += not seen
        hits = [tc for tc in flags if ep.onset_s - lead_s <= tc <= ep.onset_s + frames * period_s + 1e-9]
        if hits:
            res.detected += 1
            res.seen_detected += seen
            res.latencies_s.append(min(hits) - ep.onset_s)
    for a, b in steady:
        res.false_alarms += len(flag_runs([tc for tc in flags if a <= tc <= b]))
    onsets = [ep.onset_s for ep in episodes]
    for a, b in flag_runs([tc for tc in flags if t0 <= tc <= t1]):
        res.flag_runs += 1
        res.unconfirmed += not any(a - frames * period_s - 1e-9 <= on <= b + lead_s for on in onsets)
    return res


def tip_on_object_from(trace: dict[str, np.ndarray]) -> Callable[[float], bool]:
    """t -> whether any tip pressed on the object at t, from a trace's on_object masks (world truth)."""
    t, mask = trace["t"], trace["on_object"]

    def at(ts: float) -> bool:
        i = min(max(int(np.searchsorted(t, ts, side="right")) - 1, 0), len(t) - 1)
        return bool(mask[i])
    return at


# ------------------------------------------------------------------------------------- trials ----
@dataclass
class TrialResult:
    experiment: str
    object: int
    name: str
    category: str
    trial: int
    seed: int
    world_seed: int
    outcome: str
    score: float
    settle_time_s: float
    controller_settle_s: float
    first_contact_s: float
    pmc_ma: float
    overshoot_pct: float
    oscillation: int
    final_mu: float
    contacts: str  # fingers reading contact (Delta > threshold) at the end of the grasp window
    n_contacts: int
    on_object: str  # fingers on the object (world truth) at the end of the grasp window
    slip_events: int
    slip_mm: float
    duration_s: float  # simulated time of the trial
    placement: str
    pmc_carry_ma: float = float("nan")
    carry_mu_min: float = float("nan")
    carry_mu_max: float = float("nan")
    exec_phase: str = ""
    exec_detail: str = ""
    rendered_frames: int = 0
    live_health: str = ""  # live runs: did the system keep real time (world speed, HAND_STATE rate, tactile age)
    controller: str = "paper"  # which grasp controller ran the trial
    gt_slips: int = 0  # slip detection, scored against the world's slip episodes (score_slip_detection)
    gt_detected: int = 0
    detect_ms: str = ""  # latency of each detected slip, first flag - onset, ms (";"-separated)
    false_alarms: int = 0  # incipient-slip flags during steady holding
    steady_s: float = 0.0
    gt_unseen: int = 0  # slips with no tip on the object at their onset (no fingertip sensor can feel them)
    gt_seen_detected: int = 0  # detected slips among the others
    flag_runs: int = 0  # runs of the hand's slip flag while the object was held
    unconfirmed_flags: int = 0  # ... with no slip starting near them (the flag without a slip)
    holding_s: float = 0.0  # how long the object was held (placed to release, or the trial)
    wall_s: float = 0.0
    cpu_s: float = 0.0  # CPU time of the trial (its worker process)
    trace: dict | None = None

    def row(self) -> dict:
        d = asdict(self)
        d.pop("trace")
        return d


def _decimate(tr: dict[str, np.ndarray], every: int) -> dict[str, np.ndarray]:
    return {k: v[::every].astype(np.float32) for k, v in tr.items()}


def run_exp1(spec: ObjectSpec, seed: int, trial: int = 0, cfg: TrialConfig | None = None,
             sensor_seed: int | None = None) -> TrialResult:
    """Experiment 1: place the object on the open palm-up hand, GRASP, run until stable + hold_s (or
    the timeout), measure the response. sensor_seed (default: seed) varies only the cameras' noise and
    frame phases, e.g. to measure how much two runs of the same placement differ."""
    cfg = cfg or TrialConfig()
    max_s = cfg.grasp_delay_s + cfg.exp1_timeout_s + cfg.hold_s + 0.1
    rig = Rig(spec, seed, cfg, max_s, sensor_seed)
    w = rig.world
    w.place_in_hand()
    motion = HandMotion()  # palm up, still (the executive's pose at the handover)
    t_grasp = cfg.grasp_delay_s
    t_stable = None
    t_stop = t_grasp + cfg.exp1_timeout_s
    while rig.t < t_stop - 1e-9:
        if rig.t + 1e-9 >= t_grasp:
            rig.mode = GRASP
        rig.step(motion)
        o = rig.out
        if t_stable is None and rig.mode == GRASP and o.stable:
            t_stable = rig.t
            t_stop = min(t_stop + cfg.hold_s, t_stable + cfg.hold_s)
        if not w.in_hand:
            break
    tr = rig.trace()
    g = grasp_metrics(tr["t"], tr["mu"], tr["epsilon"], tr["current"], t_grasp, rig.t, cfg.controller.setpoint,
                      cfg.controller.band_frac)
    defs = rig.sensors.deformation
    if not w.in_hand:
        outcome = "lost"
    elif t_stable is None:
        outcome = "not_stable"
    elif not g.in_band_at_end:
        outcome = "left_band"
    else:
        outcome = "stable"
    on_obj = [fc.on_object for fc in w.finger_contacts()]
    det = score_slip_detection(rig.sensors.shear_log, w.slip_episodes, (0.0, rig.t),
                               [(t_stable, rig.t)] if t_stable is not None else [],
                               tip_on_object=tip_on_object_from(tr))
    return TrialResult(
        experiment="exp1", controller=cfg.grasp, object=spec.id, name=spec.name, category=spec.category, trial=trial,
        seed=seed,
        world_seed=world_seed(seed), outcome=outcome, score=1.0 if outcome == "stable" else 0.0,
        settle_time_s=g.settle_time_s, controller_settle_s=rig.out.settle_time_s if rig.out.settle_time_s >= 0
        else float("nan"), first_contact_s=g.first_contact_s, pmc_ma=g.pmc_ma, overshoot_pct=g.overshoot_pct,
        oscillation=g.oscillation, final_mu=g.final_mu,
        contacts=contact_string(d > cfg.controller.contact_threshold for d in defs),
        n_contacts=int(sum(d > cfg.controller.contact_threshold for d in defs)), on_object=contact_string(on_obj),
        slip_events=slip_starts(rig.events), slip_mm=float(w.slip_mm), duration_s=rig.t - t_grasp,
        placement=next((d for _, k, d in rig.events if k == "placed"), ""), rendered_frames=rig.sensors.rendered,
        trace=_decimate(tr, cfg.trace_every) if cfg.trace_every else None, **_detection_fields(det),
    )


def _detection_fields(det: SlipDetection) -> dict:
    return dict(gt_slips=det.events, gt_detected=det.detected,
                detect_ms=";".join(f"{x * 1e3:.0f}" for x in det.latencies_s), false_alarms=det.false_alarms,
                steady_s=det.steady_s, gt_unseen=det.unseen, gt_seen_detected=det.seen_detected,
                flag_runs=det.flag_runs, unconfirmed_flags=det.unconfirmed, holding_s=det.holding_s)


def run_exp2(spec: ObjectSpec, seed: int, trial: int = 0, cfg: TrialConfig | None = None,
             sensor_seed: int | None = None) -> TrialResult:
    """Experiment 2: the handover. The executive drives the arm; the operator places the object when the
    hand has arrived; the grasp controller grasps, keeps running through the carry (turning palm
    down) and releases over the bin. Scored from the world's ground truth: 1 deposited without a slip
    event, 0.5 deposited after slipping, 0 dropped elsewhere or never deposited."""
    cfg = cfg or TrialConfig()
    ec = cfg.executive
    rig = Rig(spec, seed, cfg, cfg.exp2_timeout_s + 0.1, sensor_seed)
    w = rig.world
    exe = Executive(ec, trial=1)
    op = Operator(cfg.scene)
    arm = Arm(ec.home)
    dt = rig.dt
    exec_every = max(1, int(round(1.0 / (cfg.executive_rate_hz * dt))))
    object_every = max(1, int(round(1.0 / (cfg.object_rate_hz * dt))))
    holds = False
    trk_period = 1.0 / cfg.tracker_rate_hz
    trk_next, trk_pending = 0.0, deque()
    target: tuple | None = None
    phase_t: dict[int, float] = {}
    placement = ""
    t_done = None
    t_stable = None
    while rig.t < cfg.exp2_timeout_s - 1e-9:
        t = rig.t
        arm.sample(t)
        tcp = arm.position
        # The tracker: BD = D - B from the scene truth at 30 Hz, available after its processing time.
        if t + 1e-9 >= trk_next:
            trk_pending.append((trk_next + cfg.tracker_latency_s, op.palm - tcp, EPOCH_US + int(round(trk_next * 1e6))))
            trk_next += trk_period
        while trk_pending and trk_pending[0][0] <= t + 1e-9:
            _, bd, u = trk_pending.popleft()
            target = (bd, u)
        if rig.tick % exec_every == 0:
            now = EPOCH_US + int(round(t * 1e6))
            o = rig.out
            x = Inputs(now=now, tcp_pose=arm.pose, q=arm.q, arm_utime=now, motion_done=arm.done,
                       hand_position=float(w.plant.encoders()[0]), current_ma=int(w.plant.currents_ma()[0]))
            if target is not None:
                x.target_bd, x.target_valid, x.target_quality, x.target_utime = target[0], True, 1.0, target[1]
            if o is not None:
                x.contact, x.stable, x.settle_time_s, x.grasp_utime = bool(o.epsilon), o.stable, o.settle_time_s, now
            for act in exe.step(x):
                if isinstance(act, Move):
                    arm.move(t, act.pose, act.speed, act.accel)
                elif isinstance(act, MoveJ):  # home, in joint space: the joints nearest the present ones, as
                    q = None if arm.q is None else ur5_ik(pose_to_matrix(act.pose), arm.q)  # as the UR's own IK
                    if q is None:
                        raise ValueError(f"moveJ to {act.pose}: no inverse kinematics")
                    arm.move_joints(t, q, act.speed, act.accel)
                elif isinstance(act, Stop):
                    arm.stop(t, 2.0)  # procs/executive.py --stop-decel
                elif isinstance(act, Grasp):
                    rig.mode = act.mode
            if exe.phase not in phase_t:
                phase_t[exe.phase] = t
            rig.phase = exe.phase
        # what procs/sim_world.py tells the operator, at the object rate (only read while both hold it)
        if rig.tick % object_every == 0 and op.phase == PLACED:
            holds = w.in_hand and w.object_truth().total_force_n > 0 and w.grip_margin_n > 0
        if op.step(dt, tcp, float(np.linalg.norm(arm.speed[:3])), holds) == "place":
            w.place_in_hand(handover=True)
            placement = w.events[-1].detail if w.events and w.events[-1].kind == "placed" else "placed"
        rig.step(arm.motion())
        if t_stable is None and rig.phase == PH.GRASP and rig.out is not None and rig.out.stable:
            t_stable = rig.t
        if w.state in (DEPOSITED, DROPPED):
            break
        if exe.phase in (PH.DONE, PH.ABORTED):
            if t_done is None:
                t_done = rig.t
            if w.state != FALLING or rig.t - t_done > cfg.land_wait_s:
                break
    tr = rig.trace()
    t_grasp = phase_t.get(PH.GRASP, math.nan)
    t_carry = phase_t.get(PH.CARRY, math.nan)
    t_release = phase_t.get(PH.RELEASE, math.inf)
    t_gend = t_carry if math.isfinite(t_carry) else min(t_release, rig.t)
    if math.isfinite(t_grasp):
        g = grasp_metrics(tr["t"], tr["mu"], tr["epsilon"], tr["current"], t_grasp, t_gend,
                          cfg.controller.setpoint, cfg.controller.band_frac)
        k = min(int(np.searchsorted(tr["t"], t_gend)), len(tr["t"]) - 1)
        defs = [tr[f"d{i}"][k] for i in range(N_FINGERS)]
    else:
        g = grasp_metrics(tr["t"][:0], tr["mu"][:0], tr["epsilon"][:0], tr["current"][:0], 0, 0)
        defs = [0.0] * N_FINGERS
    pmc_carry = mu_min = mu_max = float("nan")
    if math.isfinite(t_carry):
        m = (tr["t"] >= t_carry) & (tr["t"] < min(t_release, rig.t + 1))
        if np.any(m):
            pmc_carry = float(np.max(tr["current"][m]))
            mu_min, mu_max = float(np.min(tr["mu"][m])), float(np.max(tr["mu"][m]))
    slips = slip_starts(rig.events, t_release)
    outcome, score = score_handover(w.state, slips, math.isfinite(t_carry), placement != "")
    t_placed = next((ts for ts, k, _d in rig.events if k == "placed"), math.inf)
    steady = [(t_stable, t_carry)] if t_stable is not None and math.isfinite(t_carry) else []
    det = score_slip_detection(rig.sensors.shear_log, w.slip_episodes, (t_placed, min(t_release, rig.t)), steady,
                               tip_on_object=tip_on_object_from(tr))
    return TrialResult(
        experiment="exp2", controller=cfg.grasp, object=spec.id, name=spec.name, category=spec.category, trial=trial,
        seed=seed,
        world_seed=world_seed(seed), outcome=outcome, score=score, settle_time_s=g.settle_time_s,
        controller_settle_s=exe.settle_time_s if exe.settle_time_s >= 0 else float("nan"),
        first_contact_s=g.first_contact_s, pmc_ma=g.pmc_ma, overshoot_pct=g.overshoot_pct,
        oscillation=g.oscillation, final_mu=g.final_mu,
        contacts=contact_string(d > cfg.controller.contact_threshold for d in defs),
        n_contacts=int(sum(d > cfg.controller.contact_threshold for d in defs)),
        on_object="", slip_events=slips, slip_mm=float(w.slip_mm), duration_s=rig.t, placement=placement,
        pmc_carry_ma=pmc_carry, carry_mu_min=mu_min, carry_mu_max=mu_max, exec_phase=EXEC_PHASES[exe.phase],
        exec_detail=exe.detail, rendered_frames=rig.sensors.rendered,
        trace=_decimate(tr, cfg.trace_every) if cfg.trace_every else None, **_detection_fields(det),
    )


def score_handover(state: int, slips_before_release: int, stabilised: bool, placed: bool) -> tuple[str, float]:
    """The paper's score from the object's final state: (outcome, 1 / 0.5 / 0).

    stabilised: the executive saw a stable grasp and started the carry."""
    if state == DEPOSITED:
        return ("deposited", 1.0) if slips_before_release == 0 else ("deposited_after_slip", 0.5)
    if not placed:
        return "not_placed", 0.0
    if not stabilised:
        return "not_stabilised", 0.0
    if state == DROPPED:
        return "dropped", 0.0
    return f"not_deposited_{STATE_NAMES.get(state, state)}", 0.0


RUNNERS = {"exp1": run_exp1, "exp2": run_exp2}
