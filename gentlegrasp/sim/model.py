"""Named simulation models: "ideal" (the hand, skin, contact and sensors as first modelled) and
"calibrated" (what the real cell has on top, each with its physical reason; docs/physics.md).

A model is the parameter set of every simulated piece: the SoftHand plant (gentlegrasp.sim.plant), the
world's load and contact model (gentlegrasp.sim.world) and the tactile sensor path (camera, sensor
computer, network) that batch runs emulate. The live world process takes the same name
(`procs/sim_world.py --model`); there the sensor path is the real processes' own, except the camera's
exposure-to-readout delay, which the world emulates by publishing the contact state that much late.

Nothing here is fitted per object or per trial: one set of numbers for the 43 objects.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace

from gentlegrasp.sim.plant import SoftHandParams

from .world import WorldParams


@dataclass(frozen=True)
class SensorPath:
    """What lies between the fingertip and the controller's input, per camera frame."""

    # scene -> frame in the sensor computer's memory, before its capture stamp: half the exposure plus
    # the sensor's readout and the USB transfer. The stamp (tactile_state_t.utime) is taken after it, so
    # no staleness check can see it.
    exposure_latency_s: float = 0.0
    # capture stamp -> the controller's input: decode, crop, resize, SSIM, network; mean and spread
    # (gamma-distributed: never negative, a tail of slow frames).
    processing_s: float = 0.004
    processing_sd_s: float = 0.0
    # the controller reads each sensor's newest value once a cycle of this period (uniform extra delay)
    poll_period_s: float = 0.0
    # frame timing: per-frame jitter of the interval, and each camera's own rate error (crystal)
    frame_interval_sd_s: float = 0.0
    rate_tolerance: float = 0.0
    # a frame lost (the sensor computer busy, a USB hiccup)
    drop_probability: float = 0.0


@dataclass(frozen=True)
class SimModel:
    name: str
    plant: SoftHandParams = field(default_factory=SoftHandParams)
    world: WorldParams = field(default_factory=WorldParams)
    sensor: SensorPath = field(default_factory=SensorPath)
    summary: str = ""


IDEAL = SimModel(
    name="ideal",
    summary="frictionless tendon, elastic skin, constant kinetic friction, 4 ms sensor path",
)

# Each number: docs/physics.md, "The calibrated model", has its physical reason and source.
CALIBRATED = SimModel(
    name="calibrated",
    plant=SoftHandParams(
        tendon_friction=0.06,  # tendon-pulley friction: 9-12 % of the force in the human hand's tendons
        tendon_static_friction=0.12,
        tendon_stick_speed_ticks_s=500.0,
        tendon_compliance_ticks_per_100ma=500.0,  # ~1 mm of tendon stretch per 100 mA of load
        tendon_backlash_ticks=20.0,  # gearbox and spool backlash
        # qbrobotics default position PID [0.04, 0, 0.06] on the firmware's own position units, the API's
        # ticks shifted by the encoder resolution (3: x 8); PWM of 100
        firmware_pwm_per_tick=0.04 * 8 / 100.0,
        motor_static_friction_pwm=0.04,
        motor_kinetic_friction_pwm=0.02,
    ),
    world=WorldParams(
        skin_viscoelastic_gain=1.0,  # printed rubber-like skin over silicone gel: strongly rate-dependent
        skin_viscoelastic_tau_s=2.5,
        kinetic_friction_ratio=0.9,
        kinetic_friction_per_decade=0.2,  # rubber friction rises with the log of the sliding speed (Grosch)
        slip_ref_speed_mm_s=1.0,
        mindlin_shear=True,
        skin_shear_modulus_kpa=24.0,  # E* = 95 kPa of the skin's normal calibration, nu = 0.5: G = E / 3
        friction_load_exponent=1.0 / 3.0,  # Schallamach: rubber on a smooth surface, mu ~ N^(-1/3)
        friction_reference_n=1.4,  # the table's coefficients hold at a gentle fingertip grasp
        enclosure_gain=1.0,  # the SoftHand's fingers give way sideways (soft, dislocatable joints)
        slip_moves_contact=True,
        handover_sd_x_mm=15.0,  # the operator's unseen-hand placement and the arm's stop
        handover_sd_y_mm=15.0,
        handover_sd_yaw_deg=15.0,
    ),
    sensor=SensorPath(
        exposure_latency_s=0.033,  # one frame at 30 fps: half the exposure + rolling readout + USB
        processing_s=0.021,  # Raspberry Pi 4: grab, 1080p decode, crop, resize, SSIM; Pyro4 read
        processing_sd_s=0.005,
        poll_period_s=0.0035,  # the paper's control loop, 286 Hz, reads the Pyro4 objects each cycle
        frame_interval_sd_s=0.001,
        rate_tolerance=0.002,
        drop_probability=0.01,
    ),
    summary="tendon friction and play, viscoelastic skin, rate-dependent friction with partial slip, "
            "Pi/Pyro4 sensor path with latency and jitter, handover placement scatter",
)

MODELS: dict[str, SimModel] = {m.name: m for m in (IDEAL, CALIBRATED)}


def sim_model(name: str) -> SimModel:
    """The model of this name; KeyError naming the known ones otherwise."""
    try:
        return MODELS[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(MODELS)}") from None


SETTING_PARTS = ("plant", "world", "sensor")


def with_settings(model: SimModel, settings: Mapping[str, str | float]) -> SimModel:
    """The model with some parameters changed, named part.field (plant.link_stiffness_n=12,
    world.skin_viscoelastic_tau_s=1.5, sensor.processing_s=0.03): what a sensitivity study varies. A
    value is read as the field's own type (a bool as true/false); an unknown part or field, or a value
    the field cannot take, is a ValueError naming it."""
    if not settings:
        return model
    parts: dict[str, dict[str, object]] = {}
    for key, raw in settings.items():
        part, _, name = key.partition(".")
        if part not in SETTING_PARTS or not name:
            raise ValueError(f"model setting {key!r}: name it as part.field, part one of {', '.join(SETTING_PARTS)}")
        current = getattr(model, part)
        if name not in {f.name for f in fields(current) if f.init}:
            raise ValueError(f"model setting {key!r}: {type(current).__name__} has no field {name!r}")
        parts.setdefault(part, {})[name] = _parse_like(getattr(current, name), raw, key)
    try:
        changed = {part: replace(getattr(model, part), **kw) for part, kw in parts.items()}
    except ValueError as exc:
        raise ValueError(f"model settings {dict(settings)}: {exc}") from None
    label = ",".join(f"{k}={v}" for k, v in settings.items())
    return replace(model, name=f"{model.name}[{label}]", **changed)


def _parse_like(current: object, raw: str | float, key: str) -> object:
    text = str(raw).strip()
    try:
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
    except ValueError:
        raise ValueError(f"model setting {key!r}: {text!r} is not a {type(current).__name__}") from None
    raise ValueError(f"model setting {key!r}: a {type(current).__name__} field cannot be set here")
