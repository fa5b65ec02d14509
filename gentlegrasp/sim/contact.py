"""Contact between the SoftHand's fingertips and an object placed in the hand.

A ContactModel (gentlegrasp.sim.plant) built from an ObjectSpec and a placement:

- Geometry -> which fingers touch and at what closure. Each finger sweeps an "aperture": the size of
  the object its tip reaches at closure q, A(q) = A1 + (A0 - A1) (1 - q)^gamma (A0 open, A1 closed).
  The object's size under finger i (its chord at the finger's lateral position, for the placement's
  offset and yaw) gives the closure c_i at which that tip touches. A finger that misses the object
  curls on until its tip meets the palm (palm_contact_closure), which the TacTip also feels.
- After touching, the penetration p_i = (q_i - c_i) x travel + (object pushed towards the tip) is
  shared by two springs in series: the fingertip skin (skin law from gentlegrasp.sim.tactip) and the
  object's surface (stiffness_n_per_mm). Soft objects take most of it, rigid ones none.
- The object can move away from the palm by delta (mm; the world sets it from the load balance).
  That pushes into finger i by its "support" s_i (how much of its contact normal faces the palm: high
  for small objects the fingers curl over, low for large ones touched from the side); s_i fades to
  zero once the object has moved delta_escape_i out (the tips have slid past its widest part).

- The contact is viscoelastic when `viscoelastic_gain` g > 0 (the calibrated model): a quasi-linear
  viscoelastic law (Fung), F = (F_e(p) + g (F_e(p) - F_e(x))) / (1 + g), with the relaxed penetration x
  following p with the time constant tau. A quick press meets the elastic law F_e (the skin law, an
  indentation-test modulus); held, the force relaxes to F_e / (1 + g), so under the constant pull of
  the links the skin creeps further in. The world advances x (`relax`) after each plant step; within
  a step x is fixed, so the force stays non-decreasing in the closure (what the plant's link solve needs).

Pure and deterministic: the placement is drawn from a numpy Generator the caller seeds.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gentlegrasp.comms.channels import N_FINGERS
from gentlegrasp.sim.plant import FINGERTIP_TRAVEL_MM

from .objects import ObjectSpec


# -- the skin law ------------------------------------------------------------------------------
# The tactile engineer owns the skin's force-indentation law (gentlegrasp.sim.tactip). Until that module
# exists this falls back to a Hertz-like F = k d^1.5 with the same role; the fallback is used only if
# the import fails.
def _fallback_skin_force_n(indentation_mm: float | np.ndarray) -> float | np.ndarray:
    d = np.maximum(0.0, np.asarray(indentation_mm, dtype=float))
    return 0.5 * d**1.5


def default_skin_force() -> Callable[[float], float]:
    """The skin law F(d) (N from mm) from gentlegrasp.sim.tactip, or the fallback."""
    try:
        from gentlegrasp.sim.tactip import skin_force_n  # type: ignore[attr-defined]
    except ImportError:
        return _fallback_skin_force_n  # type: ignore[return-value]
    return skin_force_n


class SeriesSpring:
    """Fingertip skin in series with a linear surface stiffness k (N/mm): penetration p = d + F(d)/k.

    Tabulated once (the skin law is monotonic), so a lookup is two np.interp calls whatever the law.
    """

    def __init__(self, k_n_per_mm: float, skin_force: Callable[[float], float], d_max_mm: float = 12.0) -> None:
        if not k_n_per_mm > 0:
            raise ValueError("surface stiffness must be positive")
        self.k = float(k_n_per_mm)
        d = d_max_mm * np.linspace(0.0, 1.0, 600) ** 2  # dense near zero, where the law bends
        f = np.array([float(skin_force(float(x))) for x in d])
        if np.any(np.diff(f) < 0):
            raise ValueError("skin law must be non-decreasing in indentation")
        self.d_grid = d
        self.f_grid = f
        self.p_grid = d + f / self.k
        # beyond the table: keep the last slopes
        self._dp = self.p_grid[-1] - self.p_grid[-2]
        self._slope_d = (d[-1] - d[-2]) / self._dp
        self._slope_f = (f[-1] - f[-2]) / self._dp
        seg = np.diff(f) / np.diff(self.p_grid)
        self._seg_slope = np.concatenate([seg, [self._slope_f]])
        # the same tables as Python lists, for the scalar lookups of the link solve (force1, stiffness1)
        self._p_list, self._f_list = self.p_grid.tolist(), self.f_grid.tolist()
        self._slope_list = self._seg_slope.tolist()
        self._p_end, self._f_end = float(self.p_grid[-1]), float(self.f_grid[-1])

    def skin_indentation_mm(self, p: np.ndarray) -> np.ndarray:
        p = np.maximum(0.0, p)
        d = np.interp(p, self.p_grid, self.d_grid)
        over = p > self.p_grid[-1]
        if np.any(over):
            d = np.where(over, self.d_grid[-1] + (p - self.p_grid[-1]) * self._slope_d, d)
        return d

    def force_n(self, p: np.ndarray) -> np.ndarray:
        p = np.maximum(0.0, p)
        f = np.interp(p, self.p_grid, self.f_grid)
        over = p > self.p_grid[-1]
        if np.any(over):
            f = np.where(over, self.f_grid[-1] + (p - self.p_grid[-1]) * self._slope_f, f)
        return f

    def stiffness(self, p: np.ndarray) -> np.ndarray:
        """dF/dp (N/mm) of the table's segment at p, for Newton steps and the world's load balance."""
        p = np.maximum(0.0, np.asarray(p, dtype=float))
        idx = np.searchsorted(self.p_grid, p, side="right") - 1
        return self._seg_slope[np.minimum(np.maximum(idx, 0), self._seg_slope.size - 1)]

    def force_and_stiffness(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.force_n(p), self.stiffness(p)

    # Scalar forms of force_n and stiffness for one penetration. They give the same numbers as the
    # array forms (np.interp's own steps: the bracketing segment by bisection, an exact hit returns the
    # table value, else slope * (p - p_j) + f_j), without numpy's per-call cost on five-element arrays,
    # which would make the link solve most of the live world's CPU (docs/perf-physics.md).
    def force1(self, p: float) -> float:
        if p < 0.0:
            p = 0.0
        if p > self._p_end:
            return self._f_end + (p - self._p_end) * self._slope_f
        xp, fp = self._p_list, self._f_list
        j = bisect_right(xp, p) - 1
        if j >= len(xp) - 1 or xp[j] == p:
            return fp[j]
        return (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]) * (p - xp[j]) + fp[j]

    def stiffness1(self, p: float) -> float:
        if p < 0.0:
            p = 0.0
        j = bisect_right(self._p_list, p) - 1
        return self._slope_list[min(max(j, 0), len(self._slope_list) - 1)]


@dataclass(frozen=True)
class HandGeometry:
    """SoftHand grasp geometry. All [assumed] from the SoftHand's size (palm ~85 mm wide, fingers
    ~100 mm, power grasps of ~20-120 mm objects) - no published figures for these."""

    # lateral position of each finger (thumb, index, middle, ring, little) across the palm, mm (+ = radial)
    finger_y_mm: tuple[float, ...] = (24.0, 28.0, 8.0, -12.0, -30.0)
    # a finger touches an object whose surface lies within this distance of the finger's centreline, mm
    finger_halfwidth_mm: float = 9.0
    # aperture (object size reached) at closure 0 and 1, per finger, mm; and the curve's exponent
    aperture_open_mm: tuple[float, ...] = (115.0, 130.0, 135.0, 130.0, 120.0)
    aperture_closed_mm: tuple[float, ...] = (18.0, 8.0, 8.0, 8.0, 8.0)
    aperture_exponent: float = 1.2
    # fingertip travel per unit closure, mm (same constant as the plant's scripted objects)
    travel_mm: float = FINGERTIP_TRAVEL_MM
    # a finger that misses the object meets the palm at this closure; the palm pad's stiffness, N/mm
    palm_contact_closure: tuple[float, ...] = (0.86, 0.95, 0.95, 0.95, 0.95)  # thumb meets the index side
    palm_pad_stiffness_n_per_mm: float = 6.0
    # the palm under the object (series with the object's stiffness), N/mm
    palm_stiffness_n_per_mm: float = 15.0
    # object placed this much towards the fingertips (mm) reaches a tip as if this much bigger per mm
    x_offset_gain: float = 0.6
    # the thumb presses mostly from the side: its support is this fraction of a finger's
    thumb_support_factor: float = 0.5
    # support of a finger curled over an object of size w: clip(support_max - support_slope w/A0, lo, hi)
    support_max: float = 0.95
    support_slope: float = 1.1
    support_min: float = 0.12
    # how far the object must move out (as a fraction of w x support) for the tips to slide past it
    escape_fraction: float = 0.6
    escape_min_mm: float = 3.0
    # fingertip radius for the contact position on the tip, mm
    tip_radius_mm: float = 10.0
    # the distance on the tip that contact_x = 1 stands for: the TacTip's outermost pin ring (8 x 1.1 mm)
    tip_contact_scale_mm: float = 8.8

    def closure_at_size(self, finger: int, size_mm: float) -> float:
        """Closure at which finger's tip reaches an object of this size (under it)."""
        a0, a1 = self.aperture_open_mm[finger], self.aperture_closed_mm[finger]
        if size_mm >= a0:
            return 0.0
        if size_mm <= a1:
            return 1.0
        return 1.0 - ((size_mm - a1) / (a0 - a1)) ** (1.0 / self.aperture_exponent)


@dataclass(frozen=True)
class Placement:
    """Where the operator put the object in the hand: offset (mm) along the fingers (x) and across the
    palm (y), and a yaw about the palm normal (deg)."""

    x_mm: float = 0.0
    y_mm: float = 0.0
    yaw_deg: float = 0.0

    @staticmethod
    def nominal(spec: ObjectSpec) -> Placement:
        """The "most natural position": small objects between thumb, index and middle; larger ones
        centred on the palm."""
        ext_y = spec.extent_mm[1]
        y = 14.0 if ext_y < 45 else (6.0 if ext_y < 80 else 0.0)
        return Placement(0.0, y, 0.0)

    @staticmethod
    def draw(spec: ObjectSpec, rng: np.random.Generator, sd_x_mm: float = 4.0, sd_y_mm: float = 5.0,
             sd_yaw_deg: float = 6.0) -> Placement:
        """Nominal placement plus a trial-to-trial scatter ("approximately the same orientation")."""
        n = Placement.nominal(spec)
        dx, dy, dyaw = rng.normal(0.0, 1.0, 3)
        return Placement(n.x_mm + sd_x_mm * dx, n.y_mm + sd_y_mm * dy, n.yaw_deg + sd_yaw_deg * dyaw)


def _chord(width: float, depth_size: float, offset: float) -> float:
    """Size under a finger at lateral `offset` from the centre of a round section of lateral `width`
    and wrap size `depth_size` (ellipse); 0 when the finger misses."""
    r = 0.5 * width
    if offset >= r:
        return 0.0
    return depth_size * math.sqrt(1.0 - (offset / r) ** 2)


def size_under_finger(spec: ObjectSpec, placement: Placement, finger_y: float, halfwidth: float) -> tuple[float, float]:
    """(wrap size, signed lateral offset object-finger) of the object under a finger at finger_y.

    Wrap size = the dimension the finger curls around (0 = misses). The lateral offset says where on
    the tip the contact is. Cylinders lie across the palm; yaw tilts their section and footprint.
    """
    s = spec.size
    dy = finger_y - placement.y_mm
    yaw = math.radians(placement.yaw_deg)
    cy, sy = abs(math.cos(yaw)), abs(math.sin(yaw))
    x_gain = 0.0  # applied by the caller
    del x_gain
    if spec.shape == "sphere":
        off = max(0.0, abs(dy) - halfwidth)
        return _chord(s[0], s[0], off), -dy
    if spec.shape == "cluster":
        d, n = s[0], int(s[1])
        centres = (np.arange(n) - 0.5 * (n - 1)) * d * cy
        k = int(np.argmin(np.abs(dy - centres)))
        off = max(0.0, abs(dy - centres[k]) - halfwidth)
        return _chord(d, d, off), -(dy - centres[k])
    if spec.shape == "ellipsoid":
        wx, wy, wz = s
        lateral = wy * cy + wx * sy
        off = max(0.0, abs(dy) - halfwidth)
        return _chord(lateral, 0.5 * (wx * cy + wy * sy + wz), off), -dy
    if spec.shape == "cylinder":
        d, length = s
        half = 0.5 * (length * cy + d * sy)
        if abs(dy) - halfwidth >= half:
            return 0.0, -dy
        end = abs(dy) - (half - 0.5 * d)  # within d/2 of an end: the rounded/tilted end
        wrap = d / max(cy, 0.3)
        if end > 0:
            wrap *= math.sqrt(max(0.0, 1.0 - (max(0.0, end - halfwidth) / (0.5 * d)) ** 2))
        return wrap, 0.0 if end <= 0 else -math.copysign(end, dy)
    # box: the fingers curl round its x-z section
    wx, wy, wz = s
    half = 0.5 * (wy * cy + wx * sy)
    if abs(dy) - halfwidth >= half:
        return 0.0, -dy
    return 0.5 * (wx * cy + wy * sy + wz), 0.0


@dataclass
class FingerGeometry:
    """Per-finger contact geometry for one placement (arrays of 5)."""

    on_object: np.ndarray  # bool: the finger meets the object (else its tip meets the palm)
    contact_closure: np.ndarray  # closure at first touch
    support: np.ndarray  # s_i0: share of the contact normal facing the palm
    escape_mm: np.ndarray  # delta at which the tip has slid past the object
    lateral_mm: np.ndarray  # signed lateral offset of the object centre from the finger, mm
    wrap_mm: np.ndarray  # object size under the finger, mm (0 if it misses)


def finger_geometry(spec: ObjectSpec, placement: Placement, hand: HandGeometry) -> FingerGeometry:
    on = np.zeros(N_FINGERS, dtype=bool)
    c = np.array(hand.palm_contact_closure, dtype=float)
    sup = np.zeros(N_FINGERS)
    esc = np.full(N_FINGERS, np.inf)
    lat = np.zeros(N_FINGERS)
    wrap = np.zeros(N_FINGERS)
    for i in range(N_FINGERS):
        w, off = size_under_finger(spec, placement, hand.finger_y_mm[i], hand.finger_halfwidth_mm)
        lat[i] = off
        if w <= 0.0:
            continue
        w_eff = max(1.0, w + hand.x_offset_gain * placement.x_mm)
        ci = hand.closure_at_size(i, w_eff)
        if ci >= hand.palm_contact_closure[i]:
            continue  # too thin under this finger: the tip reaches the palm first
        on[i] = True
        wrap[i] = w
        c[i] = ci
        s = hand.support_max - hand.support_slope * w / hand.aperture_open_mm[i]
        s = min(max(s, hand.support_min), hand.support_max)
        if i == 0:
            s *= hand.thumb_support_factor
        sup[i] = s
        esc[i] = max(hand.escape_min_mm, hand.escape_fraction * w * s)
    return FingerGeometry(on, c, sup, esc, lat, wrap)


class ObjectContact:
    """ContactModel for an object in the hand (gentlegrasp.sim.plant.ContactModel).

    State the world updates: delta_mm (object displacement away from the palm, + = out) and present
    (False once the object has left the hand: no forces at all, the tips then meet the palm).
    """

    def __init__(
        self,
        spec: ObjectSpec,
        placement: Placement | None = None,
        hand: HandGeometry | None = None,
        skin_force: Callable[[float], float] | None = None,
        viscoelastic_gain: float = 0.0,
        viscoelastic_tau_s: float = 1.0,
    ) -> None:
        if viscoelastic_gain < 0 or not viscoelastic_tau_s > 0:
            raise ValueError("viscoelastic gain must be >= 0 and its time constant > 0")
        self.spec = spec
        self.placement = placement or Placement.nominal(spec)
        self.hand = hand or HandGeometry()
        law = skin_force or default_skin_force()
        self.geometry = finger_geometry(spec, self.placement, self.hand)
        self.object_spring = SeriesSpring(spec.stiffness_n_per_mm, law)
        self.palm_spring = SeriesSpring(self.hand.palm_pad_stiffness_n_per_mm, law)
        self._delta = 0.0
        self._base_obj = -self.geometry.contact_closure * self.hand.travel_mm  # penetration offset at q=0
        self.present = True
        self._travel = self.hand.travel_mm
        self._palm_c = np.array(self.hand.palm_contact_closure, dtype=float)
        self._lateral_sine: dict[bool, np.ndarray] = {}
        self._lateral_abs: dict[bool, list[float]] = {}
        # viscoelastic skin: per finger, the relaxed penetration x and the elastic force there F_e(x)
        self.qlv_gain = float(viscoelastic_gain)
        self.qlv_tau_s = float(viscoelastic_tau_s)
        self._x = [0.0] * N_FINGERS
        self._fx = [0.0] * N_FINGERS
        # The geometry as lists, for the world's per-step balance in scalars
        g = self.geometry
        self.on_object_list: list[bool] = g.on_object.tolist()
        self.escape_list: list[float] = g.escape_mm.tolist()
        self.lateral_sign: list[float] = np.sign(g.lateral_mm).tolist()
        self._support_l: list[float] = g.support.tolist()
        self._base_l: list[float] = self._base_obj.tolist()
        self._palm_l: list[float] = self._palm_c.tolist()
        self._approach_l = self._approach_list(0.0)

    # -- geometry of the object's displacement ---------------------------------------------------
    @property
    def delta_mm(self) -> float:
        """Object displacement away from the palm, mm (+ = out, - = pressed into the palm)."""
        return self._delta

    @delta_mm.setter
    def delta_mm(self, value: float) -> None:
        self._delta = float(value)
        self._approach_l = self._approach_list(self._delta)  # once per step, read by object_penetration

    # The per-finger geometry is computed in plain floats: the world asks for it every step, and numpy's
    # per-call cost on five elements would be most of the work. The array forms are made from them.
    def support_at(self, delta_mm: float | None = None) -> np.ndarray:
        """s_i(delta): the share of each contact normal that faces the palm, fading as the object
        moves out past the tips."""
        return np.array(self.support_list_at(self._delta if delta_mm is None else delta_mm))

    def support_list_at(self, d: float) -> list[float]:
        """support_at(d) as a list."""
        if d <= 0.0:
            return list(self._support_l)
        out = []
        for s, e in zip(self._support_l, self.escape_list, strict=True):
            x = 1.0 - d / e
            x = x if x > 0.0 else 0.0
            out.append(s * (x if x < 1.0 else 1.0))
        return out

    def object_penetration(self, closure: np.ndarray) -> list[float]:
        """Penetration of each finger into the object at these closures, mm (0 where it meets the palm)."""
        if not self.present:
            return [0.0] * N_FINGERS
        travel = self._travel
        out = []
        for on, q, b, a in zip(self.on_object_list, closure.tolist(), self._base_l, self._approach_l, strict=True):
            raw = q * travel + b + a
            out.append((0.0 if 0.0 > raw else raw) if on else 0.0)
        return out

    def palm_penetration(self, closure: np.ndarray) -> list[float]:
        """Penetration of each finger's tip into the palm, mm (0 where it meets the object)."""
        present, travel = self.present, self._travel
        out = []
        for on, q, c in zip(self.on_object_list, closure.tolist(), self._palm_l, strict=True):
            if on and present:
                out.append(0.0)
            else:
                v = (q - c) * travel
                out.append(0.0 if 0.0 > v else v)
        return out

    def support_grid(self, deltas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(support, approach) for many deltas at once, shape (len(deltas), 5)."""
        g = self.geometry
        d = np.asarray(deltas, dtype=float)[:, None]
        e = g.escape_mm[None, :]
        dd = np.minimum(np.maximum(d, 0.0), e)
        sup = np.where(d <= 0.0, g.support, g.support * np.minimum(np.maximum(1.0 - d / e, 0.0), 1.0))
        app = np.where(d <= 0.0, g.support * d, g.support * (dd - dd * dd / (2.0 * e)))
        return sup, app

    def approach_mm(self, delta_mm: float | None = None) -> np.ndarray:
        """How far the object's displacement pushes into each finger: integral of s_i over delta."""
        return np.array(self._approach_list(self._delta if delta_mm is None else delta_mm))

    def _approach_list(self, d: float) -> list[float]:
        if d <= 0.0:
            return [s * d for s in self._support_l]
        out = []
        for s, e in zip(self._support_l, self.escape_list, strict=True):
            dd = d if d < e else e
            out.append(s * (dd - dd * dd / (2.0 * e)))
        return out

    # -- ContactModel -------------------------------------------------------------------------
    def penetration_mm(self, closure: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(penetration into the object, penetration into the palm) per finger, mm."""
        q = np.asarray(closure, dtype=float)
        return np.array(self.object_penetration(q)), np.array(self.palm_penetration(q))

    def solve_links(self, free: np.ndarray, link_stiffness_n: float, guess: np.ndarray | None,
                    tol_n: float) -> tuple[np.ndarray, np.ndarray]:
        """gentlegrasp.sim.plant.solve_link_equilibrium for this model, finger by finger in scalars: the same
        safeguarded Newton iteration, the same numbers (each finger's root depends on its own closure
        only, so solving them one at a time changes nothing), without numpy's per-call cost."""
        on = (self.geometry.on_object & self.present).tolist()
        travel, k = self._travel, link_stiffness_n
        base, appr = self._base_l, self._approach_l
        palm_c = self._palm_c.tolist()
        obj, palm = self.object_spring, self.palm_spring
        free_l = np.asarray(free, dtype=float).tolist()
        guess_l = None if guess is None else np.asarray(guess, dtype=float).tolist()
        q_out, f_out = [0.0] * N_FINGERS, [0.0] * N_FINGERS
        obj0, palm0 = obj.force1(0.0), palm.force1(0.0)  # the spring not pressed (added as the array form does)

        qg, fx = self.qlv_gain, self._fx
        rel = 1.0 / (1.0 + qg)

        def force(i: int, q: float) -> tuple[float, float]:  # (F, dF/dq) of finger i at closure q
            if on[i]:
                p = q * travel + base[i] + appr[i]  # the order penetration_mm adds them in
                if qg:
                    fe = obj.force1(p)
                    return max(0.0, fe + qg * (fe - fx[i])) * rel, obj.stiffness1(p) * travel
                return obj.force1(p) + palm0, obj.stiffness1(p) * travel
            p = (q - palm_c[i]) * travel
            if qg:
                fe = palm.force1(p)
                return max(0.0, fe + qg * (fe - fx[i])) * rel, palm.stiffness1(p) * travel
            return obj0 + palm.force1(p), palm.stiffness1(p) * travel

        for i in range(N_FINGERS):
            fr = free_l[i]
            f_free = force(i, fr)[0]
            if not f_free > 0.0:  # not blocked: the finger is where its tendon puts it
                q_out[i], f_out[i] = fr, f_free
                continue
            lo, hi = 0.0, fr
            q = fr if guess_l is None else min(max(guess_l[i], 0.0), fr)
            done = False
            for _ in range(60):
                f, df = force(i, q)
                g = k * (fr - q) - f
                if abs(g) <= tol_n or hi - lo <= 1e-13:
                    done = True
                    break
                if g > 0.0:
                    lo = q
                else:
                    hi = q
                newton = q - g / (-k - max(df, 0.0))
                q = newton if lo < newton < hi else 0.5 * (lo + hi)
            q_out[i] = q
            f_out[i] = f if done else force(i, q)[0]
        return np.array(q_out), np.array(f_out)

    def _viscous(self, fe: np.ndarray) -> np.ndarray:
        """The viscoelastic force from the elastic one (identity for an elastic skin)."""
        g = self.qlv_gain
        if not g:
            return fe
        return np.maximum(0.0, fe + g * (fe - np.asarray(self._fx))) / (1.0 + g)

    def finger_forces(self, closure: np.ndarray) -> np.ndarray:
        p_obj, p_palm = self.penetration_mm(closure)
        return self._viscous(self.object_spring.force_n(p_obj) + self.palm_spring.force_n(p_palm))

    def finger_forces_and_stiffness(self, closure: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forces and dF/dq, for the plant's Newton solve."""
        p_obj, p_palm = self.penetration_mm(closure)
        fo, ko = self.object_spring.force_and_stiffness(p_obj)
        fp, kp = self.palm_spring.force_and_stiffness(p_palm)
        g = self.geometry
        on = g.on_object & self.present
        dq = np.where(on, ko, kp) * self._travel
        return self._viscous(fo + fp), dq

    def object_forces_and_stiffness(self, p_obj: list[float]) -> tuple[list[float], list[float]]:
        """Force on the object and dF/dp (N/mm) per finger from its penetration into the object (scalar
        lookups, for the world's load balance each step); 0 where a finger does not press."""
        spring, g, fx = self.object_spring, self.qlv_gain, self._fx
        f, k = [], []
        for i, x in enumerate(p_obj):
            if x > 0.0:
                fe = spring.force1(x)
                if g:
                    f.append(max(0.0, fe + g * (fe - fx[i])) / (1.0 + g))
                    k.append(spring.stiffness1(x))
                else:
                    f.append(fe)
                    k.append(spring.stiffness1(x))
            else:
                f.append(0.0)
                k.append(0.0)
        return f, k

    def relax(self, closure: np.ndarray, h: float) -> None:
        """Advance the viscoelastic skin by h seconds at these finger closures (no-op for an elastic skin)."""
        if not self.qlv_gain:
            return
        a = 1.0 - math.exp(-h / self.qlv_tau_s)
        po, pp = self.object_penetration(closure), self.palm_penetration(closure)
        on = [o and self.present for o in self.on_object_list]
        for i in range(N_FINGERS):
            target = po[i] if on[i] else pp[i]
            x = self._x[i] + a * (max(0.0, target) - self._x[i])
            self._x[i] = x
            self._fx[i] = (self.object_spring if on[i] else self.palm_spring).force1(x) if x > 0.0 else 0.0

    def skin_indentation_mm(self, closure: np.ndarray) -> np.ndarray:
        """Fingertip skin indentation (the renderer's input), mm."""
        p_obj, p_palm = self.penetration_mm(closure)
        return self.object_spring.skin_indentation_mm(p_obj) + self.palm_spring.skin_indentation_mm(p_palm)

    def object_touch(self, closure: np.ndarray) -> np.ndarray:
        """Which fingers press on the object itself (not on the palm)."""
        p_obj, _ = self.penetration_mm(closure)
        return p_obj > 0.0

    def contact_stiffness(self, closure: np.ndarray) -> np.ndarray:
        """dF/dp of each finger's contact with the object (N/mm), 0 where it does not press."""
        p_obj, _ = self.penetration_mm(closure)
        return np.where(p_obj > 0.0, self.object_spring.stiffness(p_obj), 0.0)

    def lateral_sine_abs(self) -> list[float]:
        """|lateral_sine()| as a list, cached as it is."""
        key = bool(self.present)
        cached = self._lateral_abs.get(key)
        if cached is None:
            cached = self._lateral_abs[key] = np.abs(self.lateral_sine()).tolist()
        return cached

    def lateral_sine(self) -> np.ndarray:
        """Sine of each contact normal's tilt across the palm (0 = square on, 1 = on the object's side).
        Fixed by the placement: computed once for each value of `present` (the world asks every step)."""
        key = bool(self.present)
        cached = self._lateral_sine.get(key)
        if cached is None:
            g = self.geometry
            reach = 0.5 * np.maximum(g.wrap_mm, 1.0) + self.hand.tip_radius_mm
            cached = np.where(g.on_object & key, np.clip(g.lateral_mm / reach, -1.0, 1.0), 0.0)
            cached.setflags(write=False)
            self._lateral_sine[key] = cached
        return cached

    def contact_position(self, closure: np.ndarray,
                         slip_xy_mm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Contact centre on each tip, (x along the finger -1 base .. +1 tip end, y across -1..1).

        slip_xy_mm: how far the object has slid in the palm plane. Sliding without rolling moves the contact
        over the tip by slip x R_tip / (R_tip + R_object) where the object is curved (round sections along
        x, and along y for spheres, ellipsoids and clusters; flat faces and a cylinder's axis: not at all)."""
        g = self.geometry
        x0 = self.placement.x_mm
        on = g.on_object & self.present
        frac = np.where(np.isfinite(g.escape_mm), np.clip(self.delta_mm / g.escape_mm, 0.0, 1.0), 0.0)
        cx = np.where(on, 0.8 * (g.support - 0.45) + x0 / 30.0 + 0.5 * frac, 0.8)
        reach = 0.5 * np.maximum(g.wrap_mm, 1.0) + self.hand.tip_radius_mm
        cy = np.where(on, 0.9 * g.lateral_mm / reach, 0.0)
        if slip_xy_mm is not None and self.spec.shape != "box":
            rt = self.hand.tip_radius_mm
            lever = rt / (rt + 0.5 * np.maximum(g.wrap_mm, 1.0)) / self.hand.tip_contact_scale_mm
            cx = cx + np.where(on, float(slip_xy_mm[0]) * lever, 0.0)
            if self.spec.shape != "cylinder":
                cy = cy + np.where(on, float(slip_xy_mm[1]) * lever, 0.0)
        return np.clip(cx, -1.0, 1.0), np.clip(cy, -1.0, 1.0)
