"""The simulated world: SoftHand plant + object contact + object state + load model, in lockstep.

No bus and no clock of its own: step(dt, motion) advances simulated time, so batch experiments run
faster than real time and the live world process can step it from its loop. Pure and deterministic:
the only randomness (the placement of the object in the hand) comes from the seeded Generator.

Frames: the hand frame is the TCP frame (the executive's convention): z = palm normal, out of the
palm; x = along the fingers; y = across the palm. Palm-up = hand z along world +z.

Load model (docs/physics.md):
- The object's load in the hand frame is f = m (g - a) (gravity and the TCP's linear acceleration,
  both rotated into the hand frame), plus torques from the COM's offset to the contact centroid and
  from angular acceleration.
- Along the palm normal: the palm pushes out (when the object is pressed on it), the fingertips push
  in with their forces times their support s_i; the object moves out by delta until the balance holds.
  Palm-down the weight presses on the fingertips, raising their indentation (what the grasp
  controller reads as too much deformation). If no delta balances the load (the tips' support fades
  as the object moves out), the rest must be carried by friction.
- In the palm plane (and any unbalanced normal load): friction, capacity mu (sum of fingertip normal
  forces) + mu_palm x palm force, against the tangential load plus torque / grip radius. Beyond it the
  object slips (kinetic friction), accumulating slip; when it has slipped out (or moved past the
  tips), it falls, ballistically, and lands in the bin (deposited) or not (dropped).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gentlegrasp.comms.channels import N_FINGERS
from gentlegrasp.sim.plant import SoftHandParams, SoftHandPlant

from .contact import HandGeometry, ObjectContact, Placement
from .objects import ObjectSpec

G = 9.81

# Object states (same codes as gentlegrasp_msgs.sim_object_t)
ON_OPERATOR, IN_HAND, SLIPPING, FALLING, DROPPED, DEPOSITED, ON_TABLE = range(7)
STATE_NAMES = {
    ON_OPERATOR: "on_operator", IN_HAND: "in_hand", SLIPPING: "slipping", FALLING: "falling",
    DROPPED: "dropped", DEPOSITED: "deposited", ON_TABLE: "on_table",
}


@dataclass(frozen=True)
class WorldParams:
    """Load-model and scene parameters; all [assumed] unless marked."""

    dt_s: float = 0.001  # lockstep substep: plant + load balance
    gravity_m_s2: float = G
    kinetic_friction_ratio: float = 0.8  # kinetic / static friction
    palm_friction_factor: float = 1.0  # palm pad friction = object friction x this (both rubber-like)
    skin_shear_stiffness_n_per_mm: float = 0.8  # tangential stiffness of a TacTip skin (renderer's shear)
    grip_radius_min_mm: float = 15.0  # smallest lever the contacts resist torque with
    palm_radius_mm: float = 25.0  # lever of the palm's friction against in-plane rotation
    # fingers on the side of a round object resist a lateral load with this multiple of their normal
    # force's lateral component (they press harder through their links as the object pushes sideways)
    enclosure_gain: float = 2.0
    slip_escape_min_mm: float = 15.0  # an object that slid this far (or half its length) is out
    slip_event_mm: float = 1.0  # a slip episode longer than this is reported as an event
    slip_damping_s: float = 0.05  # slip velocity decays with this time constant once friction holds
    max_delta_step_mm: float = 0.5  # quasi-static relaxation of delta: at most this per substep
    # Placement scatter per trial ("approximately the same orientation", paper Sec. IV-A); long objects
    # are placed less centrally (lateral sd grows with length).
    placement_sd_x_mm: float = 4.0
    placement_sd_y_mm: float = 5.0
    placement_sd_y_per_length: float = 0.08
    placement_sd_yaw_deg: float = 6.0
    # Scene (metres, robot base frame). The executive's bin pose is (0.25, -0.50, 0.30) palm down.
    bin_center_xy: tuple[float, float] = (0.25, -0.50)
    bin_half_size_xy: tuple[float, float] = (0.15, 0.15)
    bin_floor_z: float = 0.0
    floor_z: float = 0.0
    operator_palm_m: tuple[float, float, float] = (0.55, 0.10, 0.30)
    # -- what the calibrated model adds (gentlegrasp.sim.model; docs/physics.md). The defaults switch
    # every one of them off, which is the ideal model.
    # Skin viscoelasticity (quasi-linear, Fung): instantaneous stiffness (1 + gain) x the elastic law,
    # relaxing with this time constant.
    skin_viscoelastic_gain: float = 0.0
    skin_viscoelastic_tau_s: float = 1.0
    # Rate-dependent kinetic friction of the rubber-like skin: kinetic / static = kinetic_friction_ratio +
    # this x log10(1 + v / slip_ref_speed); 0 = a constant kinetic friction (and a slip that, once friction
    # holds again, dies away with slip_damping_s).
    kinetic_friction_per_decade: float = 0.0
    slip_ref_speed_mm_s: float = 1.0
    # Partial slip of each contact (Cattaneo-Mindlin): the skin's shear grows as 1 - (1 - T/(mu N))^(2/3)
    # towards 1.5 x its linear value at full slip, instead of linearly up to mu N.
    mindlin_shear: bool = False
    # Rubber friction falls with the load on a smooth contact (Schallamach): the real contact area grows
    # as N^(2/3), so the coefficient goes as (N / friction_reference_n)^-exponent; the object table's
    # coefficient is the one at the reference load. 0 = Coulomb (the same coefficient at any load).
    friction_load_exponent: float = 0.0
    # Tangential stiffness of each contact from Mindlin, k_t = 8 G a / (2 - nu), a = sqrt(R_tip d) the
    # Hertz contact radius at the skin's indentation d, G the skin's shear modulus (kPa; 0 = the fixed
    # skin_shear_stiffness_n_per_mm). Only with mindlin_shear.
    skin_shear_modulus_kpa: float = 0.0
    skin_poisson: float = 0.5
    friction_reference_n: float = 1.0
    # The contact spot moves over the tip as the object slides (sliding without rolling: by the slip x
    # R_tip / (R_tip + R_object) along a curved surface).
    slip_moves_contact: bool = False
    # The handover adds to the placement scatter (operator's hand and the arm's stop; added in quadrature).
    handover_sd_x_mm: float = 0.0
    handover_sd_y_mm: float = 0.0
    handover_sd_yaw_deg: float = 0.0


@dataclass
class HandMotion:
    """Where the hand is and how it moves this step (world = robot base frame)."""

    position_m: np.ndarray = field(default_factory=lambda: np.array([0.40, -0.25, 0.35]))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # world_from_hand; eye = palm up
    velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_accel_rad_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world frame

    @staticmethod
    def from_tcp(
        tcp_pose: Sequence[float],
        tcp_speed: Sequence[float] | None = None,
        tcp_accel: Sequence[float] | None = None,
        angular_accel: Sequence[float] | None = None,
    ) -> HandMotion:
        """From the arm's TCP pose (x y z rx ry rz, axis-angle) and speeds, as in sim_arm_t."""
        rv = np.asarray(tcp_pose[3:6], dtype=float)
        return HandMotion(
            position_m=np.asarray(tcp_pose[:3], dtype=float),
            rotation=rotvec_matrix(rv),
            velocity_m_s=np.zeros(3) if tcp_speed is None else np.asarray(tcp_speed[:3], dtype=float),
            accel_m_s2=np.zeros(3) if tcp_accel is None else np.asarray(tcp_accel[:3], dtype=float),
            angular_accel_rad_s2=np.zeros(3) if angular_accel is None else np.asarray(angular_accel, dtype=float),
        )

    @staticmethod
    def turned_about_x(angle_rad: float, position_m: Sequence[float] = (0.40, -0.25, 0.35)) -> HandMotion:
        """Palm up turned by angle about the world x axis (pi = palm down, the executive's carry)."""
        return HandMotion(position_m=np.asarray(position_m, dtype=float), rotation=rotvec_matrix([angle_rad, 0, 0]))


def rotvec_matrix(rv: Sequence[float]) -> np.ndarray:
    """Rodrigues: axis-angle -> rotation matrix."""
    v = np.asarray(rv, dtype=float)
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * (kx @ kx)


def matrix_quaternion(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    m = np.asarray(r, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + m[i, i] - m[j, j] - m[k, k]))
        q = np.zeros(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _sum(xs: list[float]) -> float:
    """Left to right from 0.0: how numpy sums fewer than eight numbers, so list code gives its result."""
    t = 0.0
    for x in xs:
        t += x
    return t


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def _ratio(demand: float, capacity: float) -> float:
    """demand / capacity, inf when something must be held by nothing."""
    if capacity > 0.0:
        return demand / capacity
    return 0.0 if demand <= 1e-12 else math.inf


@dataclass
class FingerContact:
    """One fingertip's contact, what the tactile renderer needs."""

    in_contact: bool = False
    indentation_mm: float = 0.0
    contact_x: float = 0.0  # on the tip, -1 (base of the pad) .. 1 (tip end)
    contact_y: float = 0.0  # across the tip, -1..1
    shear_x: float = 0.0  # tangential skin displacement, mm
    shear_y: float = 0.0
    force_n: float = 0.0
    closure: float = 0.0
    on_object: bool = False  # pressing on the object (False: on the palm, or free)


@dataclass
class ObjectTruth:
    """Object ground truth."""

    object_id: int
    name: str
    state: int
    position_m: np.ndarray
    quaternion: np.ndarray  # w x y z
    grip_margin_n: float  # friction capacity minus tangential load; < 0 slips
    slip_mm: float  # accumulated slip
    total_force_n: float  # sum of fingertip normal forces on the object
    delta_mm: float  # displacement away from the palm
    palm_force_n: float  # normal force between the object and the palm
    load_n: np.ndarray  # load in the hand frame, N


@dataclass
class SlipEpisode:
    """Ground truth of one slip: from the first step the object moved against the skin until it stopped
    (end None while it slides, or when it left the hand sliding). Read only by scoring."""

    onset_s: float
    end_s: float | None = None
    mm: float = 0.0
    fell: bool = False


@dataclass(frozen=True)
class WorldEvent:
    time_s: float
    kind: str  # placed, slip, falling, dropped, deposited
    object_id: int
    detail: str


class World:
    """One object, the SoftHand, the arm's motion as input."""

    def __init__(
        self,
        spec: ObjectSpec,
        seed: int = 0,
        plant_params: SoftHandParams | None = None,
        params: WorldParams | None = None,
        hand: HandGeometry | None = None,
        skin_force=None,
        state: int = ON_OPERATOR,
        plant: SoftHandPlant | None = None,
    ) -> None:
        self.spec = spec
        self.params = params or WorldParams()
        self.hand = hand or HandGeometry()
        self.rng = np.random.default_rng(seed)
        self._skin_force = skin_force
        # A new trial may carry on with the same hand (the one behind the firmware emulator's pty).
        self.plant = plant if plant is not None else SoftHandPlant(plant_params)
        self.plant.set_contact(None)  # no object in the hand until place_in_hand()
        self.contact: ObjectContact | None = None
        self.state = state
        self.time_s = 0.0
        self.events: list[WorldEvent] = []
        self.motion = HandMotion()
        self.slip_mm = 0.0
        self.slip_xy_mm = np.zeros(2)
        self._slip_speed = 0.0  # mm/s
        self._episode_slip = 0.0
        self._slip_reported = False
        self.grip_margin_n = 0.0
        self._utilisation = 0.0
        self.load_hand_n = np.zeros(3)
        self._frame: tuple | None = None  # _hand_frame's cache
        ext = np.asarray(spec.extent_mm) * 1e-3
        m = spec.mass_kg
        self._inertia = (m / 12.0 * np.array([ext[1] ** 2 + ext[2] ** 2, ext[0] ** 2 + ext[2] ** 2,
                                              ext[0] ** 2 + ext[1] ** 2])).tolist()
        self._palm_force = 0.0
        self._shear = np.zeros((N_FINGERS, 2))
        self.slip_episodes: list[SlipEpisode] = []  # ground truth for scoring slip detection
        # Where the object waits before the handover; the live world sets it from its operator model.
        self.operator_position_m = np.asarray(self.params.operator_palm_m, dtype=float).copy()
        self._position = self.operator_position_m.copy()
        self._velocity = np.zeros(3)
        self._rotation = np.eye(3)
        self._yaw = np.eye(3)

    # -- scenario ---------------------------------------------------------------------------------
    def draw_placement(self, handover: bool = False) -> Placement:
        """The seeded placement; a handover (the operator's hand meeting the arm's) scatters more."""
        p = self.params
        sd_y = p.placement_sd_y_mm + p.placement_sd_y_per_length * max(0.0, self.spec.extent_mm[1] - 60.0)
        sd_x, sd_yaw = p.placement_sd_x_mm, p.placement_sd_yaw_deg
        if handover:
            sd_x, sd_y = math.hypot(sd_x, p.handover_sd_x_mm), math.hypot(sd_y, p.handover_sd_y_mm)
            sd_yaw = math.hypot(sd_yaw, p.handover_sd_yaw_deg)
        return Placement.draw(self.spec, self.rng, sd_x, sd_y, sd_yaw)

    def place_in_hand(self, placement: Placement | None = None, handover: bool = False) -> Placement:
        """The object is put on the (open) hand's palm; placement drawn if not given (with the handover's
        extra scatter when the operator hands it over)."""
        if self.state not in (ON_OPERATOR, ON_TABLE):
            raise RuntimeError(f"cannot place: object is {STATE_NAMES[self.state]}")
        pl = placement if placement is not None else self.draw_placement(handover)
        p = self.params
        self.contact = ObjectContact(self.spec, pl, self.hand, self._skin_force, p.skin_viscoelastic_gain,
                                     p.skin_viscoelastic_tau_s)
        self._yaw = rotvec_matrix([0.0, 0.0, math.radians(pl.yaw_deg)])
        self.plant.set_contact(self.contact)
        self.state = IN_HAND
        self.slip_mm, self.slip_xy_mm = 0.0, np.zeros(2)
        self._event("placed", f"x={pl.x_mm:.1f} y={pl.y_mm:.1f} mm yaw={pl.yaw_deg:.1f} deg")
        self._update_pose()
        return pl

    def _event(self, kind: str, detail: str = "") -> None:
        self.events.append(WorldEvent(self.time_s, kind, self.spec.id, detail))

    def pop_events(self) -> list[WorldEvent]:
        out, self.events = self.events, []
        return out

    # -- stepping -----------------------------------------------------------------------------------
    def step(self, dt: float, motion: HandMotion | None = None) -> None:
        """Advance dt seconds with the hand moving as `motion` (kept from the last call if None)."""
        if motion is not None:
            self.motion = motion
        n = max(1, int(math.ceil(dt / self.params.dt_s - 1e-9)))
        h = dt / n
        for _ in range(n):
            self.plant.step(h)
            self._substep(h)
            self.time_s += h
            if self.contact is not None and self.contact.qlv_gain:
                self.contact.relax(self.plant.finger_closure, h)

    def _substep(self, h: float) -> None:
        if self.state in (IN_HAND, SLIPPING):
            self._in_hand(h)
        elif self.state == FALLING:
            self._fall(h)
        else:
            self._update_pose()

    def _hand_frame(self) -> tuple[np.ndarray, list[float], list[float]]:
        """(load on the object in the hand frame (N), the same as floats, angular acceleration in the hand
        frame), computed once per motion: the motion changes at the arm's rate, the step runs at 1 kHz."""
        mo = self.motion
        key = (mo, mo.rotation, mo.accel_m_s2, mo.angular_accel_rad_s2)  # held, so no identity is reused
        if self._frame is not None and all(a is b for a, b in zip(self._frame[0], key, strict=True)):
            return self._frame[1]
        r = mo.rotation
        g_hand = r.T @ np.array([0.0, 0.0, -self.params.gravity_m_s2])
        a_hand = r.T @ mo.accel_m_s2
        load = self.spec.mass_kg * (g_hand - a_hand)  # N, hand frame
        load.setflags(write=False)
        out = (load, load.tolist(), (r.T @ mo.angular_accel_rad_s2).tolist())
        self._frame = (key, out)
        return out

    def _in_hand(self, h: float) -> None:
        # Five fingers: plain floats and lists, not numpy arrays, whose per-call cost on five elements is
        # most of a step. Every expression keeps the array form's operations and order (sums left to
        # right, as numpy adds fewer than eight numbers; np.maximum's choice between equal zeros), so
        # the numbers are the same.
        p, c, spec = self.params, self.contact, self.spec
        g = c.geometry
        m = spec.mass_kg
        load, (l0, l1, l2), alpha = self._hand_frame()
        self.load_hand_n = load
        pen = c.object_penetration(self.plant.finger_closure)
        f, kc = c.object_forces_and_stiffness(pen)
        k_link = self.plant.params.link_stiffness_n / self.hand.travel_mm  # N/mm at the tip
        k_ser = [(k * k_link / (k + k_link if k + k_link > 1e-12 else 1e-12)) if k > 0 else 0.0 for k in kc]
        esc_l = c.escape_list

        # --- normal balance (z): palm + fingertips' support vs the load -------------------------------
        delta = c.delta_mm
        s_now = c.support_list_at(delta)
        k_palm = 1.0 / (1.0 / self.hand.palm_stiffness_n_per_mm + 1.0 / spec.stiffness_n_per_mm)
        palm = k_palm * max(0.0, -delta)
        fz = l2
        support = _sum([s * fi for s, fi in zip(s_now, f, strict=True)])
        # Largest support reachable by moving further out (the tips follow through their links); only
        # needed when the present support does not already carry the load.
        if fz > support:
            esc = g.escape_mm[np.isfinite(g.escape_mm)]
            far = max(delta, float(np.max(esc))) if esc.size else delta
            cand = np.linspace(delta, far, 24)
            a_now = c.approach_mm(delta)
            sup_g, app_g = c.support_grid(cand)
            fa, ka = np.array(f), np.array(k_ser)
            sup_cand = np.sum(sup_g * np.maximum(0.0, fa + ka * (app_g - a_now)), axis=1)
            best = int(np.argmax(sup_cand))
            sup_max, best_delta = float(sup_cand[best]), float(cand[best])
        else:
            sup_max, best_delta = support, delta
        leftover = 0.0
        net_out = palm + fz - support  # net force pushing the object out of the palm (N)
        kz = _sum([s * s * k for s, k in zip(s_now, k_ser, strict=True)]) + (k_palm if delta <= 0.0 else 0.0) + 1e-3
        if fz > sup_max and net_out > 0.0:
            # No balance: the tips hold what they can at the best delta, friction must take the rest.
            leftover = fz - sup_max
            step = min(max(best_delta - delta, -p.max_delta_step_mm), p.max_delta_step_mm)
        else:
            step = min(max(net_out / kz, -p.max_delta_step_mm), p.max_delta_step_mm)
        delta_new = delta + step
        self._palm_force = k_palm * max(0.0, -delta_new)

        # --- friction: tangential load + unbalanced normal load + torques ----------------------------
        mu = spec.friction
        f_tot = _sum(f)
        palm_f = self._palm_force
        mu_palm = mu * p.palm_friction_factor
        if p.friction_load_exponent > 0.0:
            # load-dependent coefficients: each contact's capacity is mu(N) N; mu is then the tips' mean
            tip_cap = _sum([mu * self._load_factor(fi) * fi for fi in f])
            mu = tip_cap / f_tot if f_tot > 0.0 else mu
            mu_palm *= self._load_factor(palm_f)
        cap_lin = mu * f_tot + mu_palm * palm_f
        # Enclosure: fingers touching the object's side (lateral offset on a round section) push back
        # on lateral loads with a share of their normal force; only the rest is left to friction.
        side = -_sign(l1)  # fingers on the side the load pushes towards have lateral < 0 for +y
        cap_y = p.enclosure_gain * _sum([fi * a if (sl == side and fi > 0.0) else 0.0
                                         for fi, a, sl in zip(f, c.lateral_sine_abs(), c.lateral_sign, strict=True)])
        f_y = math.copysign(max(0.0, abs(l1) - cap_y), l1)
        lin = [l0, f_y, leftover]
        ys = self.hand.finger_y_mm
        if f_tot > 0:
            yc = _sum([fi * y for fi, y in zip(f, ys, strict=True)]) / f_tot
            spread = math.sqrt(_sum([fi * ((y - yc) * (y - yc)) for fi, y in zip(f, ys, strict=True)]) / f_tot)
        else:
            yc, spread = 0.0, 0.0
        r_grip = max(p.grip_radius_min_mm, spread) * 1e-3
        sx, sy = self.slip_xy_mm.tolist()
        ex = (c.placement.x_mm + sx) * 1e-3  # COM offset from the contact centroid, m
        ey = (c.placement.y_mm + sy - yc) * 1e-3
        i0, i1, i2 = self._inertia
        # in-plane rotation (about the palm normal): friction of the spread contacts and the palm
        tau_z = abs(ex * l1 - ey * l0 + i2 * alpha[2])
        cap_z = mu * f_tot * r_grip + mu_palm * palm_f * p.palm_radius_mm * 1e-3
        lin_n = math.sqrt(lin[0] * lin[0] + lin[1] * lin[1] + lin[2] * lin[2])
        util = math.hypot(_ratio(lin_n, cap_lin), _ratio(tau_z, cap_z))
        # tilting (about in-plane axes): the palm takes it when loaded; else the fingertips' couple
        if palm_f <= 0.0:
            tau_t = math.hypot(ey * max(0.0, fz) + i0 * alpha[0], ex * max(0.0, fz) + i1 * alpha[1])
            cap_t = _sum([fi * s * abs(y - yc) for fi, s, y in zip(f, s_now, ys, strict=True)]) * 1e-3 \
                + mu * f_tot * r_grip
            util = max(util, _ratio(tau_t, cap_t))
        self.grip_margin_n = cap_lin * (1.0 - util) if math.isfinite(util) else -lin_n
        self._utilisation = util

        # --- slip ------------------------------------------------------------------------------
        was_slipping = self._slip_speed > 0.0
        kinetic = self.kinetic_ratio(self._slip_speed)
        if util > 1.0 or was_slipping:
            if math.isfinite(util) and cap_lin > 0.0:
                excess = (util - kinetic) * cap_lin
            else:
                excess = max(lin_n, m * p.gravity_m_s2 * 0.1)
            if util > 1.0 or excess > 0.0:
                self._slip_speed = max(0.0, self._slip_speed + 1e3 * excess / m * h)  # mm/s
            elif p.kinetic_friction_per_decade > 0.0:
                # rate-dependent friction: friction now exceeds the demand and brakes the object to rest
                self._slip_speed = max(0.0, self._slip_speed + 1e3 * excess / m * h)
            else:
                self._slip_speed *= math.exp(-h / p.slip_damping_s)
                if self._slip_speed < 0.5:
                    self._slip_speed = 0.0
        if self._slip_speed > 0.0 and not was_slipping:
            self.slip_episodes.append(SlipEpisode(self.time_s))
        elif was_slipping and self._slip_speed <= 0.0 and self.slip_episodes:
            self.slip_episodes[-1].end_s = self.time_s
        ds = self._slip_speed * h
        if ds > 0.0:
            direction = [v / lin_n for v in lin] if lin_n > 1e-9 else [1.0, 0.0, 0.0]
            sx, sy = sx + ds * direction[0], sy + ds * direction[1]
            self.slip_xy_mm = np.array([sx, sy])
            delta_new += ds * direction[2]
            self.slip_mm += ds
            self._episode_slip += ds
            if self.slip_episodes:
                self.slip_episodes[-1].mm += ds
            if self.state == IN_HAND:
                self.state = SLIPPING
            if not self._slip_reported and self._episode_slip > p.slip_event_mm:
                self._slip_reported = True
                self._event("slip", f"slipping, margin {self.grip_margin_n:.2f} N")
        elif self.state == SLIPPING:
            self.state = IN_HAND
            if self._slip_reported:
                self._event("slip", f"stopped after {self._episode_slip:.1f} mm")
            self._episode_slip, self._slip_reported = 0.0, False
        c.delta_mm = delta_new

        # --- shear on each skin (renderer): the fingertips' share of the friction load ------------
        if f_tot > 0 and cap_lin > 0:
            share = min(1.0, mu * f_tot / cap_lin)  # the palm's friction carries the rest
            # the normal load carried by friction runs along the finger
            t0, t1 = lin[0] * share + lin[2] * share, lin[1] * share
            k_skin = p.skin_shear_stiffness_n_per_mm
            rows = []
            if p.mindlin_shear:
                # partial slip: the traction a sliding contact transmits is the kinetic friction at its speed
                limit = min(1.0, kinetic) if self._slip_speed > 0.0 else 1.0
                ks = [k_skin] * N_FINGERS
                if p.skin_shear_modulus_kpa > 0.0:  # Mindlin's k_t = 8 G a / (2 - nu), N/mm with a in mm
                    # the shear modulus relaxes as the normal one does (the same material; a load comes on
                    # over about a second, slow against the relaxation)
                    gk = (8.0 * p.skin_shear_modulus_kpa * 1e-3 / (2.0 - p.skin_poisson)
                          / (1.0 + p.skin_viscoelastic_gain))
                    rt = self.hand.tip_radius_mm
                    ks = [max(0.05, gk * math.sqrt(rt * max(d, 0.0)))
                          for d in c.skin_indentation_mm(self.plant.finger_closure).tolist()]
                for fi, k_skin in zip(f, ks, strict=True):
                    s0, s1 = fi / f_tot * t0, fi / f_tot * t1
                    cap = mu * fi
                    mag = math.sqrt(s0 * s0 + s1 * s1)
                    if cap <= 0.0 or mag <= 0.0:
                        rows.append((0.0, 0.0))
                        continue
                    ratio = min(mag / cap, limit)
                    disp = 1.5 * cap / k_skin * (1.0 - (1.0 - ratio) ** (2.0 / 3.0))  # Mindlin's tangential compliance
                    rows.append((s0 / mag * disp, s1 / mag * disp))
            else:
                for fi in f:
                    s0, s1 = fi / f_tot * t0, fi / f_tot * t1
                    cap = mu * fi
                    mag = math.sqrt(s0 * s0 + s1 * s1)
                    if mag > cap:
                        mm = max(mag, 1e-12)
                        s0, s1 = s0 * cap / mm, s1 * cap / mm
                    rows.append((s0 / k_skin, s1 / k_skin))
            self._shear = np.array(rows)
        else:
            self._shear = np.zeros((N_FINGERS, 2))

        # --- has it left the hand? ------------------------------------------------------------
        along = math.hypot(sx, sy)
        d0, d1 = sx / max(along, 1e-12), sy / max(along, 1e-12)
        half_len = 0.5 * (abs(d0) * spec.extent_mm[0] + abs(d1) * spec.extent_mm[1])
        out_slip = along > max(p.slip_escape_min_mm, half_len)
        d = c.delta_mm
        out_tips = d > 0.0 and not any(on and d < e and s > 0.0
                                       for on, e, s in zip(c.on_object_list, esc_l, c.support_list_at(d), strict=True))
        off_palm = d > 0.0 and f_tot <= 0.0 and fz > 0.0
        self._update_pose()
        if out_slip or out_tips or off_palm:
            why = "slipped out" if out_slip else ("passed the fingertips" if out_tips else "nothing holds it")
            self._release(why)

    def _load_factor(self, normal_n: float) -> float:
        """Schallamach's load dependence of rubber friction, (N / N0)^-n, at most 2 (a very light touch)."""
        p = self.params
        if normal_n <= 0.0:
            return 1.0
        return min(2.0, (normal_n / p.friction_reference_n) ** -p.friction_load_exponent)

    def kinetic_ratio(self, speed_mm_s: float) -> float:
        """Kinetic / static friction at a sliding speed (constant unless the friction is rate-dependent)."""
        p = self.params
        if p.kinetic_friction_per_decade <= 0.0:
            return p.kinetic_friction_ratio
        rise = math.log10(1.0 + speed_mm_s / p.slip_ref_speed_mm_s)
        return p.kinetic_friction_ratio + p.kinetic_friction_per_decade * rise

    def _release(self, why: str) -> None:
        if self._slip_speed > 0.0 and self.slip_episodes and self.slip_episodes[-1].end_s is None:
            self.slip_episodes[-1].end_s, self.slip_episodes[-1].fell = self.time_s, True
        self.state = FALLING
        self._velocity = np.asarray(self.motion.velocity_m_s, dtype=float).copy()
        self.contact.present = False
        self._shear = np.zeros((N_FINGERS, 2))
        self.grip_margin_n = 0.0
        self._slip_speed = 0.0
        self._event("falling", why)

    def _fall(self, h: float) -> None:
        p = self.params
        self._velocity = self._velocity + np.array([0.0, 0.0, -p.gravity_m_s2]) * h
        self._position = self._position + self._velocity * h
        cx, cy = p.bin_center_xy
        hx, hy = p.bin_half_size_xy
        in_bin = abs(self._position[0] - cx) <= hx and abs(self._position[1] - cy) <= hy
        floor = p.bin_floor_z if in_bin else p.floor_z
        if self._position[2] - 0.5e-3 * self.spec.extent_mm[2] <= floor:
            self._position[2] = floor + 0.5e-3 * self.spec.extent_mm[2]
            self._velocity = np.zeros(3)
            if in_bin:
                self.state = DEPOSITED
                self._event("deposited", f"slip {self.slip_mm:.1f} mm")
            else:
                self.state = DROPPED
                self._event("dropped", f"at ({self._position[0]:.2f}, {self._position[1]:.2f}) m")

    def _update_pose(self) -> None:
        if self.state in (IN_HAND, SLIPPING) and self.contact is not None:
            c = self.contact
            local = np.array([
                c.placement.x_mm + self.slip_xy_mm[0],
                c.placement.y_mm + self.slip_xy_mm[1],
                0.5 * self.spec.extent_mm[2] + c.delta_mm,
            ]) * 1e-3
            r = self.motion.rotation
            self._position = np.asarray(self.motion.position_m, dtype=float) + r @ local
            self._rotation = r @ self._yaw
        elif self.state in (ON_OPERATOR, ON_TABLE):
            self._position = np.asarray(self.operator_position_m, dtype=float).copy()

    # -- state for the renderer and ground truth ----------------------------------------------------
    def finger_contacts(self) -> list[FingerContact]:
        q = self.plant.finger_closure
        force = self.plant.finger_force
        if self.contact is None:
            return [FingerContact(closure=float(q[i])) for i in range(N_FINGERS)]
        c = self.contact
        ind = c.skin_indentation_mm(q)
        on = c.object_touch(q)
        cx, cy = c.contact_position(q, self.slip_xy_mm if self.params.slip_moves_contact else None)
        out = []
        for i in range(N_FINGERS):
            touching = bool(force[i] > 0.0)
            out.append(FingerContact(
                in_contact=touching,
                indentation_mm=float(ind[i]),
                contact_x=float(cx[i]) if touching else 0.0,
                contact_y=float(cy[i]) if touching else 0.0,
                shear_x=float(self._shear[i, 0]) if on[i] else 0.0,
                shear_y=float(self._shear[i, 1]) if on[i] else 0.0,
                force_n=float(force[i]),
                closure=float(q[i]),
                on_object=bool(on[i]),
            ))
        return out

    def object_truth(self) -> ObjectTruth:
        total = 0.0
        if self.contact is not None and self.state in (IN_HAND, SLIPPING):
            c = self.contact
            total = _sum(c.object_forces_and_stiffness(c.object_penetration(self.plant.finger_closure))[0])
        return ObjectTruth(
            object_id=self.spec.id,
            name=self.spec.name,
            state=self.state,
            position_m=self._position.copy(),
            quaternion=matrix_quaternion(self._rotation),
            grip_margin_n=self.grip_margin_n if self.state in (IN_HAND, SLIPPING) else 0.0,
            slip_mm=self.slip_mm,
            total_force_n=total,
            delta_mm=self.contact.delta_mm if self.contact is not None else 0.0,
            palm_force_n=self._palm_force if self.state in (IN_HAND, SLIPPING) else 0.0,
            load_n=self.load_hand_n.copy(),
        )

    @property
    def in_hand(self) -> bool:
        return self.state in (IN_HAND, SLIPPING)
